"""What the cascade flies when its planner fails: a fallback chain around any MPC backend or user's controller.

A sample's plan is **rejected** when the solve failed (``ok`` false, or a non-finite input), when
it needed more slack than ``max_slack`` [m] on a scaled safety row (``margin / (2 r) + s >= 0``: for
``ed``, about how far the plan enters the constrained sphere), or when a user's controller raised or
returned what is not an input (``Plan.error``); the reason is kept in ``Plan.rejected``. The chain
then tries, in order, each candidate rolled out from the *measured* ``z_0`` and accepted only if its
check shows it clear: its path over the check horizon (the scenario's MPC horizon, however short the
planner's own) stays out of every constrained sphere, ``H(p_k) >= 0`` exactly
(:func:`~vtol_mj.model.problem.meets_constraints` on the ``ed`` margins), and within the state bounds,
**and** so does the stop that braking after its first sample would fly (:func:`braked`, until the
braking law has decayed to :data:`STOP_DECAY`): whatever is flown leaves a clear way to stop. The CBF
decay is not asked of a fallback: the old plan's active CBF rows are violated by the measurement's
own deviation from the old prediction.

1. ``own`` — the rejected plan itself (finite inputs): it failed a stricter test (the exact CBF
   decay, the slack limit, the solver's status), but its path may still be clear;
2. ``shifted`` — the last plan accepted from the solver, ``a`` samples old (``a < N``): its inputs
   ``v_a .. v_{N-1}``, then the terminal law (as :func:`~vtol_mj.model.problem.shift` extends a plan);
3. ``replan`` — where a user's controller failed among moving obstacles, the built-in fast path's plan for the
   sample (:class:`~vtol_mj.control.checked.CheckedMpc` on the same problem and spheres): against a moving sphere
   no stop is safe (it comes on), so the chain must plan around it; among static obstacles a stop is, and the
   link is not built;
4. ``lqr`` — the terminal LQR gain towards the goal, ``v = clip(-K (z - z_ref))``, over the horizon;
5. ``hover`` — brake (:func:`brake_gain`: velocity, acceleration and jerk to zero, the yaw held) and
   hold. It is flown unchecked, as the last resort; its margins are logged.

Where obstacles move (``moving``), a link whose path is clear but whose stop is not is flown before ``hover``,
the first such in this order: a moving sphere comes on whatever the vehicle does, so no stop is a safe state, and a
clear path is what can be had; among static obstacles only a link with a clear stop is flown.

Every check is made against the sample's constrained spheres (``spheres`` of :meth:`FallbackChain.solve`, static
or stage-wise: the braked stop, which starts one sample on, against stages 1.. of them, extended past the horizon
at constant velocity, :meth:`~vtol_mj.model.safety.Spheres.window`).

The fallback plan keeps the solver's ``ok`` and ``status`` (so ``failed_solves`` still counts the
failure) and names its kind in ``fallback``. A backend that raises (a solver library's error) is
a failed solve like any other: its status names the error, and the chain flies.
:class:`~vtol_mj.control.checked.CheckedMpc` marks its own fallback (the exact solve replacing a
plan of the real-time iteration) ``exact``; all kinds are counted in the summary.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

import numpy as np
import scipy.linalg

from ..model.plan import Plan
from ..model.problem import MpcProblem, exact_violation, meets_constraints, sample_spheres
from ..model.safety import Spheres, constraint_margin
from ..model.state import Z_CHAIN, Z_OUTPUT, Z_POSITION
from .options import Fallback, Rejection

P = list(Z_POSITION)


class MpcBackend(Protocol):
    """What the chain wraps (the built-in MPCs, the CBF-QP filter, a user's ``"v"`` controller): plans of ``N``
    stages for ``problem``, warm-started from the plan that was flown. ``solve`` takes the sample's constrained
    ``spheres`` (static or stage-wise) when they are not the problem's own (a backend written for static runs,
    taking three arguments, is called with three while they are)."""

    problem: MpcProblem
    N: int

    def warm_start(self, plan: Plan | None) -> None: ...

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None = None) -> Plan: ...


#: The braking check runs until the braking law's slowest mode has decayed to this fraction.
STOP_DECAY = 1e-2


def rollout(
    problem: MpcProblem, z0: np.ndarray, v_head: np.ndarray, z_ref: np.ndarray, N: int, gain: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """States ``z_0..z_N`` and inputs ``v_0..v_{N-1}``: ``v_head`` first, then the law
    ``v = clip(-gain (z - z_ref), v_min, v_max)`` (:meth:`~vtol_mj.model.problem.MpcProblem.terminal_law`;
    ``gain``: the terminal LQR gain ``K`` by default)."""
    z = np.empty((N + 1, len(z0)))
    v = np.empty((N, problem.B.shape[1]))
    z[0] = z0
    for k in range(N):
        v[k] = v_head[k] if k < len(v_head) else problem.terminal_law(z[k], z_ref, gain)
        z[k + 1] = problem.A @ z[k] + problem.B @ v[k]
    return z, v


def at_rest(z0: np.ndarray) -> np.ndarray:
    """The state holding ``z0``'s position and yaw with every derivative zero (the hover target)."""
    z = np.zeros_like(z0)
    z[list(Z_OUTPUT)] = z0[list(Z_OUTPUT)]
    return z


