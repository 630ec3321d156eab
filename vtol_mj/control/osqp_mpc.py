"""The fast path: the MPC of :class:`~vtol_mj.model.problem.MpcProblem`, condensed, by sequential
convexification of the safety constraint (see :class:`OsqpMpc`), each QP on DAQP or OSQP."""

from __future__ import annotations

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
    prediction_matrices,
    terminal_constraints,
)
from ..model.safety import barrier, linearize_barrier, tie_broken_points
from ..model.state import N_V, N_Z, Z_POSITION
from .solvers import OSQP_SOLVED, osqp_setup, osqp_solve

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
        """Write the values (the pattern never changes) and solve; returns OSQP's result."""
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

    Variables ``[V, s_safe, s_linear]`` (the slacks only with ``slack_weight``); the input box on V
    is DAQP's simple bounds, the linear and safety rows a dense matrix whose safety block is
    rewritten in place. DAQP keeps its working set between solves, so a solve starts from the active
    set of the previous one (the previous SCP iteration, or the previous sample): near an active
    constraint it adds or drops a few constraints instead of iterating to a tolerance.

    Rewriting the constraint matrix costs DAQP a product with the factor of ``H`` over all its rows
    (1 ms with the 140 state-bound rows at N = 20, 0.1 ms for a solve without it). So the hard QP
    is first solved with the safety rows alone — a relaxation: when its solution meets the linear
    rows (state bounds, terminal rows) within DAQP's tolerance it is the full QP's solution — and
    only otherwise with every row. The linear rows never change and are set up once.
    """

    def __init__(self, H: np.ndarray, linear: np.ndarray, N: int, o: int, *, slack_weight: float | None, eps: float,
                 max_iter: int):  # fmt: skip
        nv, n_lin, n_safe = N * N_V, len(linear), N * o
        ns = n_safe + n_lin if slack_weight is not None else 0
        self.nv, self.ns, self.max_iter, self.eps = nv, ns, max_iter, eps
        self.linear = linear
        Hs = scipy.linalg.block_diag(H, np.eye(ns) * (slack_weight or 0.0)) if ns else H
        A = np.zeros((n_lin + n_safe, nv + ns))
        A[:n_lin, :nv] = linear
        if ns:
            A[n_lin:, nv : nv + n_safe] = np.eye(n_safe)
            A[:n_lin, nv + n_safe :] = np.eye(n_lin)
        rows, self._safe_cols = safety_pattern(N, o)
        self.full = _DaqpModel(Hs, A, nv, eps, max_iter)
        self._reduced_rows, self._full_rows = rows, rows + n_lin
        # The relaxation without the linear rows, for the hard QP with safety rows.
        self.reduced = _DaqpModel(H, np.zeros((n_safe, nv)), nv, eps, max_iter) if n_safe and not ns else None

    def solve(self, q_v, box_lo, box_hi, linear_lo, linear_hi, safe_coef, safe_lower, v_warm, max_iter=None):
        """Write the values and solve; returns an OSQP-like result (``x``, ``info.status``, ``info.iter``)."""
        if max_iter is not None and max_iter != self.max_iter:
            for model in (self.full, self.reduced):
                if model is not None:
                    model.settings(iter_limit=max(int(max_iter), 1))
            self.max_iter = max_iter
        iterations = 0
        if self.reduced is not None:
            self.reduced.A[self._reduced_rows, self._safe_cols] = safe_coef
            x, status, it = self.reduced.solve(q_v, box_lo, box_hi, [], [], safe_lower, update_A=True)
            iterations += it
            if status == "solved":
                Lv = self.linear @ x
                slack = self.eps * np.maximum(1.0, np.abs(np.concatenate([linear_lo, linear_hi])))
                if np.all(Lv >= linear_lo - slack[: len(Lv)]) and np.all(Lv <= linear_hi + slack[len(Lv) :]):
                    return _result(x, status, iterations)
            elif status == "primal infeasible":  # a relaxation is infeasible: so is the full QP
                return _result(x, status, iterations)
        update_A = bool(len(safe_coef))
        if update_A:
            self.full.A[self._full_rows, self._safe_cols] = safe_coef
        x, status, it = self.full.solve(q_v, box_lo, box_hi, linear_lo, linear_hi, safe_lower, update_A=update_A)
        return _result(x, status, iterations + it)


def _result(x: np.ndarray, status: str, iterations: int) -> SimpleNamespace:
    return SimpleNamespace(x=x, info=SimpleNamespace(status=status, iter=iterations))


class _DaqpModel:
    """One DAQP workspace: simple bounds on the first ``nv`` variables, rows ``[linear; safety]``."""

    STATUS = {1: "solved", 2: "solved", -1: "primal infeasible", -4: "maximum iterations reached"}

    def __init__(self, H: np.ndarray, A: np.ndarray, nv: int, eps: float, max_iter: int):
        import daqp

        self.A, self.nv = A, nv
        self.f = np.zeros(A.shape[1])
        self.bu = np.full(nv + len(A), np.inf)
        self.bl = np.full(nv + len(A), -np.inf)
        self.model = daqp.Model()
        self.model.setup(H, self.f, A, self.bu, self.bl)
        self.settings(primal_tol=eps, iter_limit=max_iter)

    def settings(self, **values) -> None:
        self.model.settings = values

    def solve(self, q_v, box_lo, box_hi, linear_lo, linear_hi, safe_lower, *, update_A: bool):
        nv, n_lin = self.nv, len(linear_lo)
        self.f[:nv] = q_v
        self.bl[:nv], self.bu[:nv] = box_lo, box_hi
        self.bl[nv : nv + n_lin], self.bu[nv : nv + n_lin] = linear_lo, linear_hi
        self.bl[nv + n_lin :] = safe_lower
        if update_A:
            self.model.update(f=self.f, A=self.A, bupper=self.bu, blower=self.bl)
        else:
            self.model.update(f=self.f, bupper=self.bu, blower=self.bl)
        x, _, exitflag, info = self.model.solve()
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
    ):
        self.problem = pr = problem
        self.scp_tol, self.scp_max_iter, self.verify_tol = scp_tol, scp_max_iter, verify_tol
        self.max_qp_iter, self.qp_budget = max_qp_iter, qp_budget
        N, m, o = pr.horizon, N_V, pr.spheres.count
        self.N, self.o = N, o
        self.Phi_N, Gamma = prediction_matrices(pr)
        self.Gamma = Gamma.reshape(N * N_Z, N * m)
        self._Gamma_p = Gamma[:, list(Z_POSITION)].reshape(N, 3, N * m)  # positions of stages 1..N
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
        # Safety coefficients are gathered from the dense (N*o, N*4) block at these positions.
        self._safe_rc = safety_pattern(N, o)
        qp = QP_SOLVERS[qp_solver]
        self.free = qp(H, linear, N, 0, slack_weight=None, eps=eps, max_iter=max_qp_iter) if o else None
        self.hard = qp(H, linear, N, o, slack_weight=None, eps=eps, max_iter=max_qp_iter)
        self.soft = qp(H, linear, N, o, slack_weight=pr.slack_penalty, eps=eps, max_iter=max_qp_iter)
        self.previous: Plan | None = None
        #: The last solve's final hard QP was proven infeasible by OSQP (its slack is the problem's own).
        self.certified_infeasible = False

    def predict(self, z0: np.ndarray, v: np.ndarray) -> np.ndarray:
        """States ``z_0..z_N`` (N+1, 14) under inputs ``v`` (N, 4)."""
        return np.vstack([z0, self.Phi_N @ z0 + (self.Gamma @ v.ravel()).reshape(self.N, N_Z)])

    def linear_cost(self, z0: np.ndarray, z_ref: np.ndarray) -> np.ndarray:
        """``q = Gamma' Qb (Phi_N z_0 - z_ref)``, the QP's linear cost in V."""
        return self._GtQ @ ((self.Phi_N @ z0).ravel() - np.tile(z_ref, self.N))

    def _linearize(self, z0: np.ndarray, z_bar: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Safety rows expanded about ``z_bar`` (N+1, 14): coefficients (pattern order) and lower bounds.

        Each row reads ``a . p_{k+1} + b . p_k >= c`` with ``p = Phi_N z_0 + Gamma V``,
        divided by ``|a| = 2 |p_bar - c|`` so that margins are in metres.
        """
        pr, N = self.problem, self.N
        if self.o == 0:
            return np.zeros(0), np.zeros(0)
        p_bar = z_bar[:, list(Z_POSITION)]
        # H(p_{k+1}) is expanded about the tie-broken points: conservative for any point. The
        # concave -(1 - gamma) H(p_k) is expanded about the plan itself, so that the rows are exact
        # at a fixed point of the iteration.
        g, h0 = linearize_barrier(tie_broken_points(p_bar, pr.spheres, goal), pr.spheres)  # (N+1, o, 3), (N+1, o)
        p_free = np.vstack([z0[list(Z_POSITION)], (self.Phi_N[:, list(Z_POSITION)] @ z0)])  # (N+1, 3)
        a = g[1:]  # (N, o, 3) on p_{k+1}
        lower = -h0[1:] - np.einsum("koi,ki->ko", a, p_free[1:])
        coef = np.einsum("koi,kiv->kov", a, self._Gamma_p)
        if pr.safety == "cbf":
            decay = 1.0 - pr.gamma
            lower[0] += decay * barrier(p_free[0], pr.spheres)  # p_0 is measured: H(p_0) is exact
            g_k, h0_k = linearize_barrier(np.repeat(p_bar[1:N, None, :], self.o, axis=1), pr.spheres)
            b = -decay * g_k  # on p_k, k = 1..N-1
            lower[1:] -= -decay * h0_k + np.einsum("koi,ki->ko", b, p_free[1:N])
            coef[1:] += np.einsum("koi,kiv->kov", b, self._Gamma_p[:-1])
        scale = 1.0 / np.maximum(np.linalg.norm(a, axis=2), 1e-6)
        flat = (coef * scale[..., None]).reshape(N * self.o, -1)
        return flat[self._safe_rc], (lower * scale).ravel()

    def warm_start(self, plan: Plan | None) -> None:
        """Linearize the next solve about ``plan`` shifted by one sample."""
        self.previous = plan

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray) -> Plan:
        """Solve the MPC from the measured ``z0`` towards ``z_ref`` (14,)."""
        t0 = time.perf_counter()
        pr, N, m = self.problem, self.N, N_V
        v_bar = shift(self.previous, pr, z_ref)[1] if self.previous is not None else np.zeros((N, m))
        z_bar = self.predict(z0, v_bar)
        q_v = self.linear_cost(z0, z_ref)
        zb = self._Phi_b @ z0
        _, t_lo, t_hi = terminal_constraints(pr, z_ref)
        zt = self._T @ (self.Phi_N[-1] @ z0)
        fixed = (
            q_v,
            *self._box,
            np.concatenate([self._lo_b - zb, t_lo - zt]),
            np.concatenate([self._hi_b - zb, t_hi - zt]),
        )
        status, qp_iters, it, v, slack = "unsolved", 0, 0, None, np.zeros((N, self.o))
        self.certified_infeasible = False
        terminal_slack = 0.0
        if self.free is not None:
            # The QP without safety rows is a relaxation: if its optimum meets the exact safety
            # constraints away from any head-on tie-break, the rows linearized about it hold at it, so
            # it is the fixed point the iteration below would reach, and no linearization is needed.
            res = self.free.solve(*fixed, np.zeros(0), np.zeros(0), v_bar.ravel())
            qp_iters = res.info.iter
            if res.info.status == "solved":
                v = res.x.reshape(N, m)
                z = self.predict(z0, v)
                margin, violation = exact_violation(pr, z)
                p = z[1:, list(Z_POSITION)]
                if (
                    np.all(margin >= 0.0)
                    and meets_constraints(pr, z, margin, self.verify_tol)
                    and np.array_equal(tie_broken_points(p, pr.spheres, goal), np.repeat(p[:, None], self.o, 1))
                ):
                    return self._keep(
                        Plan(
                            v,
                            slack,
                            margin,
                            violation,
                            "solved (safety inactive)",
                            0,
                            int(qp_iters),
                            time.perf_counter() - t0,
                            True,
                            z=z,
                        )
                    )
            v = None
        for it in range(1, self.scp_max_iter + 1):  # noqa: B007 - the count is the plan's
            coef, lower = self._linearize(z0, z_bar, goal)
            left = min(self.max_qp_iter, self.qp_budget - qp_iters)
            res = self.hard.solve(*fixed, coef, lower, z_bar_v := v_bar.ravel() if v is None else v.ravel(), left)
            qp_iters += res.info.iter
            status = res.info.status
            used_slack = False
            self.certified_infeasible = status == "primal infeasible"
            if status not in OSQP_SOLVED and qp_iters < self.qp_budget:
                res = self.soft.solve(*fixed, coef, lower, z_bar_v, min(self.max_qp_iter, self.qp_budget - qp_iters))
                qp_iters += res.info.iter
                status = res.info.status
                used_slack = True
            if status not in OSQP_SOLVED:
                break
            v = res.x[: N * m].reshape(N, m)
            slack, terminal_slack = np.zeros((N, self.o)), 0.0
            if used_slack:
                s_all = np.abs(res.x[N * m :])
                slack = s_all[: N * self.o].reshape(N, self.o)
                terminal_slack = float(np.max(s_all[N * self.o :], initial=0.0))  # bounds and terminal rows
            z_new = self.predict(z0, v)
            step = np.max(np.abs(z_new[:, list(Z_POSITION)] - z_bar[:, list(Z_POSITION)]))
            z_bar = z_new
            if step < self.scp_tol or qp_iters >= self.qp_budget:
                break
        ok = v is not None
        if v is None:  # no QP solved: keep the shifted plan
            v = v_bar
        z = self.predict(z0, v)
        margin, violation = exact_violation(pr, z)
        return self._keep(
            Plan(
                v,
                slack,
                margin,
                violation,
                status,
                it,
                int(qp_iters),
                time.perf_counter() - t0,
                ok,
                z=z,
                terminal_slack=terminal_slack,
            )
        )

    def _keep(self, plan: Plan) -> Plan:
        self.previous = plan
        return plan
