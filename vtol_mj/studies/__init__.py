"""Studies over many runs: the paper's report, the benchmark, Monte Carlo sweeps."""
