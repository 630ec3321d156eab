"""The fast path (method ``rti``): the MPC of :class:`~vtol_mj.model.problem.MpcProblem`, condensed, as a
real-time iteration of sequential convexifications of the safety constraint (:class:`RtiMpc`), each QP on the
library ``qp_solver`` (:mod:`vtol_mj.control.qp`: DAQP or OSQP)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ..model.plan import Plan, shift
from ..model.problem import (
    POSITION,
    POSITION_SLICE,
    VERIFY_TOL,
    MpcProblem,
    exact_violation,
    meets_constraints,
    predict,
    prediction_matrices,
    sample_spheres,
    terminal_constraints,
)
from ..model.safety import Spheres, TieBreak, barrier, constraint_margin, linearize_barrier
from ..model.state import N_V, N_Z
from .options import TIME_BUDGET, FastPath
from .qp import QP_CLASSES
from .solvers import QP_SOLVED, QpResult

#: The status of a plan whose relaxation (no safety rows) met the exact constraints.
INACTIVE = "solved (safety inactive)"

#: QP iterations (DAQP's active-set changes, OSQP's ADMM steps) one solve may spend over all its QPs (a sample
#: that needs more is handed on as failed: to the fallback chain, or with ``exact_fallback`` to the exact solve).
QP_BUDGET = 2000


@dataclass(frozen=True)
class _Reference:
    """What depends only on ``z_ref`` (cached per reference): it tiled over the horizon and the terminal rows'
    bounds."""

    key: bytes
    tiled: np.ndarray
    t_lo: np.ndarray
    t_hi: np.ndarray


class RtiMpc:
    """The MPC of :class:`MpcProblem`, condensed, by sequential convexification; the QPs on
    ``options.qp_solver`` (:data:`~vtol_mj.control.qp.QP_CLASSES`: DAQP or OSQP).

    The states are eliminated (``Z = Phi_N z_0 + Gamma V``): the decision is the
    input sequence ``V``, and the Hessian ``Gamma' Qb Gamma + R`` is well
    conditioned (the sparse form, with ``B_d`` entries of ``delta^4 / 24``, is not).
    First the QP without safety rows is solved: a relaxation, so when its plan meets the exact
    safety constraints (and the bounds within ``verify_tol``) with no head-on tie-break engaged,
    it is the iteration's fixed point and is returned (status ``solved (safety inactive)``,
    0 SCP iterations). Otherwise each SCP iteration first solves
    the QP with every constraint hard; only when that QP fails (infeasible, or not converged
    in ``max_qp_iter``) is it solved again with a slack on every safety, state-bound and
    terminal row under the penalty ``slack_penalty / 2 * |s|^2`` (the input box stays hard).
    The iteration stops when the planned positions move less than ``scp_tol`` [m], after
    ``options.scp_iterations`` iterations (the real-time iteration's cap), when the next iteration would end
    past ``options.time_budget``, or when the solve has spent ``qp_budget`` QP iterations over all
    its QPs. Three QP problems (relaxation, hard, soft) are set up once; iterations update values
    only, warm-started from the previous iterate (the shifted plan at the first).

    Each solve takes the sample's constrained ``spheres`` (static or stage-wise,
    :class:`~vtol_mj.model.safety.Spheres`; None: ``problem.spheres``, whose obstacle count it must keep):
    stage ``k``'s rows are linearized against stage ``k``'s spheres. The head-on tie-break is cached per goal
    and spheres (:meth:`_tie_break`): a static run computes it once.
    """

    def __init__(
        self,
        problem: MpcProblem,
        options: FastPath | None = None,
        *,
        scp_tol: float = 1e-4,
        eps: float = 1e-6,
        max_qp_iter: int = 4000,
        qp_budget: int = QP_BUDGET,
        verify_tol: float = VERIFY_TOL,
    ):
        self.problem = pr = problem
        self.options = options = options or FastPath()
        self.scp_tol, self.scp_max_iter, self.verify_tol = scp_tol, options.scp_iterations, verify_tol
        self.time_budget = options.time_budget
        self.max_qp_iter, self.qp_budget = max_qp_iter, qp_budget
        N, m, o = pr.horizon, N_V, pr.spheres.count
        self.N, self.o = N, o
        self.Phi_N, Gamma = prediction_matrices(pr)
        self.Gamma = Gamma.reshape(N * N_Z, N * m)
        self._Gamma_p = Gamma[:, POSITION].reshape(N, 3, N * m)  # positions of stages 1..N
        self._Gamma_p_flat = self._Gamma_p.reshape(N * 3, N * m)
        # The position chains are decoupled and identical (model.problem.build_problem): position
        # axis a at stage k+1 is p_free + sum_i beta[k, i] v_i[a]. Checked exactly, then used.
        G4 = self._Gamma_p.reshape(N, 3, N, m)
        self._beta = G4[:, 0, :, 0].copy()
        structured = np.zeros_like(G4)
        for a in range(3):
            structured[:, a, :, a] = self._beta
        if not np.array_equal(G4, structured):
            raise RuntimeError("the x, y, z chains of the problem are not identical and decoupled")
        # Safety coefficients in pattern order (safety_pattern): the x, y, z inputs of stages 0..k,
        # gathered from the (N, o, N, 3) broadcast of _linearize.
        self._safe_flat = np.array([((k * o + j) * N + i) * 3 + a for k in range(N) for j in range(o)
                                    for i in range(k + 1) for a in range(3)], dtype=np.int64)  # fmt: skip
        self._tie: TieBreak | None = None
        self._ref: _Reference | None = None
        self._none = np.zeros(0)
        self._primal_warm = options.qp_solver == "osqp"  # OSQP starts from a primal point; DAQP from its working set
        Qb = scipy.linalg.block_diag(*([pr.Q] * (N - 1) + [pr.Qbar]))
        self._GtQ = self.Gamma.T @ Qb
        H = self._GtQ @ self.Gamma + np.kron(np.eye(N), pr.R)
        H[np.abs(H) < 1e-14 * np.abs(H).max()] = 0.0  # the axes are decoupled: keep H block-sparse
        #: The QP's Hessian in V: ``V' H V / 2 + q' V`` is the cost (model.problem.cost) / 2 + const.
        self.H = H
        bounded = [(k, i) for k in range(N) for i in pr.bounded]
        self._Phi_b = np.array([self.Phi_N[k, i] for k, i in bounded])
        Gamma_b = np.array([Gamma[k, i].ravel() for k, i in bounded])
        self._lo_b, self._hi_b = np.tile(pr.z_lo, N), np.tile(pr.z_hi, N)
        self._T = terminal_constraints(pr, np.zeros(N_Z))[0]  # the rows do not depend on z_ref
        linear = np.vstack([Gamma_b, self._T @ Gamma[-1].reshape(N_Z, N * m)])
        self._box = np.tile(pr.v_min, N), np.tile(pr.v_max, N)
        qp = QP_CLASSES[options.qp_solver]
        self.free = qp(H, linear, N, 0, slack_weight=None, eps=eps, max_iter=max_qp_iter) if o else None
        self.hard = qp(H, linear, N, o, slack_weight=None, eps=eps, max_iter=max_qp_iter)
        self.soft = qp(H, linear, N, o, slack_weight=pr.slack_penalty, eps=eps, max_iter=max_qp_iter)
        self.previous: Plan | None = None
        #: The last solve's final hard QP was proven infeasible by the QP library (its slack is the problem's own).
        self.certified_infeasible = False
        #: [s] the last solve spent in its QP objects' ``solve`` (their data updates and the library's solve).
        self.qp_time = 0.0

    def predict(self, z0: np.ndarray, v: np.ndarray) -> np.ndarray:
        """States ``z_0..z_N`` (N+1, 14) under inputs ``v`` (N, 4)."""
        return predict(self.Phi_N, self.Gamma, z0, v)

    def linear_cost(self, z0: np.ndarray, z_ref: np.ndarray, z_free: np.ndarray | None = None) -> np.ndarray:
        """``q = Gamma' Qb (Phi_N z_0 - z_ref)``, the QP's linear cost in V (``z_free = Phi_N z_0`` if
        already computed)."""
        z_free = self.Phi_N @ z0 if z_free is None else z_free
        return self._GtQ @ (z_free.ravel() - self._reference(z_ref).tiled)

    def _tie_break(self, goal: np.ndarray, spheres: Spheres | None = None) -> TieBreak:
        """The head-on tie-break for ``goal`` about the spheres of stages 1..N (computed once per goal and centres:
        kept while the spheres are the same object or their centres equal; it does not depend on the radii, which
        the covariance tightening changes every sample)."""
        ahead = (self.problem.spheres if spheres is None else spheres).window(1, self.N + 1)
        tie = self._tie
        if (tie is None or tie.goal.tobytes() != np.asarray(goal, dtype=float).tobytes()
                or not ahead.same_centers(tie.spheres)):  # fmt: skip
            self._tie = tie = TieBreak(ahead, goal)
        return tie

    def _linearize(
        self, p_free: np.ndarray, p_bar: np.ndarray, tie: TieBreak, spheres: Spheres | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Safety rows expanded about the path ``p_bar`` (N+1, 3): coefficients (pattern order) and lower bounds.

        ``p_free`` (N+1, 3) is the path under ``V = 0`` (``p_0`` measured). Each row reads
        ``a . p_{k+1} + b . p_k >= c`` with ``p_{k+1} = p_free_{k+1} + sum_i beta_{k,i} v_i``
        (:attr:`_beta`), divided by ``|a| = 2 |p_bar - c|`` so that margins are in metres. Its
        coefficient on axis ``a`` of ``v_i`` is ``a_a beta_{k,i} + b_a beta_{k-1,i}``: a broadcast,
        no matrix product. Stage-wise ``spheres``: ``H(p_{k+1}, t_{k+1})`` about stage ``k+1``'s spheres,
        ``H(p_k, t_k)`` about stage ``k``'s (``tie`` made for stages 1..N, :meth:`_tie_break`).
        """
        pr, N, o = self.problem, self.N, self.o
        spheres = pr.spheres if spheres is None else spheres
        if o == 0:
            return np.zeros(0), np.zeros(0)
        # H(p_{k+1}) is expanded about the tie-broken points: conservative for any point. The
        # concave -(1 - gamma) H(p_k) is expanded about the plan itself, so that the rows are exact
        # at a fixed point of the iteration.
        g, h0 = linearize_barrier(tie.points(p_bar[1:]), spheres.window(1, N + 1))  # (N, o, 3), (N, o)
        scale = 1.0 / np.maximum(np.linalg.norm(g, axis=2), 1e-6)
        lower = -h0 - (g @ p_free[1:, :, None])[..., 0]
        coef = (g * scale[..., None])[:, :, None, :] * self._beta[:, None, :, None]  # (N, o, N, 3)
        if pr.safety == "cbf":
            decay = 1.0 - pr.gamma
            lower[0] += decay * barrier(p_free[0], spheres.at(0))  # p_0 is measured: H(p_0) is exact
            g_k, h0_k = linearize_barrier(np.repeat(p_bar[1:N, None, :], o, axis=1), spheres.window(1, N))
            lower[1:] += decay * (h0_k + (g_k @ p_free[1:N, :, None])[..., 0])
            coef[1:] -= (decay * g_k * scale[1:, :, None])[:, :, None, :] * self._beta[:-1, None, :, None]
        return coef.ravel()[self._safe_flat], (lower * scale).ravel()

    def positions(self, p_free: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Planned positions ``p_0..p_N`` (N+1, 3) under inputs ``v`` (N, 4), from the free path."""
        out = p_free.copy()
        out[1:] += (self._Gamma_p_flat @ v.ravel()).reshape(self.N, 3)
        return out

    def _shifted(self, z_ref: np.ndarray) -> np.ndarray:
        """The last plan's inputs shifted by one sample (zeros before the first plan)."""
        return shift(self.previous, self.problem, z_ref)[1] if self.previous is not None else np.zeros((self.N, N_V))

    def _reference(self, z_ref: np.ndarray) -> _Reference:
        """What depends only on ``z_ref`` (cached)."""
        if self._ref is None or self._ref.key != z_ref.tobytes():
            _, t_lo, t_hi = terminal_constraints(self.problem, z_ref)
            self._ref = _Reference(z_ref.tobytes(), np.tile(z_ref, self.N), t_lo, t_hi)
        return self._ref

    def warm_start(self, plan: Plan | None) -> None:
        """Linearize the next solve about ``plan`` shifted by one sample."""
        self.previous = plan

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None = None) -> Plan:
        """Solve the MPC from the measured ``z0`` towards ``z_ref`` (14,), keeping out of the sample's
        ``spheres`` (None: ``problem.spheres``)."""
        t0 = time.perf_counter()
        pr, N, m = self.problem, self.N, N_V
        spheres = sample_spheres(pr, spheres)
        tie = self._tie_break(goal, spheres)
        z_free = self.Phi_N @ z0
        p_free = np.empty((N + 1, 3))
        p_free[0], p_free[1:] = z0[POSITION_SLICE], z_free[:, POSITION_SLICE]
        ref = self._reference(z_ref)
        q_v = self.linear_cost(z0, z_ref, z_free)
        zb = self._Phi_b @ z0
        zt = self._T @ z_free[-1]
        fixed = (q_v, *self._box, np.concatenate([self._lo_b - zb, ref.t_lo - zt]),
                 np.concatenate([self._hi_b - zb, ref.t_hi - zt]))  # fmt: skip
        status, qp_iters, it, v, slack, cut = "unsolved", 0, 0, None, np.zeros((N, self.o)), False
        self.certified_infeasible = False
        self.qp_time = 0.0
        terminal_slack = 0.0
        v_bar: np.ndarray | None = None  # the shifted plan: computed when needed (DAQP warm-starts without it)
        if self.free is not None:
            # The QP without safety rows is a relaxation: if its optimum meets the exact safety
            # constraints away from any head-on tie-break, the rows linearized about it hold at it, so
            # it is the fixed point the iteration below would reach, and no linearization is needed.
            if self._primal_warm:
                v_bar = self._shifted(z_ref)
            res = self._qp(self.free, *fixed, self._none, self._none, None if v_bar is None else v_bar.ravel())
            qp_iters = res.iterations
            if res.status == "solved":
                v = res.x.reshape(N, m)
                p = self.positions(p_free, v)
                margin = constraint_margin(p, spheres, pr.safety, pr.gamma)
                if margin.min() >= 0.0 and not tie.turns(p[1:]).any():
                    z = predict(self.Phi_N, self.Gamma, z0, v, z_free)
                    _, violation = exact_violation(pr, z, margin)
                    if meets_constraints(pr, z, margin, self.verify_tol, spheres):
                        elapsed = time.perf_counter() - t0
                        plan = Plan(v, slack, margin, violation, INACTIVE, 0, int(qp_iters), elapsed, True, z=z,
                                    qp_time=self.qp_time)  # fmt: skip
                        return self._keep(plan)
            v = None
        if v_bar is None:
            v_bar = self._shifted(z_ref)
        p_bar = self.positions(p_free, v_bar)
        t_iter = time.perf_counter()
        for it in range(1, self.scp_max_iter + 1):
            if it > 1 and (now := time.perf_counter()) + (now - t_iter) / (it - 1) > t0 + self.time_budget:
                status += f" {TIME_BUDGET}"  # the next iteration would not end within the budget
                it, cut = it - 1, True
                break
            coef, lower = self._linearize(p_free, p_bar, tie, spheres)
            left = min(self.max_qp_iter, self.qp_budget - qp_iters)
            if left < 1:  # the sample's QP budget is spent
                break
            v_warm = v_bar.ravel() if v is None else v.ravel()
            res = self._qp(self.hard, *fixed, coef, lower, v_warm, left)
            qp_iters += res.iterations
            status = res.status
            softened = False
            self.certified_infeasible = status == "primal infeasible"
            if status not in QP_SOLVED and qp_iters < self.qp_budget:
                res = self._qp(self.soft, *fixed, coef, lower, v_warm, min(self.max_qp_iter, self.qp_budget - qp_iters))
                qp_iters += res.iterations
                status = res.status
                softened = True
            if status not in QP_SOLVED:
                break
            v = res.x[: N * m].reshape(N, m)
            slack, terminal_slack = np.zeros((N, self.o)), 0.0
            if softened:
                s_all = np.abs(res.x[N * m :])
                slack = s_all[: N * self.o].reshape(N, self.o)
                terminal_slack = float(np.max(s_all[N * self.o :], initial=0.0))  # bounds and terminal rows
            p_new = self.positions(p_free, v)
            step = np.max(np.abs(p_new - p_bar))
            p_bar = p_new
            if step < self.scp_tol or qp_iters >= self.qp_budget:
                break
        ok = v is not None
        if v is None:  # no QP solved: keep the shifted plan
            v = v_bar
        z = predict(self.Phi_N, self.Gamma, z0, v, z_free)
        margin, violation = exact_violation(pr, z, spheres=spheres)
        elapsed = time.perf_counter() - t0
        plan = Plan(v, slack, margin, violation, status, it, int(qp_iters), elapsed, ok, z=z,
                    terminal_slack=terminal_slack, budget_cut=cut, qp_time=self.qp_time)  # fmt: skip
        return self._keep(plan)

    def _qp(self, qp, *args) -> QpResult:
        """``qp.solve(*args)``, its wall time added to :attr:`qp_time`."""
        t = time.perf_counter()
        res = qp.solve(*args)
        self.qp_time += time.perf_counter() - t
        return res

    def _keep(self, plan: Plan) -> Plan:
        self.previous = plan
        return plan
