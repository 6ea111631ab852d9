"""monoprior.synthetic"""
