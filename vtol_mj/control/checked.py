"""The checked fast path: the linear MPC by sequential convexification, its plan checked exactly."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..model.plan import Plan
from ..model.problem import MpcProblem, meets_constraints
from .ipopt_mpc import IpoptMpc
from .options import FastPath
from .osqp_mpc import OsqpMpc


class CheckedMpc:
    """The fast path, checked: :class:`~vtol_mj.control.osqp_mpc.OsqpMpc`, and the exact QCQP when its plan fails.

    Every OSQP plan is checked against the exact constraints
    (:func:`~vtol_mj.model.problem.meets_constraints`); when no QP solved, or the plan misses them by more
    than ``verify_tol`` (:data:`~vtol_mj.model.problem.VERIFY_TOL` by default: an inaccurate plan, or one that
    needed slack without OSQP proving its hard QP infeasible — a hard QP that merely ran out of
    iterations proves nothing), the sample is solved again by
    :class:`IpoptMpc` (with ``exact_fallback``), primal-warm-started from the same shifted plan, and
    its plan (marked ``fallback = "exact"``) is used and becomes both solvers' warm start
    (``solve_time`` covers both solves); without it, the plan is returned as failed (``ok`` false)
    for the fallback chain to replace.
    """

    def __init__(self, problem: MpcProblem, options: FastPath | None = None, **osqp_options):
        self.problem = problem
        self.options = options = options or FastPath()
        self.fast = OsqpMpc(problem, qp_solver=options.qp_solver, scp_max_iter=options.scp_iterations,
                           time_budget=options.time_budget, **osqp_options)  # fmt: skip
        self.N = self.fast.N
        # Its duals never fit (it solves only the odd sample): a cold interior-point start.
        self.exact = (IpoptMpc(problem, ipopt_options={"warm_start_init_point": "no", "mu_init": 0.1})
                      if options.exact_fallback else None)  # fmt: skip

    @property
    def previous(self) -> Plan | None:
        return self.fast.previous

    def warm_start(self, plan: Plan | None) -> None:
        """Start the next solve from ``plan`` shifted by one sample."""
        self.fast.warm_start(plan)

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray) -> Plan:
        """OSQP's plan if it passes the exact check, else the exact solve's."""
        t0 = time.perf_counter()
        shifted_from = self.fast.previous
        plan = self.fast.solve(z0, z_ref, goal)
        if plan.ok and (
            meets_constraints(self.problem, plan.z, plan.margin, self.fast.verify_tol)
            or (plan.used_slack and plan.status == "solved" and self.fast.certified_infeasible)
        ):
            return plan
        if self.exact is None:  # rejected: the fallback chain replaces it
            return dataclasses.replace(plan, ok=False, status=f"{plan.status}; failed the exact check")
        self.exact.warm_start(shifted_from)
        exact = self.exact.solve(z0, z_ref, goal)
        exact.fallback, exact.solve_time = "exact", time.perf_counter() - t0
        exact.qp_iterations += plan.qp_iterations
        self.fast.previous = exact
        return exact
