"""Linear MPC with a discrete-time CBF (or distance) constraint on the linear-equivalent model.

Problem (eqs. cost, 42-2 .. 46), for the sample ``delta`` and horizon ``N``::

    min   sum_{k=1}^{N-1} |z_k - z_ref|_Q^2 + |z_N - z_ref|_Qbar^2 + sum_{k=0}^{N-1} |v_k|_R^2
    s.t.  z_{k+1} = A_d z_k + B_d v_k,            z_0 = Phi(xbar) measured
          v_min <= v_k <= v_max
          z_lo <= z_k[i] <= z_hi                  for i in (z1, z5, z9, z13) and (z3, z7, z11)
          safety margin_k >= 0                    (cbf or ed, see :mod:`vtol_mj.safety`)

``Qbar`` is the DARE solution for ``(A_d, B_d, Q, R)``. The safety constraint is
non-convex; :class:`OsqpMpc` solves it by sequential convexification: linearize
``H`` about the previous (shifted) plan, solve the QP with OSQP, re-linearize
about the new plan, until the plan moves less than ``scp_tol``. When a QP with
hard safety rows is infeasible it is solved again with one slack per row under
``slack_penalty / 2 |s|^2``. The exact constraints are evaluated on the returned plan.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import osqp
from osqp.interface import SolverStatus
import scipy.linalg
import scipy.sparse as sp

from .dfl import N_Z, RELATIVE_DEGREE, Z_OUTPUT, Z_POSITION, linear_equivalent
from .safety import Safety, Spheres, barrier, constraint_margin, linearize_barrier, tie_broken_points

N_V = 4
#: Tolerance of :func:`meets_constraints`: 1e-4 m on the scaled safety rows, 1e-4 relative on the
#: bounds (ten times OSQP's eps of the fast path).
VERIFY_TOL = 1e-4
#: ADMM iterations one OsqpMpc solve may spend over all its QPs (the checked path hands a sample
#: that needs more to the exact solve, which is then cheaper).
QP_BUDGET = 2000


def discretize(A: np.ndarray, B: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization.

    ``A_d = e^{A delta}``, ``B_d = int_0^delta e^{A s} ds B``, from one matrix
    exponential of ``[[A, B], [0, 0]] delta``. For the integrator chains this gives
    ``A_d = sum_j (A delta)^j / j!`` (``delta^j / j!`` on the j-th superdiagonal) and
    ``B_d = (delta^r / r!, ..., delta)``; the paper's ``I + delta A``, ``delta B``
    (eq. 80) keeps only the first-order terms.
    """
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = scipy.linalg.expm(M * delta)
    return E[:n, :n], E[:n, n:]


