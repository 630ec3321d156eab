"""The MPC problem on the linear-equivalent model, described once for every backend.

Problem (eqs. cost, 42-2 .. 46), for the sample ``delta`` and horizon ``N``::

    min   sum_{k=1}^{N-1} |z_k - z_ref|_Q^2 + |z_N - z_ref|_Qbar^2 + sum_{k=0}^{N-1} |v_k|_R^2   (:func:`cost`)
    s.t.  z_{k+1} = A_d z_k + B_d v_k,            z_0 = Phi(xbar) measured   (:func:`discretize`)
          v_min <= v_k <= v_max
          z_lo <= z_k[i] <= z_hi                  for i in (z1, z5, z9, z13) and (z3, z7, z11)
          safety margin_k >= 0                    (cbf or ed: :mod:`vtol_mj.model.safety`)
          terminal rows on z_N                    (eqs. 45-2, 47: :func:`terminal_constraints`)

``Qbar`` is the terminal weight of Theorem 1 (:func:`lqr_terminal`). The backends that solve it
are in :mod:`vtol_mj.control`; the exact constraints of a returned plan are evaluated here
(:func:`exact_violation`, :func:`meets_constraints`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg

from .dfl import linear_equivalent
from .envelope import AGILITY
from .safety import Safety, Spheres, constraint_margin, scaled_margin
from .state import N_V, N_Z, RELATIVE_DEGREE, Z_OUTPUT, Z_POSITION

#: Tolerance of :func:`meets_constraints`: 1e-4 m on the scaled safety rows, 1e-4 relative on the
#: bounds (ten times the fast path's QP tolerance, eps = 1e-6).
VERIFY_TOL = 1e-4
#: The position coordinates of ``z`` (x, y, z), as an index.
POSITION = list(Z_POSITION)
#: The same as a slice (a view, where an index copies).
POSITION_SLICE = slice(Z_POSITION[0], Z_POSITION[-1] + 1, Z_POSITION[1] - Z_POSITION[0])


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
        when ``inflate`` is on. The default and the shape (the number of obstacles ``o`` is fixed for a run):
        each sample's spheres, static or stage-wise (:class:`~vtol_mj.model.safety.Spheres`), come with its
        :class:`~vtol_mj.control.protocol.Observation` (``constrained``), and every backend and check takes
        them from there (``spheres=`` of the functions below; None: these).
    slack_penalty : float
        Weight of the slack on a safety row when the constraints cannot be met.
    delta : float
        Sample time [s] of the discretization.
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
    delta: float
    terminal_horizon: int = 0
    bounded: tuple[int, ...] = Z_OUTPUT

    @cached_property
    def bounded_index(self) -> np.ndarray:
        """``bounded`` as an index array (a list would be converted at every use)."""
        return np.array(self.bounded, dtype=np.intp)

    @cached_property
    def bound_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """``max(1, |z_lo|)``, ``max(1, |z_hi|)``: the scale of a bound's relative tolerance."""
        return np.maximum(1.0, np.abs(self.z_lo)), np.maximum(1.0, np.abs(self.z_hi))

    @cached_property
    def A_K(self) -> np.ndarray:
        """Closed loop of the terminal law ``v = -K (z - z_ref)``: ``A_d - B_d K``."""
        return self.A - self.B @ self.K

    @cached_property
    def A_K_position(self) -> np.ndarray:
        """The position rows (3, 14) of :attr:`A_K`."""
        return np.ascontiguousarray(self.A_K[POSITION])

    def terminal_law(self, z: np.ndarray, z_ref: np.ndarray, gain: np.ndarray | None = None) -> np.ndarray:
        """The terminal LQR law ``v = clip(-K (z - z_ref), v_min, v_max)`` (4,) at ``z`` (14,)
        (``gain`` in place of ``K`` if given)."""
        K = self.K if gain is None else gain
        return np.clip(-K @ (z - z_ref), self.v_min, self.v_max)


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


def terminal_cbf_holds(
    problem: MpcProblem, z_N: np.ndarray, z_ref: np.ndarray, spheres: Spheres | None = None, stage: int | None = None
) -> bool:
    """Theorem 1's terminal condition ``H(A_K-step of z_N) >= (1 - gamma) H(z_N)`` for every obstacle.

    ``spheres``: the sample's (None: ``problem.spheres``); stage-wise ones are read at ``z_N``'s ``stage``
    (default the horizon) and the next, ``H(p_{N+1}, t_{N+1}) >= (1 - gamma) H(p_N, t_N)``."""
    spheres = problem.spheres if spheres is None else spheres
    stage = problem.horizon if stage is None else stage
    path = np.empty((2, 3))
    path[0], path[1] = z_N[POSITION_SLICE], problem.A_K_position @ (z_N - z_ref) + z_ref[POSITION_SLICE]
    margin = constraint_margin(path, spheres.window(stage, stage + 2), "cbf", problem.gamma)
    return bool(margin.min(initial=np.inf) >= -1e-9)


