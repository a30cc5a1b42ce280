"""The solution methods, one module each."""
