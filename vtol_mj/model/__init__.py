"""The math of the cascade, pure (NumPy, SciPy, CasADi; no MuJoCo, no I/O)."""
