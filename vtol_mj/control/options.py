"""Settings of the built-in controllers that are not part of the MPC problem (kept light: no solver imports)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FastPath:
    """The fast path's settings (a scenario's ``[controller]`` section gives them).

    ``qp_solver``: the QP library of each convexification (``daqp``, a dual active-set method, or
    ``osqp``, ADMM); ``scp_iterations``: the cap on convexification iterations per sample — the
    real-time iteration's bounded work, the plan converging over successive samples from the
    shifted one; ``exact_fallback``: a plan that fails the exact check is re-solved on IPOPT inside
    the loop (tens of ms); off, it is rejected and the fallback chain flies its shifted, LQR or hover
    plan instead — on by default: under feedback noise the chain alone is not safe (measured: 14
    collisions in 200 noisy runs of the paper's task without it, none with it; README).
    """

    qp_solver: str = "daqp"
    scp_iterations: int = 10
    exact_fallback: bool = True