def sample_spheres(problem: MpcProblem, spheres: Spheres | None) -> Spheres:
    """A sample's constrained spheres: ``spheres`` (static or stage-wise), checked to hold the problem's number of
    obstacles, or ``problem.spheres`` where None."""
    if spheres is None:
        return problem.spheres
    if spheres.count != problem.spheres.count:
        raise ValueError(f"the sample's spheres hold {spheres.count} obstacles, the problem {problem.spheres.count}")
    return spheres


def lqr_terminal(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LQR gain ``K`` and terminal weight ``Qbar`` of ``(A, B, Q, R)`` (Theorem 1, eqs. 55-1, 56-1).

    ``K = (R + B' P B)^-1 B' P A`` with ``P`` the DARE solution; ``Qbar`` solves the discrete
    Lyapunov equation ``Qbar - A_K' Qbar A_K = Q + K' R K``, ``A_K = A - B K`` (it equals ``P``).
    """
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    A_K = A - B @ K
    return K, scipy.linalg.solve_discrete_lyapunov(A_K.T, Q + K.T @ R @ K)


@dataclass(frozen=True)
class MpcSettings:
    """What a user chooses of the MPC (a scenario's ``[controller]`` section gives it; these defaults are the
    section's too, the agility bounds :data:`~vtol_mj.model.envelope.AGILITY` before the vehicle's limits).

    ``q_chain`` weighs (position, velocity, acceleration, jerk) of each of x, y, z; ``q_yaw``
    (psi, psi_dot); ``r`` = (snap weight, yaw-acceleration weight); ``snap_max``, ``yaw_acc_max``
    bound ``|v|``; ``position_min/max``, ``yaw_min/max`` bound ``z1, z5, z9, z13``; ``acc_max``
    bounds ``|z3|, |z7|, |z11|`` (None: no acceleration bound, the paper's form).
    """

    dt: float = 0.05
    horizon: int = 20
    safety: Safety = "cbf"
    gamma: float = 0.1
    q_chain: tuple[float, float, float, float] = (1.0, 1.0, 0.2, 0.01)
    q_yaw: tuple[float, float] = (1.0, 0.5)
    r: tuple[float, float] = (0.01, 0.1)
    snap_max: float = AGILITY[1]
    yaw_acc_max: float = AGILITY[2]
    position_min: tuple[float, float, float] = (-50.0, -50.0, -50.0)
    position_max: tuple[float, float, float] = (50.0, 50.0, 50.0)
    yaw_min: float = -2 * math.pi
    yaw_max: float = 2 * math.pi
    acc_max: tuple[float, float, float] | None = AGILITY[0]
    slack_penalty: float = 1e6
    terminal_horizon: int = 0


def build_problem(settings: MpcSettings, spheres: Spheres) -> MpcProblem:
    """Discretize and derive the terminal ingredients once (Theorem 1), for the constrained ``spheres``.

    Each chain is discretized exactly (:func:`discretize`) and given its LQR gain and terminal
    weight (:func:`lqr_terminal`, stabilizing: ``|eig(A_d - B_d K)| < 1``) on its own: the chains
    are decoupled, so every matrix is exactly block-diagonal and the x, y, z blocks are identical
    to the bit on any CPU or BLAS (a full 14-state DARE couples them at 1e-13).
    """
    c = settings
    A_z, B_z = linear_equivalent()
    Q = np.diag(np.concatenate([c.q_chain, c.q_chain, c.q_chain, c.q_yaw]))
    R = np.diag([c.r[0], c.r[0], c.r[0], c.r[1]])
    A, B = np.zeros_like(A_z), np.zeros_like(B_z)
    K, Qbar = np.zeros((N_V, N_Z)), np.zeros((N_Z, N_Z))
    for j, (start, n) in enumerate(zip(Z_OUTPUT, RELATIVE_DEGREE)):
        blk, col = slice(start, start + n), slice(j, j + 1)
        A[blk, blk], B[blk, col] = discretize(A_z[blk, blk], B_z[blk, col], c.dt)
        K[col, blk], Qbar[blk, blk] = lqr_terminal(A[blk, blk], B[blk, col], Q[blk, blk], R[col, col])
    vmax = np.array([c.snap_max] * 3 + [c.yaw_acc_max])
    bounded, lo, hi = Z_OUTPUT, np.array([*c.position_min, c.yaw_min]), np.array([*c.position_max, c.yaw_max])
    if c.acc_max is not None:
        bounded = Z_OUTPUT + tuple(i + 2 for i in Z_POSITION)
        lo, hi = np.concatenate([lo, -np.asarray(c.acc_max, float)]), np.concatenate([hi, np.asarray(c.acc_max, float)])
    return MpcProblem(
        A,
        B,
        Q,
        R,
        Qbar,
        K,
        int(c.horizon),
        -vmax,
        vmax,
        lo,
        hi,
        c.safety,
        float(c.gamma),
        spheres,
        float(c.slack_penalty),
        float(c.dt),
        int(c.terminal_horizon),
        tuple(bounded),
    )


def cost(problem: MpcProblem, z: np.ndarray, v: np.ndarray, z_ref: np.ndarray) -> float:
    r"""The MPC's cost (the paper's eq. cost, with Theorem 1's terminal weight) of a plan.

    .. math:: J = \sum_{k=1}^{N-1} |z_k - z_{ref}|_Q^2 + |z_N - z_{ref}|_{\bar Q}^2
              + \sum_{k=0}^{N-1} |v_k|_R^2

    ``z`` (N+1, 14) from the measured ``z_0``, ``v`` (N, 4). Every backend minimizes this (plus its
    slack penalty): the condensed QP of the fast path (``rti``) as ``V' H V / 2 + q' V`` = ``J / 2`` + const,
    the exact QCQP on IPOPT as written; tests check both against this function.
    """
    e = z[1:] - z_ref
    return float(
        np.einsum("ki,ij,kj->", e[:-1], problem.Q, e[:-1])
        + e[-1] @ problem.Qbar @ e[-1]
        + np.einsum("ki,ij,kj->", v, problem.R, v)
    )


def exact_violation(
    problem: MpcProblem, z: np.ndarray, margin: np.ndarray | None = None, spheres: Spheres | None = None
) -> tuple[np.ndarray, float]:
    """Exact safety margins (N, n_obs) of a plan and its worst violation of safety and bounds
    (``margin``, if given, is the plan's :func:`~vtol_mj.model.safety.constraint_margin`; ``spheres``: the
    sample's, static or stage-wise, None: ``problem.spheres``)."""
    if margin is None:
        spheres = problem.spheres if spheres is None else spheres
        margin = constraint_margin(z[:, POSITION], spheres, problem.safety, problem.gamma)
    bounded = z[1:, problem.bounded_index]
    worst = max(0.0, -float(margin.min(initial=0.0)), float((problem.z_lo - bounded).max()),
                float((bounded - problem.z_hi).max()))  # fmt: skip
    return margin, worst


def meets_constraints(
    problem: MpcProblem, z: np.ndarray, margin: np.ndarray, tol: float | None = None, spheres: Spheres | None = None
) -> bool:
    """Whether a plan meets the QCQP's constraints within ``tol`` (:data:`VERIFY_TOL`).

    Safety rows scaled as the solvers pose them, ``margin_kj / (2 r_j) >= -tol`` [m] (stage-wise
    ``spheres``: ``r_j`` of stage ``k+1``, :meth:`~vtol_mj.model.safety.Spheres.row_radii`; None:
    ``problem.spheres``); bounds relative, ``violation <= tol * max(1, |bound|)`` (the QP libraries' own
    tolerances are relative too).
    """
    tol = VERIFY_TOL if tol is None else tol
    spheres = problem.spheres if spheres is None else spheres
    if scaled_margin(margin, spheres.row_radii(len(margin))).min(initial=0.0) < -tol:
        return False
    bounded = z[1:, problem.bounded_index]
    scale_lo, scale_hi = problem.bound_scale
    return bool(
        ((problem.z_lo - bounded) / scale_lo).max() <= tol and ((bounded - problem.z_hi) / scale_hi).max() <= tol
    )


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


def predict(Phi_N: np.ndarray, Gamma: np.ndarray, z0: np.ndarray, v: np.ndarray, z_free: np.ndarray | None = None):
    """States ``z_0..z_N`` (N+1, 14) under inputs ``v`` (N, 4): ``z_0``, then ``Phi_N z_0 + Gamma V``.

    ``Phi_N``, ``Gamma`` from :func:`prediction_matrices`, ``Gamma`` flattened to (14 N, 4 N);
    ``z_free``: the free response ``Phi_N z_0`` (N, 14), if already computed.
    """
    N = len(Phi_N)
    z = np.empty((N + 1, len(z0)))
    z[0], z[1:] = z0, (Phi_N @ z0 if z_free is None else z_free) + (Gamma @ v.ravel()).reshape(N, -1)
    return z
