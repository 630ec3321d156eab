"""The fast path: the MPC of :class:`~vtol_mj.model.problem.MpcProblem`, condensed, by sequential
convexification of the safety constraint (see :class:`OsqpMpc`), each QP on DAQP or OSQP."""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from ..model.plan import Plan, shift
from ..model.problem import (
    VERIFY_TOL,
    MpcProblem,
    exact_violation,
    meets_constraints,
    predict,
    prediction_matrices,
    terminal_constraints,
)
from ..model.safety import TieBreak, barrier, constraint_margin, linearize_barrier
from ..model.state import N_V, N_Z, Z_POSITION
from .options import TIME_BUDGET
from .solvers import OSQP_SOLVED, osqp_setup, osqp_solve

P = list(Z_POSITION)
#: The status of a plan whose relaxation (no safety rows) met the exact constraints.
INACTIVE = "solved (safety inactive)"

#: ADMM iterations one OsqpMpc solve may spend over all its QPs (the checked path hands a sample
#: that needs more to the exact solve, which is then cheaper).
QP_BUDGET = 2000


class _CondensedQP:
    """One OSQP problem over ``V`` (N*4) and, if ``slack_weight`` is given, slacks.

    Rows: the input box on V; dense linear rows ``lo <= L V <= hi`` (state bounds, then
    terminal constraints); safety rows ``c . V (+ s) >= lower``, whose pattern is the x, y, z
    inputs of stages 0..k. With ``slack_weight``, every safety and linear row gets a slack
    entering the cost as ``slack_weight / 2 * s^2``, otherwise free, so an inactive row keeps
    ``s = 0`` with a zero multiplier.
    """

    def __init__(
        self,
        H: np.ndarray,
        linear: np.ndarray,
        N: int,
        o: int,
        *,
        slack_weight: float | None,
        eps: float,
        max_iter: int,
    ):
        m = N_V
        nv = N * m
        soft = slack_weight is not None
        self.n_safe = N * o if soft else 0
        ns = self.n_safe + (len(linear) if soft else 0)
        self.nv, self.ns, self.max_iter = nv, ns, max_iter
        rows, cols, vals = list(range(nv)), list(range(nv)), [1.0] * nv
        row = nv
        for r, g in enumerate(linear):
            nz = np.flatnonzero(g)
            rows += [row] * len(nz)
            cols += list(nz)
            vals += list(g[nz])
            if soft:
                rows.append(row)
                cols.append(nv + self.n_safe + r)
                vals.append(1.0)
            row += 1
        self.row_safe = row
        safe_coo: list[int] = []
        for k in range(N):
            vcols = [j * m + a for j in range(k + 1) for a in range(3)]
            for j in range(o):
                safe_coo += range(len(vals), len(vals) + len(vcols))
                rows += [row] * len(vcols)
                cols += vcols
                vals += [1.0] * len(vcols)
                if self.n_safe:
                    rows.append(row)
                    cols.append(nv + k * o + j)
                    vals.append(1.0)
                row += 1
        r_, c_, v_ = np.array(rows), np.array(cols), np.array(vals)
        order = np.lexsort((r_, c_))  # CSC order: by column, then row
        self.A_data = v_[order]
        A = sp.csc_matrix((self.A_data, (r_[order], c_[order])), shape=(row, nv + ns))
        if not (np.array_equal(A.indices, r_[order]) and A.nnz == len(v_)):
            raise RuntimeError("OSQP constraint pattern is not in canonical CSC order")
        self.A = A
        position = np.empty(len(order), dtype=np.int64)
        position[order] = np.arange(len(order))
        self.safe_idx = position[np.array(safe_coo, dtype=np.int64)]  # safety coefficients in A.data
        self.q = np.zeros(nv + ns)
        self.l = np.full(row, -np.inf)
        self.u = np.full(row, np.inf)
        blocks = [sp.csc_matrix(H)] + ([sp.identity(ns, format="csc") * slack_weight] if ns else [])
        # Termination is checked every 5 iterations (OSQP's default is 25): a warm-started solve
        # often converges in a few.
        P = sp.triu(sp.block_diag(blocks, format="csc"), format="csc")
        self.solver = osqp_setup(P, self.q, A, self.l, self.u, eps=eps, max_iter=max_iter, check_termination=5)

    def solve(self, q_v, box_lo, box_hi, linear_lo, linear_hi, safe_coef, safe_lower, v_warm, max_iter=None):
        """Write the values (the pattern never changes) and solve from ``v_warm``; returns OSQP's result."""
        nv, rs = self.nv, self.row_safe
        if max_iter is not None and max_iter != self.max_iter:
            self.solver.update_settings(max_iter=max_iter)
            self.max_iter = max_iter
        self.q[:nv] = q_v
        self.l[:nv], self.u[:nv] = box_lo, box_hi
        self.l[nv:rs], self.u[nv:rs] = linear_lo, linear_hi
        self.l[rs:] = safe_lower
        self.A_data[self.safe_idx] = safe_coef
        self.solver.update(q=self.q, l=self.l, u=self.u, Ax=self.A_data)
        self.solver.warm_start(x=np.concatenate([v_warm, np.zeros(self.ns)]))
        return osqp_solve(self.solver)


