"""Helpers the tests and the benchmarks share, with no web framework: exact truths and independent
computations to compare the engine with."""
