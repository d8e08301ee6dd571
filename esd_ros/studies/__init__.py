"""What drives whole graphs: sweeps and benchmarks."""
