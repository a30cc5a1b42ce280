"""Estimators of the success probability: the Gaussian prioritized and time-ordered kernels,
sampled disturbances, plain Monte Carlo."""