def brake_gain(problem: MpcProblem) -> tuple[np.ndarray, int]:
    """The braking law's gain (4, 14) and the samples it takes to stop.

    Per x, y, z chain: the LQR gain of its (velocity, acceleration, jerk) sub-chain under the problem's
    weights on them and on snap, position free — it stops the vehicle wherever that is, instead of
    flying it back to where the braking began (the terminal gain towards a rest state does, overshooting by
    metres at speed). Yaw: the terminal gain's yaw row (it holds the yaw the braking starts at). The stop
    takes ``ceil(log(STOP_DECAY) / log(rho))`` samples, ``rho`` the closed loop's spectral radius."""
    gain = problem.K.copy()
    rho = 0.0
    for i, chain in enumerate(Z_CHAIN.T):
        rates = chain[1:]
        A, B = problem.A[np.ix_(rates, rates)], problem.B[rates, i : i + 1]
        Q, R = problem.Q[np.ix_(rates, rates)], problem.R[i : i + 1, i : i + 1]
        X = scipy.linalg.solve_discrete_are(A, B, Q, R)
        k = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
        gain[i] = 0.0
        gain[i, rates] = k[0]
        rho = max(rho, float(np.abs(np.linalg.eigvals(A - B @ k)).max()))
    return gain, math.ceil(math.log(STOP_DECAY) / math.log(rho))


