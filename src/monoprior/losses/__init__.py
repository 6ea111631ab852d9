"""monoprior.losses"""
