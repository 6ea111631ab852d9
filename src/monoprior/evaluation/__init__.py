"""monoprior.evaluation"""
