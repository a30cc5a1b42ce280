"""Support for every method: per-system precomputation, the byte-bounded cache, size estimates, batches."""
