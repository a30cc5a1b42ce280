"""The problem model: plain dataclasses for systems, sets, disturbances and options, and the one exception type."""