@dataclass(frozen=True)
class MpcProblem:
    """One description of the MPC, consumed by every backend.

    Attributes
    ----------
    A, B : ndarray (14, 14), (14, 4)
        ``A_d, B_d`` of the linear-equivalent model.
    Q, R, Qbar : ndarray
        Stage, input and terminal weights; ``Qbar`` solves the DARE.
    K : ndarray (4, 14)
        LQR gain, ``v = -K (z - z_ref)``, for the terminal extension of a plan.
    horizon : int
        Prediction horizon N.
    v_min, v_max : ndarray (4,)
        Bounds on ``v`` (snap in x, y, z [m/s^4]; yaw acceleration [rad/s^2]).
    z_lo, z_hi : ndarray
        Bounds on ``z[bounded]``.
    bounded : tuple of int
        Indices of the bounded states: ``z1, z5, z9, z13`` (x, y, z [m], psi [rad]; eq. 43-2),
        then, when an acceleration bound is given, ``z3, z7, z11`` (x, y, z acceleration
        [m/s^2]) — Assumption 2 made a constraint: bounded acceleration keeps the tilt below
        pi/2 and the thrust above 0, where ``Abar`` is regular.
    safety : {"cbf", "ed"}
    gamma : float
        CBF decay ``0 < gamma <= 1`` (eq. 46).
    spheres : Spheres
        Obstacles as constrained: radii already inflated by the vehicle's bounding radius
        when ``inflate`` is on.
    slack_penalty : float
        Weight of the slack on a safety row when the constraints cannot be met.
    terminal_horizon : int
        Constraint-checking horizon ``N_c`` of the terminal constraints (eqs. 45-2, 47);
        0 = none.
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Qbar: np.ndarray
    K: np.ndarray
    horizon: int
    v_min: np.ndarray
    v_max: np.ndarray
    z_lo: np.ndarray
    z_hi: np.ndarray
    safety: Safety
    gamma: float
    spheres: Spheres
    slack_penalty: float
    terminal_horizon: int = 0
    bounded: tuple[int, ...] = Z_OUTPUT

    @property
    def A_K(self) -> np.ndarray:
        """Closed loop of the terminal law ``v = -K (z - z_ref)``: ``A_d - B_d K``."""
        return self.A - self.B @ self.K


def terminal_constraints(problem: MpcProblem, z_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Terminal constraints (eqs. 45-2, 47) as ``lo <= T z_N <= hi``.

    Under the terminal law, ``e_i = A_K^i (z_N - z_ref)`` for i = 0..N_c; the inputs
    ``-K e_i`` must stay in ``[v_min, v_max]`` and the bounded outputs ``z1, z5, z9, z13`` of
    ``e_i + z_ref`` in ``[z_lo, z_hi]``. ``T`` has ``(4 + n_bounded) (N_c + 1)`` rows (none if N_c = 0).
    """
    n = problem.A.shape[0]
    S = np.eye(n)[list(problem.bounded)]
    rows, lo, hi = [np.zeros((0, n))], [np.zeros(0)], [np.zeros(0)]
    M = np.eye(n)
    for _ in range(problem.terminal_horizon + 1 if problem.terminal_horizon > 0 else 0):
        G_v, G_z = -problem.K @ M, S @ M  # on z_N: subtract their value at z_ref
        rows += [G_v, G_z]
        lo += [problem.v_min + G_v @ z_ref, problem.z_lo - S @ z_ref + G_z @ z_ref]
        hi += [problem.v_max + G_v @ z_ref, problem.z_hi - S @ z_ref + G_z @ z_ref]
        M = problem.A_K @ M
    return np.vstack(rows), np.concatenate(lo), np.concatenate(hi)


def terminal_cbf_holds(problem: MpcProblem, z_N: np.ndarray, z_ref: np.ndarray) -> bool:
    """Theorem 1's terminal condition ``H(A_K-step of z_N) >= (1 - gamma) H(z_N)`` for every obstacle."""
    z_next = problem.A_K @ (z_N - z_ref) + z_ref
    path = np.vstack([z_N, z_next])[:, list(Z_POSITION)]
    return bool(np.all(constraint_margin(path, problem.spheres, "cbf", problem.gamma) >= -1e-9))