def braked(problem: MpcProblem, z0: np.ndarray, gain: np.ndarray, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """``samples`` samples of the braking law (:func:`brake_gain`) from ``z0``."""
    return rollout(problem, z0, np.zeros((0, problem.B.shape[1])), at_rest(z0), samples, gain)


def clear(problem: MpcProblem, z: np.ndarray, spheres: Spheres | None = None) -> bool:
    """Whether a path ``z_0..z_n`` stays out of every constrained sphere (``H(p_k, t_k) >= 0``) and within the state
    bounds (``spheres``: the path's, stage ``k`` for ``z_k``; None: ``problem.spheres``)."""
    spheres = problem.spheres if spheres is None else spheres
    return meets_constraints(problem, z, constraint_margin(z[:, P], spheres, "ed", problem.gamma), spheres=spheres)


class FallbackChain:
    """An MPC backend (or a user's controller) whose rejected plans are replaced by the chain's (module
    docstring).

    Same interface as the backend it wraps: ``solve(z0, z_ref, goal) -> Plan``, ``problem``, ``N``.
    """

    def __init__(
        self, mpc: MpcBackend, max_slack: float = math.inf, replan: MpcBackend | None = None, moving: bool = False
    ):
        self.mpc, self.max_slack, self.replan, self.moving = mpc, max_slack, replan, moving
        self.problem: MpcProblem = mpc.problem
        self.N = mpc.N
        #: Samples over which a candidate's path is checked: the scenario's horizon, or the planner's if longer.
        self.check_horizon = max(self.N, self.problem.horizon)
        self._brake, self._stop = brake_gain(self.problem)
        self._accepted: Plan | None = None  # the last plan accepted from the solver
        self._age = 0  # samples since it was solved
        self._replanned = False  # the last sample flew the replan link's plan (its solver's warm start is current)

    def rejects(self, plan: Plan) -> Rejection:
        """Why the solver's plan is rejected, or :attr:`Rejection.NONE` if it is not."""
        if plan.error:
            return Rejection.CONTROLLER_ERROR
        if not plan.ok or not np.all(np.isfinite(plan.v)):
            return Rejection.FAILED_SOLVE
        return Rejection.TOO_MUCH_SLACK if float(plan.slack.max(initial=0.0)) > self.max_slack else Rejection.NONE

    def safe(self, z: np.ndarray, spheres: Spheres | None = None) -> bool:
        """A candidate's check: its path clear, and the stop from its first sample on clear too (against the
        sample's ``spheres``; the stop from stage 1 on)."""
        pr = self.problem
        spheres = pr.spheres if spheres is None else spheres
        return clear(pr, z, spheres) and clear(pr, (stop := braked(pr, z[1], self._brake, self._stop)[0]),
                                               spheres.window(1, len(stop) + 1))  # fmt: skip

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None = None) -> Plan:
        """The solver's plan, or the first acceptable link of the chain; ``spheres``: the sample's constrained
        spheres (None: ``problem.spheres``; the backend is called without them while they are those)."""
        t0 = time.perf_counter()
        spheres = sample_spheres(self.problem, spheres)
        given = None if spheres is self.problem.spheres else spheres
        try:
            plan = self.mpc.solve(z0, z_ref, goal) if given is None else self.mpc.solve(z0, z_ref, goal, given)
        except Exception as err:
            status = f"solver error ({type(err).__name__}: {err})"
            nan = np.full((self.N, self.problem.B.shape[1]), np.nan)
            o = self.problem.spheres.count
            plan = Plan(nan, np.zeros((self.N, o)), np.zeros((self.N, o)), math.inf, status, 0, 0,
                        time.perf_counter() - t0, False)  # fmt: skip
        self._age += 1
        rejected = self.rejects(plan)
        replanned, self._replanned = self._replanned, False
        if not rejected:
            self._accepted, self._age = plan, 0
            return plan
        pr, n = self.problem, self.check_horizon

        def candidates():
            """The links' inputs, each made only if the ones before it were not clear."""
            if np.all(np.isfinite(plan.v)) and len(plan.v) == self.N:
                yield Fallback.OWN, plan.v
            if self._accepted is not None and self._age < self.N:
                yield Fallback.SHIFTED, self._accepted.v[self._age :]
            if self.replan is not None and (v_replan := self._replan(z0, z_ref, goal, given, replanned)) is not None:
                yield Fallback.REPLAN, v_replan
            yield Fallback.LQR, np.zeros((0, 4))

        tried, found = [], None
        for c in ((name, *rollout(pr, z0, v_head, z_ref, n)) for name, v_head in candidates()):
            if self.safe(c[1], spheres):
                found = c
                break
            tried.append(c)
        if found is None and self.moving:  # no stop is clear of a sphere that comes on: a clear path, then
            found = next((c for c in tried if clear(pr, c[1], spheres)), None)
        kind, z, v = found or (Fallback.HOVER, *braked(pr, z0, self._brake, n))
        self._replanned = kind is Fallback.REPLAN
        z, v = z[: self.N + 1], v[: self.N]  # the planner's own stages are what is flown and logged
        margin, violation = exact_violation(pr, z, spheres=spheres)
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
            qp_time=plan.qp_time,
            fallback=kind,
            rejected=rejected,
            error=plan.error,
            traceback=plan.traceback,
        )
        self.mpc.warm_start(fallback)  # the solver's next linearization follows what is flown
        if kind is Fallback.OWN:  # flown as the solver gave it: the plan to shift from next
            self._accepted, self._age = fallback, 0
        return fallback

    def _replan(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None,
                current: bool) -> np.ndarray | None:  # fmt: skip
        """The replan link's inputs (N, 4): its solver's plan of the sample, or None where it has none (its warm
        start is its own last plan where that was flown the sample before, else none)."""
        assert self.replan is not None
        if not current:
            self.replan.warm_start(None)
        try:
            plan = self.replan.solve(z0, z_ref, goal, *([] if spheres is None else [spheres]))
        except Exception:
            return None
        return plan.v if plan.ok and np.all(np.isfinite(plan.v)) else None
