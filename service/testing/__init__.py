"""Helpers the tests and the benchmarks share for the HTTP side: live servers, request bodies, fuzzing."""