def lqr_terminal(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LQR gain ``K`` and terminal weight ``Qbar`` of ``(A, B, Q, R)`` (Theorem 1, eqs. 55-1, 56-1).

    ``K = (R + B' P B)^-1 B' P A`` with ``P`` the DARE solution; ``Qbar`` solves the discrete
    Lyapunov equation ``Qbar - A_K' Qbar A_K = Q + K' R K``, ``A_K = A - B K`` (it equals ``P``).
    """
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    A_K = A - B @ K
    return K, scipy.linalg.solve_discrete_lyapunov(A_K.T, Q + K.T @ R @ K)


def build_problem(
    *,
    delta: float,
    horizon: int,
    q_chain: tuple[float, float, float, float],
    q_yaw: tuple[float, float],
    r: tuple[float, float],
    v_max: tuple[float, float],
    z_lo: np.ndarray,
    z_hi: np.ndarray,
    safety: Safety,
    gamma: float,
    spheres: Spheres,
    slack_penalty: float,
    terminal_horizon: int = 0,
    acc_max: tuple[float, float, float] | None = None,
) -> MpcProblem:
    """Discretize and derive the terminal ingredients once (Theorem 1).

    ``K`` is the LQR gain of ``(A_d, B_d, Q, R)`` (stabilizing: ``|eig(A_d - B_d K)| < 1``);
    ``Qbar`` solves the discrete Lyapunov equation of eq. 56-1,
    ``Qbar - A_K' Qbar A_K = Q + K' R K`` with ``A_K = A_d - B_d K``, so the terminal cost is
    the infinite-horizon cost of the terminal law (eq. 55-1).
    ``q_chain`` weighs (position, velocity, acceleration, jerk) of each of x, y, z;
    ``q_yaw`` (psi, psi_dot); ``r`` = (snap weight, yaw-acceleration weight);
    ``v_max`` = (snap bound, yaw-acceleration bound), symmetric; ``acc_max`` bounds
    ``|z3|, |z7|, |z11|`` (None: no acceleration bound, the paper's form).
    """
    A_z, B_z = linear_equivalent()
    Q = np.diag(np.concatenate([q_chain, q_chain, q_chain, q_yaw]))
    R = np.diag([r[0], r[0], r[0], r[1]])
    A, B = np.zeros_like(A_z), np.zeros_like(B_z)
    K, Qbar = np.zeros((N_V, N_Z)), np.zeros((N_Z, N_Z))
    for j, (start, n) in enumerate(zip(Z_OUTPUT, RELATIVE_DEGREE)):
        # The chains are decoupled: each is discretized and gets its terminal ingredients on its own,
        # so every matrix is exactly block-diagonal and the x, y, z blocks are identical to the bit
        # (on any CPU or BLAS: a full 14-state DARE couples them at 1e-13).
        blk, col = slice(start, start + n), slice(j, j + 1)
        A[blk, blk], B[blk, col] = discretize(A_z[blk, blk], B_z[blk, col], delta)
        K[col, blk], Qbar[blk, blk] = lqr_terminal(A[blk, blk], B[blk, col], Q[blk, blk], R[col, col])
    vmax = np.array([v_max[0]] * 3 + [v_max[1]])
    bounded, lo, hi = Z_OUTPUT, np.asarray(z_lo, float), np.asarray(z_hi, float)
    if acc_max is not None:
        bounded = Z_OUTPUT + tuple(i + 2 for i in Z_POSITION)
        lo, hi = np.concatenate([lo, -np.asarray(acc_max, float)]), np.concatenate([hi, np.asarray(acc_max, float)])
    return MpcProblem(
        A, B, Q, R, Qbar, K, int(horizon), -vmax, vmax, lo, hi,
        safety, float(gamma), spheres, float(slack_penalty), int(terminal_horizon), tuple(bounded),
    )


@dataclass
class Plan:
    """One MPC solution.

    ``z`` (N+1, 14) starts at the measured ``z_0``; ``v`` (N, 4); ``slack`` (N, n_obs)
    on the safety rows; ``terminal_slack`` the largest on the bound and terminal rows;
    ``margin`` (N, n_obs) exact safety margins of the plan; ``violation`` = worst exact
    violation of safety and state bounds (>= 0); ``fallback``: "" for the solver's own plan, else
    what replaced it (:data:`vtol_mj.trace.FALLBACK_KINDS`: ``exact`` when the fast plan failed its exact
    check in :class:`~vtol_mj.qcqp.CheckedMpc`, or a link of :class:`~vtol_mj.fallback.FallbackChain`).
    """

    z: np.ndarray
    v: np.ndarray
    slack: np.ndarray
    margin: np.ndarray
    violation: float
    status: str
    iterations: int
    qp_iterations: int
    solve_time: float
    ok: bool
    terminal_slack: float = 0.0
    fallback: str = ""

    @property
    def used_slack(self) -> bool:
        """Whether the constraints (safety, bounds or terminal) could only be met with slack."""
        return bool(self.slack.max(initial=0.0) > 0.0 or self.terminal_slack > 0.0)


def shift(plan: Plan, problem: MpcProblem, z_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shift a plan by one sample, extending it with the LQR gain (terminal law)."""
    v_last = np.clip(-problem.K @ (plan.z[-1] - z_ref), problem.v_min, problem.v_max)
    z = np.vstack([plan.z[1:], problem.A @ plan.z[-1] + problem.B @ v_last])
    v = np.vstack([plan.v[1:], v_last])
    return z, v


def exact_violation(problem: MpcProblem, z: np.ndarray) -> tuple[np.ndarray, float]:
    """Exact safety margins (N, n_obs) of a plan and its worst violation of safety and bounds."""
    margin = constraint_margin(z[:, list(Z_POSITION)], problem.spheres, problem.safety, problem.gamma)
    bounded = z[1:, list(problem.bounded)]
    bound_violation = np.maximum(problem.z_lo - bounded, bounded - problem.z_hi)
    worst = max(0.0, float(np.max(-margin, initial=0.0)), float(np.max(bound_violation, initial=0.0)))
    return margin, worst


def meets_constraints(problem: MpcProblem, z: np.ndarray, margin: np.ndarray, tol: float | None = None) -> bool:
    """Whether a plan meets the QCQP's constraints within ``tol`` (:data:`VERIFY_TOL`).

    Safety rows scaled as the solvers pose them, ``margin_kj / (2 r_j) >= -tol`` [m]; bounds
    relative, ``violation <= tol * max(1, |bound|)`` (OSQP's own tolerance is relative too).
    """
    tol = VERIFY_TOL if tol is None else tol
    if np.any(margin / (2.0 * problem.spheres.radii) < -tol):
        return False
    bounded = z[1:, list(problem.bounded)]
    return bool(np.all(problem.z_lo - bounded <= tol * np.maximum(1.0, np.abs(problem.z_lo)))
                and np.all(bounded - problem.z_hi <= tol * np.maximum(1.0, np.abs(problem.z_hi))))


def prediction_matrices(problem: MpcProblem) -> tuple[np.ndarray, np.ndarray]:
    """Condensed prediction ``Z = Phi_N z_0 + Gamma V`` for stages 1..N.

    ``Phi_N`` (N, 14, 14) holds ``A_d^k``; ``Gamma`` (N, 14, N, 4) holds
    ``A_d^{k-1-j} B_d`` for j < k, else 0.
    """
    A, B, N = problem.A, problem.B, problem.horizon
    powers = [np.eye(A.shape[0])]
    for _ in range(N):
        powers.append(A @ powers[-1])
    Phi_N = np.array(powers[1:])
    Gamma = np.zeros((N, A.shape[0], N, B.shape[1]))
    for k in range(1, N + 1):
        for j in range(k):
            Gamma[k - 1, :, j, :] = powers[k - 1 - j] @ B
    return Phi_N, Gamma


class _CondensedQP:
    """One OSQP problem over ``V`` (N*4) and, if ``slack_weight`` is given, slacks.

    Rows: the input box on V; dense linear rows ``lo <= L V <= hi`` (state bounds, then
    terminal constraints); safety rows ``c . V (+ s) >= lower``, whose pattern is the x, y, z
    inputs of stages 0..k. With ``slack_weight``, every safety and linear row gets a slack
    entering the cost as ``slack_weight / 2 * s^2``, otherwise free, so an inactive row keeps
    ``s = 0`` with a zero multiplier.
    """

    def __init__(self, H: np.ndarray, linear: np.ndarray, N: int, o: int, *, slack_weight: float | None,
                 eps: float, max_iter: int):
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
                rows.append(row), cols.append(nv + self.n_safe + r), vals.append(1.0)
            row += 1
        self.row_safe = row
        safe_coo = []
        for k in range(N):
            vcols = [j * m + a for j in range(k + 1) for a in range(3)]
            for j in range(o):
                safe_coo += range(len(vals), len(vals) + len(vcols))
                rows += [row] * len(vcols)
                cols += vcols
                vals += [1.0] * len(vcols)
                if self.n_safe:
                    rows.append(row), cols.append(nv + k * o + j), vals.append(1.0)
                row += 1
        rows, cols, vals = np.array(rows), np.array(cols), np.array(vals)
        order = np.lexsort((rows, cols))  # CSC order: by column, then row
        self.A_data = vals[order]
        A = sp.csc_matrix((self.A_data, (rows[order], cols[order])), shape=(row, nv + ns))
        if not (np.array_equal(A.indices, rows[order]) and A.nnz == len(vals)):
            raise RuntimeError("OSQP constraint pattern is not in canonical CSC order")
        self.A = A
        position = np.empty(len(order), dtype=int)
        position[order] = np.arange(len(order))
        self.safe_idx = position[np.array(safe_coo, dtype=int)]  # safety coefficients in A.data
        self.q = np.zeros(nv + ns)
        self.l = np.full(row, -np.inf)
        self.u = np.full(row, np.inf)
        blocks = [sp.csc_matrix(H)] + ([sp.identity(ns, format="csc") * slack_weight] if ns else [])
        self.solver = osqp.OSQP()
        # Termination is checked every 5 iterations (OSQP's default is 25): a warm-started solve
        # often converges in a few. No polishing: OSQP 1.0 prints on every polish without an
        # active set (osqp/osqp#785) and the exact check of the plan catches an inaccurate one.
        self.solver.setup(sp.triu(sp.block_diag(blocks, format="csc"), format="csc"), self.q, A, self.l, self.u,
                          verbose=False, eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=False,
                          warm_starting=True, check_termination=5)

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
        res = self.solver.solve(raise_error=False)
        if res.info.status_val == SolverStatus.OSQP_SIGINT:
            # OSQP's own SIGINT listener took the signal during the solve: hand it back to Python.
            raise KeyboardInterrupt("SIGINT")
        return res


class OsqpMpc:
    """The MPC of :class:`MpcProblem` on OSQP, condensed, by sequential convexification.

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
    The iteration stops when the planned positions move less than ``scp_tol`` [m], or when the
    solve has spent ``qp_budget`` ADMM iterations over all its QPs. Three OSQP
    problems with fixed sparsity patterns are set up once; iterations update values only,
    warm-started from the previous iterate (the shifted plan at the first).
    """

    def __init__(self, problem: MpcProblem, *, scp_tol: float = 1e-4, scp_max_iter: int = 10,
                 eps: float = 1e-6, max_qp_iter: int = 4000, qp_budget: int = QP_BUDGET,
                 verify_tol: float = VERIFY_TOL):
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
        bounded = [(k, i) for k in range(N) for i in pr.bounded]
        self._Phi_b = np.array([self.Phi_N[k, i] for k, i in bounded])
        Gamma_b = np.array([Gamma[k, i].ravel() for k, i in bounded])
        self._lo_b, self._hi_b = np.tile(pr.z_lo, N), np.tile(pr.z_hi, N)
        self._T = terminal_constraints(pr, np.zeros(N_Z))[0]  # the rows do not depend on z_ref
        linear = np.vstack([Gamma_b, self._T @ Gamma[-1].reshape(N_Z, N * m)])
        self._box = np.tile(pr.v_min, N), np.tile(pr.v_max, N)
        # Safety coefficients are gathered from the dense (N*o, N*4) block at these positions.
        r, c = [], []
        for k in range(N):
            vcols = [j * m + a for j in range(k + 1) for a in range(3)]
            for j in range(o):
                r += [k * o + j] * len(vcols)
                c += vcols
        self._safe_rc = (np.array(r, dtype=int), np.array(c, dtype=int))
        kw = dict(eps=eps, max_iter=max_qp_iter)
        self.free = _CondensedQP(H, linear, N, 0, slack_weight=None, **kw) if o else None
        self.hard = _CondensedQP(H, linear, N, o, slack_weight=None, **kw)
        self.soft = _CondensedQP(H, linear, N, o, slack_weight=pr.slack_penalty, **kw)
        self.previous: Plan | None = None
        #: The last solve's final hard QP was proven infeasible by OSQP (its slack is the problem's own).
        self.certified_infeasible = False

    def predict(self, z0: np.ndarray, v: np.ndarray) -> np.ndarray:
        """States ``z_0..z_N`` (N+1, 14) under inputs ``v`` (N, 4)."""
        return np.vstack([z0, self.Phi_N @ z0 + (self.Gamma @ v.ravel()).reshape(self.N, N_Z)])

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
        q_v = self._GtQ @ ((self.Phi_N @ z0).ravel() - np.tile(z_ref, N))
        zb = self._Phi_b @ z0
        _, t_lo, t_hi = terminal_constraints(pr, z_ref)
        zt = self._T @ (self.Phi_N[-1] @ z0)
        fixed = (q_v, *self._box, np.concatenate([self._lo_b - zb, t_lo - zt]), np.concatenate([self._hi_b - zb, t_hi - zt]))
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
                if (np.all(margin >= 0.0) and meets_constraints(pr, z, margin, self.verify_tol)
                        and np.array_equal(tie_broken_points(p, pr.spheres, goal), np.repeat(p[:, None], self.o, 1))):
                    return self._keep(Plan(z, v, slack, margin, violation, "solved (safety inactive)", 0,
                                           int(qp_iters), time.perf_counter() - t0, True))
            v = None
        for it in range(1, self.scp_max_iter + 1):
            coef, lower = self._linearize(z0, z_bar, goal)
            left = min(self.max_qp_iter, self.qp_budget - qp_iters)
            res = self.hard.solve(*fixed, coef, lower, z_bar_v := v_bar.ravel() if v is None else v.ravel(), left)
            qp_iters += res.info.iter
            status = res.info.status
            used_slack = False
            self.certified_infeasible = status == "primal infeasible"
            if status not in ("solved", "solved inaccurate") and qp_iters < self.qp_budget:
                res = self.soft.solve(*fixed, coef, lower, z_bar_v, min(self.max_qp_iter, self.qp_budget - qp_iters))
                qp_iters += res.info.iter
                status = res.info.status
                used_slack = True
            if status not in ("solved", "solved inaccurate"):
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
        return self._keep(Plan(z, v, slack, margin, violation, status, it, int(qp_iters), time.perf_counter() - t0,
                               ok, terminal_slack))

    def _keep(self, plan: Plan) -> Plan:
        self.previous = plan
        return plan
