"""The condensed QP of the real-time iteration (:class:`~vtol_mj.control.rti.RtiMpc`), one class per QP
library: :class:`OsqpQp` (OSQP, ADMM) and :class:`DaqpQp` (DAQP, a dual active-set method). The same rows and
cost on both; each solve returns a :class:`~vtol_mj.control.solvers.QpResult`."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..model.state import N_V
from .solvers import QpResult, osqp_setup, osqp_solve

Array = NDArray[np.float64]


class OsqpQp:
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

    def solve(self, q_v: Array, box_lo: Array, box_hi: Array, linear_lo: Array, linear_hi: Array, safe_coef: Array,
              safe_lower: Array, v_warm: Array | None, max_iter: int | None = None) -> QpResult:  # fmt: skip
        """Write the values (the pattern never changes) and solve from ``v_warm``."""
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
    """(row, column) of each safety coefficient, in the order :meth:`~vtol_mj.control.rti.RtiMpc._linearize` gives them:
    the row of stage k and obstacle j holds the x, y, z inputs of stages 0..k."""
    r, c = [], []
    for k in range(N):
        vcols = [j * N_V + a for j in range(k + 1) for a in range(3)]
        for j in range(o):
            r += [k * o + j] * len(vcols)
            c += vcols
    return np.array(r, dtype=np.int64), np.array(c, dtype=np.int64)


class DaqpQp:
    """The same condensed QP as :class:`OsqpQp`, dense, on DAQP (a dual active-set method).

    The variable is ``V``; the input box on V is DAQP's simple bounds, the linear rows (state bounds,
    terminal rows) and the safety rows a dense matrix whose safety block is rewritten in place. DAQP
    keeps its working set between solves, so a solve starts from the active set of the previous one
    (the previous SCP iteration, or the previous sample): near an active constraint it adds or drops
    a few constraints instead of iterating to a tolerance.

    With ``slack_weight`` the rows are DAQP's *soft* constraints: no slack variables, the same cost
    per solve as the hard QP. With per-row weights ``rho_i = 1 / slack_weight`` (``soft_weights``)
    DAQP penalizes a row's violation ``e_i`` as ``e_i^2 / (2 rho_i)``: exactly the penalty
    ``slack_weight / 2 * e_i^2`` of :class:`OsqpQp`'s slacks (DAQP's global ``rho_soft`` would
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

    def solve(self, q_v: Array, box_lo: Array, box_hi: Array, linear_lo: Array, linear_hi: Array, safe_coef: Array,
              safe_lower: Array, v_warm: Array | None, max_iter: int | None = None) -> QpResult:  # fmt: skip
        """Write the values and solve: ``x`` = V, then with ``slack_weight`` the slacks of the safety and linear
        rows."""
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
                    return QpResult(x, status, iterations)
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

    def _with_slacks(self, x: Array, status: str, iterations: int, Lv: Array, linear_lo: Array, linear_hi: Array,
                     A_safe: Array, safe_lower: Array) -> QpResult:  # fmt: skip
        if not self.soft:
            return QpResult(x, status, iterations)
        s_safe = np.maximum(safe_lower - A_safe @ x, 0.0)
        s_lin = np.maximum(np.maximum(linear_lo - Lv, Lv - linear_hi), 0.0)
        return QpResult(np.concatenate([x, s_safe, s_lin]), status, iterations)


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

    def settings(self, **values: float) -> None:
        self.model.settings = values

    def solve(self, q_v: Array, box_lo: Array, box_hi: Array, linear_lo: Array, linear_hi: Array, safe_lower: Array,
              *, update_A: bool) -> tuple[Array, str, int]:  # fmt: skip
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


#: The QP libraries of the real-time iteration, by ``controller.qp_solver``.
QP_CLASSES: dict[str, type[OsqpQp] | type[DaqpQp]] = {"osqp": OsqpQp, "daqp": DaqpQp}