def safety_pattern(N: int, o: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of each safety coefficient, in the order :meth:`OsqpMpc._linearize` gives them:
    the row of stage k and obstacle j holds the x, y, z inputs of stages 0..k."""
    r, c = [], []
    for k in range(N):
        vcols = [j * N_V + a for j in range(k + 1) for a in range(3)]
        for j in range(o):
            r += [k * o + j] * len(vcols)
            c += vcols
    return np.array(r, dtype=np.int64), np.array(c, dtype=np.int64)


class _DaqpQP:
    """The same condensed QP as :class:`_CondensedQP`, dense, on DAQP (a dual active-set method).

    The variable is ``V``; the input box on V is DAQP's simple bounds, the linear rows (state bounds,
    terminal rows) and the safety rows a dense matrix whose safety block is rewritten in place. DAQP
    keeps its working set between solves, so a solve starts from the active set of the previous one
    (the previous SCP iteration, or the previous sample): near an active constraint it adds or drops
    a few constraints instead of iterating to a tolerance.

    With ``slack_weight`` the rows are DAQP's *soft* constraints: no slack variables, the same cost
    per solve as the hard QP. With per-row weights ``rho_i = 1 / slack_weight`` (``soft_weights``)
    DAQP penalizes a row's violation ``e_i`` as ``e_i^2 / (2 rho_i)``: exactly the penalty
    ``slack_weight / 2 * e_i^2`` of :class:`_CondensedQP`'s slacks (DAQP's global ``rho_soft`` would
    weigh rows normalized in the metric of ``H`` instead; a test compares the two solvers). The
    returned slacks are the violations, read off the solution.
    After a failed solve (infeasible, iteration limit) the next one starts from an empty working set
    (DAQP's documented reset: the sense flags passed again).

    Rewriting the constraint matrix costs DAQP a product with the factor of ``H`` over all its rows
    (0.5 ms with the 140 state-bound rows at N = 20, 0.1 ms with 20 rows). So a QP with safety rows
    is solved by constraint generation: the safety rows and a few slots for linear rows — a
    relaxation of the full QP: when its solution meets every other linear row within DAQP's
    tolerance, it is the full QP's solution (for the soft QP too: a met row's penalty and its
    gradient vanish). Linear rows it violates are added to the slots (grown when full) and the
    relaxation solved again; the slots are kept for the next solve (the rows active at the last
    sample are likely active at this one). Only after :attr:`ROUNDS` rounds is the QP solved with
    every row. The linear rows never change and are set up once.
    """

    #: Linear rows the relaxation holds at first (it grows when they overflow).
    SLOTS = 24
    #: Rounds of constraint generation before the full QP is solved instead.
    ROUNDS = 6

    def __init__(self, H: np.ndarray, linear: np.ndarray, N: int, o: int, *, slack_weight: float | None, eps: float,
                 max_iter: int):  # fmt: skip
        nv, n_lin, n_safe = N * N_V, len(linear), N * o
        self.nv, self.max_iter, self.eps = nv, max_iter, eps
        self.soft = slack_weight is not None
        self.weight = slack_weight
        self.linear, self.H, self.n_safe = linear, H, n_safe
        self._safe_rows, self._safe_cols = safety_pattern(N, o)
        self.full = self._model(np.vstack([linear, np.zeros((n_safe, nv))]))
        self._full_rows = self._safe_rows + n_lin
        self.reduced: _DaqpModel | None = None
        self._in_slots: list[int] = []
        if n_safe:
            self._make_reduced(min(self.SLOTS, n_lin))

    def _model(self, A: np.ndarray) -> _DaqpModel:
        return _DaqpModel(self.H, A, self.nv, self.eps, self.max_iter, slack_weight=self.weight)

    def _make_reduced(self, slots: int) -> None:
        """(Re)build the relaxation with room for ``slots`` linear rows, holding those in the slots now."""
        self.slots = slots
        A = np.zeros((slots + self.n_safe, self.nv))
        # An empty slot holds a placeholder row with infinite bounds: not a zero row, which DAQP's row
        # normalization would divide by (the solve then ends "optimal" at a point far outside the rows).
        A[:slots, 0] = 1.0
        A[: len(self._in_slots)] = self.linear[self._in_slots]
        self.reduced = self._model(A)
        self._reduced_rows = self._safe_rows + slots

    def solve(self, q_v, box_lo, box_hi, linear_lo, linear_hi, safe_coef, safe_lower, v_warm, max_iter=None):
        """Write the values and solve; returns an OSQP-like result (``x`` = V, then with ``slack_weight``
        the slacks of the safety and linear rows; ``info.status``, ``info.iter``)."""
        if max_iter is not None and max_iter != self.max_iter:
            self.max_iter = max(int(max_iter), 1)
            for model in (self.full, self.reduced):
                if model is not None:
                    model.settings(iter_limit=self.max_iter)
        iterations = 0
        if self.reduced is not None:
            tol = self.eps * np.maximum(1.0, np.maximum(np.abs(linear_lo), np.abs(linear_hi)))
            for _ in range(self.ROUNDS):
                red = self.reduced
                red.A[self._reduced_rows, self._safe_cols] = safe_coef
                slot_lo, slot_hi = np.full(self.slots, -np.inf), np.full(self.slots, np.inf)
                k = len(self._in_slots)
                slot_lo[:k], slot_hi[:k] = linear_lo[self._in_slots], linear_hi[self._in_slots]
                x, status, it = red.solve(q_v, box_lo, box_hi, slot_lo, slot_hi, safe_lower, update_A=True)
                iterations += it
                if status == "primal infeasible":  # a relaxation is infeasible: so is the full QP
                    return _result(x, status, iterations)
                if status != "solved":
                    break
                Lv = self.linear @ x
                violated = np.flatnonzero((Lv < linear_lo - tol) | (Lv > linear_hi + tol))
                new = [int(r) for r in violated if r not in self._in_slots]
                if not new:
                    return self._with_slacks(
                        x, status, iterations, Lv, linear_lo, linear_hi, red.A[self.slots :], safe_lower
                    )
                self._in_slots += new
                if len(self._in_slots) > self.slots:  # grow the room (a new workspace, set up once)
                    self._make_reduced(min(2 * len(self._in_slots), len(self.linear)))
                else:
                    red.A[k : len(self._in_slots)] = self.linear[new]
        update_A = bool(len(safe_coef))
        if update_A:
            self.full.A[self._full_rows, self._safe_cols] = safe_coef
        x, status, it = self.full.solve(q_v, box_lo, box_hi, linear_lo, linear_hi, safe_lower, update_A=update_A)
        Lv = self.linear @ x
        return self._with_slacks(x, status, iterations + it, Lv, linear_lo, linear_hi, self.full.A[len(self.linear) :],
                                 safe_lower)  # fmt: skip

    def _with_slacks(self, x, status, iterations, Lv, linear_lo, linear_hi, A_safe, safe_lower) -> SimpleNamespace:
        if not self.soft:
            return _result(x, status, iterations)
        s_safe = np.maximum(safe_lower - A_safe @ x, 0.0)
        s_lin = np.maximum(np.maximum(linear_lo - Lv, Lv - linear_hi), 0.0)
        return _result(np.concatenate([x, s_safe, s_lin]), status, iterations)


def _result(x: np.ndarray, status: str, iterations: int) -> SimpleNamespace:
    return SimpleNamespace(x=x, info=SimpleNamespace(status=status, iter=iterations))


class _DaqpModel:
    """One DAQP workspace: simple bounds on the first ``nv`` variables, rows ``[linear; safety]``
    (with ``slack_weight`` soft: DAQP's sense flag 8, penalty ``slack_weight / 2`` times a row's
    squared violation; the simple bounds stay hard)."""

    STATUS = {1: "solved", 2: "solved", -1: "primal infeasible", -4: "maximum iterations reached"}
    SOFT = 8

    def __init__(self, H: np.ndarray, A: np.ndarray, nv: int, eps: float, max_iter: int, *,
                 slack_weight: float | None = None):  # fmt: skip
        import daqp

        self.A, self.nv = A, nv
        self.f = np.zeros(A.shape[1])
        self.bu = np.full(nv + len(A), np.inf)
        self.bl = np.full(nv + len(A), -np.inf)
        self.sense = np.zeros(nv + len(A), dtype=np.int32)
        if slack_weight is not None:
            self.sense[nv:] = self.SOFT
        self.model = daqp.Model()
        self.model.setup(H, self.f, A, self.bu, self.bl, self.sense)
        if slack_weight is not None:
            rho = np.full(len(self.sense), 1.0 / slack_weight)
            self.model.soft_weights(rho_l=rho, rho_u=rho)
        self.settings(primal_tol=eps, iter_limit=max_iter)
        self._cold = False  # the next solve starts from an empty working set

    def settings(self, **values) -> None:
        self.model.settings = values

    def solve(self, q_v, box_lo, box_hi, linear_lo, linear_hi, safe_lower, *, update_A: bool):
        """Solve with these values: ``(x, status, iterations)``."""
        nv, n_lin = self.nv, len(linear_lo)
        self.f[:nv] = q_v
        self.bl[:nv], self.bu[:nv] = box_lo, box_hi
        self.bl[nv : nv + n_lin], self.bu[nv : nv + n_lin] = linear_lo, linear_hi
        self.bl[nv + n_lin :] = safe_lower
        data = dict(f=self.f, bupper=self.bu, blower=self.bl)
        if update_A:
            data["A"] = self.A
        if self._cold:
            data["sense"] = self.sense
        # The update's presolve may already prove a row unattainable within the simple bounds (exit
        # flag -1): the solve after it would return a meaningless "optimal" point.
        update_flag = int(self.model.update(**data))
        if update_flag < 0:
            self._cold = True
            return np.full(nv, np.nan), self.STATUS.get(update_flag, f"failed (DAQP update {update_flag})"), 0
        x, _, exitflag, info = self.model.solve()
        self._cold = int(exitflag) < 0
        status = self.STATUS.get(int(exitflag), f"failed (DAQP exit flag {exitflag})")
        return np.asarray(x), status, int(info["iterations"])


#: The QP solvers of the fast path, by ``controller.qp_solver``.
QP_SOLVERS: dict[str, type[_CondensedQP] | type[_DaqpQP]] = {"osqp": _CondensedQP, "daqp": _DaqpQP}


class OsqpMpc:
    """The MPC of :class:`MpcProblem`, condensed, by sequential convexification; the QPs on
    ``qp_solver`` (:data:`QP_SOLVERS`: DAQP or OSQP; the class name is historical).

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
    ``scp_max_iter`` iterations, or when the solve has spent ``qp_budget`` QP iterations over all
    its QPs. Three QP problems (relaxation, hard, soft) are set up once; iterations update values
    only, warm-started from the previous iterate (the shifted plan at the first).
    """

    def __init__(
        self,
        problem: MpcProblem,
        *,
        scp_tol: float = 1e-4,
        scp_max_iter: int = 10,
        eps: float = 1e-6,
        max_qp_iter: int = 4000,
        qp_budget: int = QP_BUDGET,
        qp_solver: str = "osqp",
        verify_tol: float = VERIFY_TOL,
        time_budget: float = math.inf,
    ):
        self.problem = pr = problem
        self.scp_tol, self.scp_max_iter, self.verify_tol = scp_tol, scp_max_iter, verify_tol
        self.time_budget = time_budget
        self.max_qp_iter, self.qp_budget = max_qp_iter, qp_budget
        N, m, o = pr.horizon, N_V, pr.spheres.count
        self.N, self.o = N, o
        self.Phi_N, Gamma = prediction_matrices(pr)
        self.Gamma = Gamma.reshape(N * N_Z, N * m)
        self._Gamma_p = Gamma[:, P].reshape(N, 3, N * m)  # positions of stages 1..N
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
        self._ref: SimpleNamespace | None = None
        self._none = np.zeros(0)
        self._primal_warm = qp_solver == "osqp"  # OSQP starts from a primal point; DAQP from its working set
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
        qp = QP_SOLVERS[qp_solver]
        self.free = qp(H, linear, N, 0, slack_weight=None, eps=eps, max_iter=max_qp_iter) if o else None
        self.hard = qp(H, linear, N, o, slack_weight=None, eps=eps, max_iter=max_qp_iter)
        self.soft = qp(H, linear, N, o, slack_weight=pr.slack_penalty, eps=eps, max_iter=max_qp_iter)
        self.previous: Plan | None = None
        #: The last solve's final hard QP was proven infeasible by OSQP (its slack is the problem's own).
        self.certified_infeasible = False

    def predict(self, z0: np.ndarray, v: np.ndarray) -> np.ndarray:
        """States ``z_0..z_N`` (N+1, 14) under inputs ``v`` (N, 4)."""
        return predict(self.Phi_N, self.Gamma, z0, v)

    def linear_cost(self, z0: np.ndarray, z_ref: np.ndarray, z_free: np.ndarray | None = None) -> np.ndarray:
        """``q = Gamma' Qb (Phi_N z_0 - z_ref)``, the QP's linear cost in V (``z_free = Phi_N z_0`` if
        already computed)."""
        z_free = self.Phi_N @ z0 if z_free is None else z_free
        return self._GtQ @ (z_free.ravel() - self._reference(z_ref).tiled)

    def _tie_break(self, goal: np.ndarray) -> TieBreak:
        """The head-on tie-break for ``goal`` (computed once per goal)."""
        if self._tie is None or self._tie.goal.tobytes() != np.asarray(goal, dtype=float).tobytes():
            self._tie = TieBreak(self.problem.spheres, goal)
        return self._tie

    def _linearize(self, p_free: np.ndarray, p_bar: np.ndarray, tie: TieBreak) -> tuple[np.ndarray, np.ndarray]:
        """Safety rows expanded about the path ``p_bar`` (N+1, 3): coefficients (pattern order) and lower bounds.

        ``p_free`` (N+1, 3) is the path under ``V = 0`` (``p_0`` measured). Each row reads
        ``a . p_{k+1} + b . p_k >= c`` with ``p_{k+1} = p_free_{k+1} + sum_i beta_{k,i} v_i``
        (:attr:`_beta`), divided by ``|a| = 2 |p_bar - c|`` so that margins are in metres. Its
        coefficient on axis ``a`` of ``v_i`` is ``a_a beta_{k,i} + b_a beta_{k-1,i}``: a broadcast,
        no matrix product.
        """
        pr, N, o = self.problem, self.N, self.o
        if o == 0:
            return np.zeros(0), np.zeros(0)
        # H(p_{k+1}) is expanded about the tie-broken points: conservative for any point. The
        # concave -(1 - gamma) H(p_k) is expanded about the plan itself, so that the rows are exact
        # at a fixed point of the iteration.
        g, h0 = linearize_barrier(tie.points(p_bar[1:]), pr.spheres)  # (N, o, 3), (N, o)
        scale = 1.0 / np.maximum(np.linalg.norm(g, axis=2), 1e-6)
        lower = -h0 - (g @ p_free[1:, :, None])[..., 0]
        coef = (g * scale[..., None])[:, :, None, :] * self._beta[:, None, :, None]  # (N, o, N, 3)
        if pr.safety == "cbf":
            decay = 1.0 - pr.gamma
            lower[0] += decay * barrier(p_free[0], pr.spheres)  # p_0 is measured: H(p_0) is exact
            g_k, h0_k = linearize_barrier(np.repeat(p_bar[1:N, None, :], o, axis=1), pr.spheres)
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

    def _reference(self, z_ref: np.ndarray) -> SimpleNamespace:
        """What depends only on ``z_ref``: it tiled over the horizon and the terminal rows' bounds (cached)."""
        if self._ref is None or self._ref.key != z_ref.tobytes():
            _, t_lo, t_hi = terminal_constraints(self.problem, z_ref)
            self._ref = SimpleNamespace(key=z_ref.tobytes(), tiled=np.tile(z_ref, self.N), t_lo=t_lo, t_hi=t_hi)
        return self._ref

    def warm_start(self, plan: Plan | None) -> None:
        """Linearize the next solve about ``plan`` shifted by one sample."""
        self.previous = plan

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray) -> Plan:
        """Solve the MPC from the measured ``z0`` towards ``z_ref`` (14,)."""
        t0 = time.perf_counter()
        pr, N, m = self.problem, self.N, N_V
        tie = self._tie_break(goal)
        z_free = self.Phi_N @ z0
        p_free = np.empty((N + 1, 3))
        p_free[0], p_free[1:] = z0[P], z_free[:, P]
        ref = self._reference(z_ref)
        q_v = self.linear_cost(z0, z_ref, z_free)
        zb = self._Phi_b @ z0
        zt = self._T @ z_free[-1]
        fixed = (q_v, *self._box, np.concatenate([self._lo_b - zb, ref.t_lo - zt]),
                 np.concatenate([self._hi_b - zb, ref.t_hi - zt]))  # fmt: skip
        status, qp_iters, it, v, slack = "unsolved", 0, 0, None, np.zeros((N, self.o))
        self.certified_infeasible = False
        terminal_slack = 0.0
        v_bar: np.ndarray | None = None  # the shifted plan: computed when needed (DAQP warm-starts without it)
        if self.free is not None:
            # The QP without safety rows is a relaxation: if its optimum meets the exact safety
            # constraints away from any head-on tie-break, the rows linearized about it hold at it, so
            # it is the fixed point the iteration below would reach, and no linearization is needed.
            if self._primal_warm:
                v_bar = self._shifted(z_ref)
            res = self.free.solve(*fixed, self._none, self._none, None if v_bar is None else v_bar.ravel())
            qp_iters = res.info.iter
            if res.info.status == "solved":
                v = res.x.reshape(N, m)
                p = self.positions(p_free, v)
                margin = constraint_margin(p, pr.spheres, pr.safety, pr.gamma)
                if margin.min() >= 0.0 and not tie.turns(p[1:]).any():
                    z = predict(self.Phi_N, self.Gamma, z0, v, z_free)
                    _, violation = exact_violation(pr, z, margin)
                    if meets_constraints(pr, z, margin, self.verify_tol):
                        elapsed = time.perf_counter() - t0
                        plan = Plan(v, slack, margin, violation, INACTIVE, 0, int(qp_iters), elapsed, True, z=z)
                        return self._keep(plan)
            v = None
        if v_bar is None:
            v_bar = self._shifted(z_ref)
        p_bar = self.positions(p_free, v_bar)
        t_iter = time.perf_counter()
        for it in range(1, self.scp_max_iter + 1):
            if it > 1 and (now := time.perf_counter()) + (now - t_iter) / (it - 1) > t0 + self.time_budget:
                status += f" {TIME_BUDGET}"  # the next iteration would not end within the budget
                it -= 1
                break
            coef, lower = self._linearize(p_free, p_bar, tie)
            left = min(self.max_qp_iter, self.qp_budget - qp_iters)
            if left < 1:  # the sample's QP budget is spent
                break
            v_warm = v_bar.ravel() if v is None else v.ravel()
            res = self.hard.solve(*fixed, coef, lower, v_warm, left)
            qp_iters += res.info.iter
            status = res.info.status
            softened = False
            self.certified_infeasible = status == "primal infeasible"
            if status not in OSQP_SOLVED and qp_iters < self.qp_budget:
                res = self.soft.solve(*fixed, coef, lower, v_warm, min(self.max_qp_iter, self.qp_budget - qp_iters))
                qp_iters += res.info.iter
                status = res.info.status
                softened = True
            if status not in OSQP_SOLVED:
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
        margin, violation = exact_violation(pr, z)
        elapsed = time.perf_counter() - t0
        plan = Plan(
            v, slack, margin, violation, status, it, int(qp_iters), elapsed, ok, z=z, terminal_slack=terminal_slack
        )
        return self._keep(plan)

    def _keep(self, plan: Plan) -> Plan:
        self.previous = plan
        return plan
