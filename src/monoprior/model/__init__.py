"""monoprior.model"""
