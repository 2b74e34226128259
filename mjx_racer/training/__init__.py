"""Training runs: configuration and presets, the jitted training chunk, the host loop, run folders."""
