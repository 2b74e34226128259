"""`mjx-racer bench`: throughput measurements, kept apart from the library code they measure."""
