"""Settings of the built-in controllers that are not part of the MPC problem (kept light: no solver imports)."""

from __future__ import annotations

import math
from dataclasses import dataclass

#: The mark in a plan's status that the fast path stopped iterating at its wall-time budget.
TIME_BUDGET = "(time budget)"


@dataclass(frozen=True)
class FastPath:
    """The fast path's settings (a scenario's ``[controller]`` section gives them).

    ``qp_solver``: the QP library of each convexification (``daqp``, a dual active-set method, or
    ``osqp``, ADMM); ``scp_iterations``: the cap on convexification iterations per sample — the
    real-time iteration's bounded work, the plan converging over successive samples from the
    shifted one; ``time_budget`` [s]: no further iteration is started when it would end past this
    wall time from the sample's start (its cost estimated by the mean of the iterations so far; off by
    default, inf: a cut depends on the machine's speed, and so would the flown path — the cap and the
    QP iteration limits bound the work deterministically);
    ``exact_fallback``: a plan that fails the exact check is re-solved on IPOPT inside the loop
    (tens of ms); off (the default), it is rejected and the fallback chain replaces it (its own plan
    if the path passes the chain's check, else the shifted, LQR or hover plan).
    """

    qp_solver: str = "daqp"
    scp_iterations: int = 3
    exact_fallback: bool = False
    time_budget: float = math.inf
