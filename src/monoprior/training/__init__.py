"""monoprior.training"""
