"""What the cascade flies when its MPC fails: a fallback chain around any MPC backend.

A sample's plan is **rejected** when the solve failed (``ok`` false, or a non-finite input) or
when it needed more slack than ``max_slack`` [m] on a scaled safety row (``margin / (2 r) + s >= 0``:
for ``ed``, about how far the plan enters the constrained sphere). The chain then tries, in order,
each candidate rolled out from the *measured* ``z_0`` and accepted if its path stays out of every
constrained sphere, ``H(p_k) >= 0`` exactly (:func:`~vtol_mj.model.problem.meets_constraints` on the ``ed``
margins), and within the state bounds. The CBF decay is not asked of a fallback: the old plan's
active CBF rows are violated by the measurement's own deviation from the old prediction.

1. ``own`` — the rejected plan itself (finite inputs): it failed a stricter test (the exact CBF
   decay, the slack limit, the solver's status), but its path may still be clear;
2. ``shifted`` — the last plan accepted from the solver, ``a`` samples old (``a < N``): its inputs
   ``v_a .. v_{N-1}``, then the terminal law (as :func:`~vtol_mj.model.problem.shift` extends a plan);
3. ``lqr`` — the terminal LQR gain towards the goal, ``v = clip(-K (z - z_ref))``, over the horizon;
4. ``hover`` — the same gain towards the current position and yaw at rest (every derivative 0):
   brake and hold. It is flown unchecked, as the last resort; its margins are logged.

The fallback plan keeps the solver's ``ok`` and ``status`` (so ``failed_solves`` still counts the
failure) and names its kind in ``fallback``. A backend that raises (a solver library's error) is
a failed solve like any other: its status names the error, and the chain flies.
:class:`~vtol_mj.control.checked.CheckedMpc` marks its own fallback (the exact solve replacing an
OSQP plan) ``exact``; all kinds are counted in the summary.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..model.plan import Plan
from ..model.problem import MpcProblem, exact_violation, meets_constraints
from ..model.safety import constraint_margin
from ..model.state import Z_OUTPUT, Z_POSITION

P = list(Z_POSITION)


def rollout(
    problem: MpcProblem, z0: np.ndarray, v_head: np.ndarray, z_ref: np.ndarray, N: int
) -> tuple[np.ndarray, np.ndarray]:
    """States ``z_0..z_N`` and inputs ``v_0..v_{N-1}``: ``v_head`` first, then the terminal law
    ``v = clip(-K (z - z_ref), v_min, v_max)``."""
    z = np.empty((N + 1, len(z0)))
    v = np.empty((N, problem.B.shape[1]))
    z[0] = z0
    for k in range(N):
        v[k] = v_head[k] if k < len(v_head) else np.clip(-problem.K @ (z[k] - z_ref), problem.v_min, problem.v_max)
        z[k + 1] = problem.A @ z[k] + problem.B @ v[k]
    return z, v


def at_rest(z0: np.ndarray) -> np.ndarray:
    """The state holding ``z0``'s position and yaw with every derivative zero (the hover target)."""
    z = np.zeros_like(z0)
    z[list(Z_OUTPUT)] = z0[list(Z_OUTPUT)]
    return z


class FallbackChain:
    """An MPC backend whose rejected plans are replaced by the chain's (module docstring).

    Same interface as the backend it wraps: ``solve(z0, z_ref, goal) -> Plan``, ``problem``, ``N``.
    """

    def __init__(self, mpc, max_slack: float = math.inf):
        self.mpc, self.max_slack = mpc, max_slack
        self.problem: MpcProblem = mpc.problem
        self.N = mpc.N
        self._accepted: Plan | None = None  # the last plan accepted from the solver
        self._age = 0  # samples since it was solved

    def rejects(self, plan: Plan) -> bool:
        """Whether the solver's plan is rejected: a failed solve or too much slack."""
        return not plan.ok or not np.all(np.isfinite(plan.v)) or float(plan.slack.max(initial=0.0)) > self.max_slack

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray) -> Plan:
        """The solver's plan, or the first acceptable link of the chain."""
        t0 = time.perf_counter()
        try:
            plan = self.mpc.solve(z0, z_ref, goal)
        except Exception as err:
            status = f"solver error ({type(err).__name__}: {err})"
            nan = np.full((self.N, self.problem.B.shape[1]), np.nan)
            o = self.problem.spheres.count
            plan = Plan(nan, np.zeros((self.N, o)), np.zeros((self.N, o)), math.inf, status, 0, 0,
                        time.perf_counter() - t0, False)  # fmt: skip
        self._age += 1
        if not self.rejects(plan):
            self._accepted, self._age = plan, 0
            return plan
        pr = self.problem
        candidates: list[tuple[str, np.ndarray, np.ndarray]] = []
        if np.all(np.isfinite(plan.v)) and len(plan.v) == self.N:
            candidates.append(("own", plan.v, z_ref))
        if self._accepted is not None and self._age < self.N:
            candidates.append(("shifted", self._accepted.v[self._age :], z_ref))
        candidates += [("lqr", np.zeros((0, 4)), z_ref), ("hover", np.zeros((0, 4)), at_rest(z0))]
        for kind, v_head, target in candidates:
            z, v = rollout(pr, z0, v_head, target, self.N)
            if kind == "hover" or meets_constraints(pr, z, constraint_margin(z[:, P], pr.spheres, "ed", pr.gamma)):
                break
        margin, violation = exact_violation(pr, z)
        fallback = Plan(
            v,
            np.zeros_like(margin),
            margin,
            violation,
            plan.status,
            plan.iterations,
            plan.qp_iterations,
            plan.solve_time,
            plan.ok,
            z=z,
            fallback=kind,
        )
        self.mpc.warm_start(fallback)  # the solver's next linearization follows what is flown
        if kind == "own":  # flown as the solver gave it: the plan to shift from next
            self._accepted, self._age = fallback, 0
        return fallback
