"""The checked fast path: the real-time iteration (:class:`~vtol_mj.control.rti.RtiMpc`), its plan checked
against the exact constraints."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from ..model.plan import Plan
from ..model.problem import MpcProblem, meets_constraints
from ..model.safety import Spheres
from .options import Fallback, FastPath
from .qcqp import QcqpMpc
from .rti import INACTIVE, RtiMpc


class CheckedMpc:
    """The fast path, checked: :class:`~vtol_mj.control.rti.RtiMpc`, and optionally the exact QCQP when its plan
    fails.

    Every plan of the real-time iteration is checked against the exact constraints
    (:func:`~vtol_mj.model.problem.meets_constraints`); when no QP solved, or the plan misses them by more
    than ``verify_tol`` (:data:`~vtol_mj.model.problem.VERIFY_TOL` by default: an inaccurate plan, or one that
    needed slack without the QP library proving its hard QP infeasible — a hard QP that merely ran out of
    iterations proves nothing), the plan is returned as failed (``ok`` false) for the fallback chain to
    replace. With ``exact_fallback`` (off by default) the sample is solved again instead by
    :class:`~vtol_mj.control.qcqp.QcqpMpc`, primal-warm-started from the same shifted plan, and its plan
    (marked :attr:`Fallback.EXACT`) is used and becomes both solvers' warm start. A plan's ``solve_time`` covers
    the check (and both solves); its ``qp_time`` is the real-time iteration's QPs.
    """

    def __init__(self, problem: MpcProblem, options: FastPath | None = None, **rti_options: Any):
        self.problem = problem
        self.options = options = options or FastPath()
        self.fast = RtiMpc(problem, options, **rti_options)
        self.N = self.fast.N
        # Its duals never fit (it solves only the odd sample): a cold interior-point start.
        self.exact = (QcqpMpc(problem, ipopt_options={"warm_start_init_point": "no", "mu_init": 0.1})
                      if options.exact_fallback else None)  # fmt: skip

    @property
    def previous(self) -> Plan | None:
        return self.fast.previous

    def warm_start(self, plan: Plan | None) -> None:
        """Start the next solve from ``plan`` shifted by one sample."""
        self.fast.warm_start(plan)

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None = None) -> Plan:
        """The real-time iteration's plan if it passes the exact check, else the exact solve's (or a failed plan);
        both against the sample's ``spheres`` (None: ``problem.spheres``)."""
        t0 = time.perf_counter()
        shifted_from = self.fast.previous
        plan = self.fast.solve(z0, z_ref, goal, spheres)
        if plan.ok and (
            plan.status == INACTIVE  # the relaxation's plan: the real-time iteration made this same check
            or meets_constraints(self.problem, plan.z, plan.margin, self.fast.verify_tol, spheres)
            or (plan.used_slack and plan.status == "solved" and self.fast.certified_infeasible)
        ):
            plan.solve_time = time.perf_counter() - t0  # the check included
            return plan
        if self.exact is None:  # rejected: the fallback chain replaces it
            return dataclasses.replace(plan, ok=False, status=f"{plan.status}; failed the exact check",
                                       solve_time=time.perf_counter() - t0)  # fmt: skip
        self.exact.warm_start(shifted_from)
        exact = self.exact.solve(z0, z_ref, goal, spheres)
        exact.fallback, exact.solve_time = Fallback.EXACT, time.perf_counter() - t0
        exact.qp_iterations, exact.qp_time = exact.qp_iterations + plan.qp_iterations, plan.qp_time
        self.fast.previous = exact
        return exact
