"""monoprior.priors"""
