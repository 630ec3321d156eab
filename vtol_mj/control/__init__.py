"""The controllers: MPC backends, the checked fast path, the fallback chain, baselines, the cascade."""
