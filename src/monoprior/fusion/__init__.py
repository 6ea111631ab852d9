"""monoprior.fusion"""
