"""The exact MPC (method ``qcqp``) of :class:`~vtol_mj.model.problem.MpcProblem` as a QCQP on IPOPT (through
CasADi).

Unlike the real-time iteration (:class:`~vtol_mj.control.rti.RtiMpc`), ``H`` is not linearized: the safety rows
are the exact quadratic margins of :func:`~vtol_mj.model.safety.constraint_margin`. As in RtiMpc, the
problem is first solved hard (every slack pinned at 0); only if that fails is it solved with
one slack per safety, bound and terminal row under ``slack_penalty / 2 * s^2``, so both
backends relax an infeasible problem the same way (an L1 penalty here made the two part by up
to 1 m of clearance at N = 10, measured)::

    min   sum_{k=1}^{N-1} |z_k - z_ref|_Q^2 + |z_N - z_ref|_Qbar^2 + sum_{k=0}^{N-1} |v_k|_R^2
          + slack_penalty / 2 * sum s^2
    s.t.  z_{k+1} = A_d z_k + B_d v_k,  z_0 measured       (k = 0..N-1)
          v_min <= v_k <= v_max,  z_lo <= z_k[Z_OUTPUT] <= z_hi,  s_kj >= 0
          margin_kj / (2 r_j) + s_kj >= 0                  (cbf: H(p_{k+1}) - (1 - gamma) H(p_k); ed: H(p_{k+1}))

Sparse formulation: the states ``z_1..z_N`` are decisions next to ``v`` and ``s``, with
the dynamics as equality constraints. Against the condensed one (``Z = Phi_N z_0 + Gamma V``,
decisions ``V, s``), measured at N = 20 on the paper's sequence, it costs about 1 ms per
IPOPT iteration instead of 1.5 (the Hessian and Jacobians stay sparse: a safety row touches
three states instead of up to 3(k+1) inputs, and the output bounds are simple bounds instead
of 4N general rows), is faster cold (8.5 against 12 ms median) and as fast warm (4 ms), and
builds in 0.1 s instead of 0.5 s. IPOPT is a Newton method: the ``delta^4 / 24`` entries of
``B_d`` that make the sparse form hard for a first-order QP method (OSQP's ADMM) do not hurt it.

The NLP is built once, with ``z_0``, ``z_ref`` and the sample's constrained spheres (stage-wise centres and
radii, a static set broadcast to every stage: :func:`sphere_parameters`) as parameters. Each solve is warm started
from the previous solution shifted by one sample, primal and dual (IPOPT's
``warm_start_init_point`` with ``mu_init = 1e-6``), the slacks at the guess's own violation:
about half the iterations of a cold start (2-5 against 7-11 on the paper's sequence).

On the obstacle-goal line (the paper's start (7, 7, 0), goal at the origin, obstacle at
(3.5, 3.5, 0)) the exact problem is symmetric and its optimum is the symmetric plan that
brakes in front of the obstacle: IPOPT returns it from every initial guess tried (RtiMpc's
plans, the plan turned by up to 45 deg, random input sequences), and the closed loop stalls
until rounding breaks the symmetry. IPOPT solves that problem as posed; ``goal`` (which
:class:`~vtol_mj.control.rti.RtiMpc` uses for its tie-break) is ignored.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
import scipy.linalg

from ..model.plan import Plan, shift, shift_stages
from ..model.problem import (
    MpcProblem,
    exact_violation,
    predict,
    prediction_matrices,
    sample_spheres,
    terminal_constraints,
)
from ..model.safety import Spheres, barrier, condition, linearize_barrier, scaled_margin, tie_broken_points
from ..model.state import N_V, N_Z, Z_POSITION
from .solvers import IPOPT_SOLVED, ipopt_solver, ipopt_stats


def exact_nlp(problem: MpcProblem) -> tuple[dict, dict]:
    """The NLP over ``w = (z_1..z_N, v_0..v_{N-1}, s_safe, s_bound, s_terminal)``.

    Parameters ``(z_0, z_ref, W, G, h0, c, r)``: ``c`` ((N+1) o 3) and ``r`` ((N+1) o) the constrained spheres'
    centres and radii at stages 0..N (:func:`sphere_parameters`), row ``(k, j)`` reading
    ``H(p_{k+1}, t_{k+1})`` and ``H(p_k, t_k)`` and scaled by ``2 r_{k+1, j}``; ``W`` (N*o) selects, per safety
    row, the exact ``H(p_{k+1})`` (0) or its expansion ``G . p_{k+1} + h0`` about the tie-broken point (1; see
    :func:`~vtol_mj.model.safety.tie_broken_points`), a conservative row used only for head-on
    encounters. Returns CasADi's NLP dict and the bounds ``lbx, ubx, lbg, ubg``. Rows of ``g``:
    dynamics (= 0); scaled safety rows + slack (>= 0); bounded states +/- slack; terminal rows
    +/- slack (eqs. 45-2, 47). Every slack is >= 0, in the cost as ``slack_penalty / 2 * s^2``.
    """
    pr, N, o = problem, problem.horizon, problem.spheres.count
    nb = len(pr.bounded)
    T, t_lo, t_hi = terminal_constraints(pr, np.zeros(N_Z))
    C = np.column_stack([terminal_constraints(pr, e)[1] - t_lo for e in np.eye(N_Z)]) if len(T) else np.zeros((0, N_Z))
    nt = len(T)
    z0, z_ref = ca.SX.sym("z0", N_Z), ca.SX.sym("z_ref", N_Z)
    W, G, h0 = ca.SX.sym("W", N * o), ca.SX.sym("G", N * o * 3), ca.SX.sym("h0", N * o)
    c_sym, r_sym = ca.SX.sym("c", (N + 1) * o * 3), ca.SX.sym("r", (N + 1) * o)
    spheres = symbolic_spheres(c_sym, r_sym, N + 1, o)
    Z, V = ca.SX.sym("Z", N_Z, N), ca.SX.sym("V", N_V, N)
    s_safe, s_bound, s_term = ca.SX.sym("s", N * o), ca.SX.sym("s_b", N * nb), ca.SX.sym("s_t", nt)
    dynamics = Z - ca.mtimes(ca.DM(pr.A), ca.horzcat(z0, Z[:, :-1])) - ca.mtimes(ca.DM(pr.B), V)
    e = ca.vec(Z - ca.repmat(z_ref, 1, N))
    Qb = scipy.linalg.block_diag(*([pr.Q] * (N - 1) + [pr.Qbar]))
    slacks = ca.vertcat(s_safe, s_bound, s_term)
    cost = (
        ca.bilin(ca.DM(Qb), e, e)
        + ca.bilin(ca.DM(np.kron(np.eye(N), pr.R)), ca.vec(V), ca.vec(V))
        + 0.5 * pr.slack_penalty * ca.sumsqr(slacks)
    )
    path = np.array([[z0[i] for i in Z_POSITION]] + [[Z[i, k] for i in Z_POSITION] for k in range(N)], dtype=object)
    rows = []
    if o:
        H = barrier(path, spheres)  # (N+1, o) of SX: H(p_k, t_k)
        for k in range(N):
            for j in range(o):
                r = k * o + j
                lin = sum(G[3 * r + i] * path[k + 1, i] for i in range(3)) + h0[r]
                H_next = W[r] * lin + (1 - W[r]) * H[k + 1, j]
                row = condition(H_next, H[k, j], pr.safety, pr.gamma)
                rows.append(scaled_margin(row, spheres.radii[k + 1, j]) + s_safe[r])
    bounded = ca.vertcat(*[Z[i, k] for k in range(N) for i in pr.bounded])
    g_term = ca.mtimes(ca.DM(T), Z[:, -1]) - ca.mtimes(ca.DM(C), z_ref) if nt else ca.SX(0, 1)
    g = ca.vertcat(ca.vec(dynamics), *rows, bounded + s_bound, bounded - s_bound, g_term + s_term, g_term - s_term)
    lo_b, hi_b = np.tile(pr.z_lo, N), np.tile(pr.z_hi, N)
    inf = np.inf
    bounds = dict(
        lbx=np.concatenate([np.full(N * N_Z, -inf), np.tile(pr.v_min, N), np.zeros(N * (o + nb) + nt)]),
        ubx=np.concatenate([np.full(N * N_Z, inf), np.tile(pr.v_max, N), np.full(N * (o + nb) + nt, inf)]),
        lbg=np.concatenate([np.zeros(N * N_Z), np.zeros(N * o), lo_b, np.full(N * nb, -inf), t_lo, np.full(nt, -inf)]),
        ubg=np.concatenate(
            [np.zeros(N * N_Z), np.full(N * o, inf), np.full(N * nb, inf), hi_b, np.full(nt, inf), t_hi]
        ),
    )
    nlp = {"x": ca.vertcat(ca.vec(Z), ca.vec(V), slacks), "p": ca.vertcat(z0, z_ref, W, G, h0, c_sym, r_sym), "f": cost,
           "g": g}  # fmt: skip
    return nlp, bounds


def symbolic_spheres(c: ca.SX, r: ca.SX, stages: int, o: int) -> Spheres:
    """Stage-wise :class:`~vtol_mj.model.safety.Spheres` of CasADi symbols: centres (stages, o, 3) from the
    row-major vector ``c``, radii (stages, o) from ``r`` (what :func:`sphere_parameters` fills)."""
    centers = np.array([c[i] for i in range(stages * o * 3)], dtype=object).reshape(stages, o, 3)
    return Spheres(centers, np.array([r[i] for i in range(stages * o)], dtype=object).reshape(stages, o))


def sphere_parameters(spheres: Spheres, N: int) -> np.ndarray:
    """The NLP parameters of a sample's spheres: the stage-wise centres (N+1, o, 3) then radii (N+1, o), row-major
    (:meth:`~vtol_mj.model.safety.Spheres.staged`: a static set broadcast)."""
    staged = spheres.staged(N)
    return np.concatenate([staged.centers.ravel(), staged.radii.ravel()])


class QcqpMpc:
    """The exact MPC QCQP of :class:`MpcProblem` on IPOPT; same interface as :class:`~vtol_mj.control.rti.RtiMpc`.

    Parameters
    ----------
    problem : MpcProblem
    tol : float
        IPOPT's ``tol``.
    max_iter : int
        IPOPT's ``max_iter``.
    ipopt_options : dict, optional
        Further IPOPT options (without the ``ipopt.`` prefix), overriding the defaults.

    """

    def __init__(
        self, problem: MpcProblem, *, tol: float = 1e-10, max_iter: int = 500, ipopt_options: dict | None = None
    ):
        self.problem = problem
        self.N, self.o = problem.horizon, problem.spheres.count
        self._n_extra = self.N * len(problem.bounded) + len(terminal_constraints(problem, np.zeros(N_Z))[0])
        self.Phi_N, Gamma = prediction_matrices(problem)
        self.Gamma = Gamma.reshape(self.N * N_Z, self.N * N_V)
        nlp, self._bounds = exact_nlp(problem)
        n_slack = self.N * self.o + self._n_extra
        self._hard = {
            **self._bounds,
            "ubx": np.concatenate([self._bounds["ubx"][:-n_slack], np.zeros(n_slack)])
            if n_slack
            else self._bounds["ubx"],
        }
        options = {"tol": tol, "max_iter": max_iter, **(ipopt_options or {})}
        self._solver = ipopt_solver("qcqp", nlp, **options)
        # The hard attempt gives up early: an infeasible problem is handed to the softened one.
        self._hard_solver = ipopt_solver("qcqp_hard", nlp, **{**options, "max_iter": min(max_iter, 60)})
        self._multipliers: dict[str, np.ndarray] = {}
        self.previous: Plan | None = None

    def warm_start(self, plan: Plan | None) -> None:
        """Start the next solve from ``plan`` shifted by one sample (primal only: its duals are unknown)."""
        self.previous, self._multipliers = plan, {}

    def predict(self, z0: np.ndarray, v: np.ndarray) -> np.ndarray:
        """States ``z_0..z_N`` (N+1, 14) under inputs ``v`` (N, 4): ``Phi_N z_0 + Gamma V``."""
        return predict(self.Phi_N, self.Gamma, z0, v)

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None = None) -> Plan:
        """Solve the MPC from the measured ``z0`` towards ``z_ref`` (14,), keeping out of the sample's ``spheres``
        (static or stage-wise; None: ``problem.spheres``); ``goal`` sets the head-on tie-break, as in
        :class:`~vtol_mj.control.rti.RtiMpc`."""
        t0 = time.perf_counter()
        pr, N, o = self.problem, self.N, self.o
        spheres = sample_spheres(pr, spheres)
        ahead = spheres.window(1, N + 1)  # the spheres of stages 1..N, the rows' H(p_{k+1}, t_{k+1})
        v_guess = shift(self.previous, pr, z_ref)[1] if self.previous is not None else np.zeros((N, N_V))
        z_guess = self.predict(z0, v_guess)
        margin_guess = exact_violation(pr, z_guess, spheres=spheres)[0]
        s_guess = np.maximum(scaled_margin(-margin_guess, spheres.row_radii(N)), 0.0)
        p_guess = z_guess[1:, list(Z_POSITION)]
        pts = tie_broken_points(p_guess, ahead, goal)  # (N, o, 3)
        turned = np.any(pts != p_guess[:, None, :], axis=2).astype(float)
        G, h0 = linearize_barrier(pts, ahead)
        params = np.concatenate([z0, z_ref, turned.ravel(), G.ravel(), h0.ravel(), sphere_parameters(spheres, N)])
        # As RtiMpc: the hard problem first (slacks pinned at 0); only if it is infeasible, the
        # softened one, so slack is used exactly when the constraints cannot be met.
        x0 = np.concatenate([z_guess[1:].ravel(), v_guess.ravel(), np.zeros(N * o + self._n_extra)])
        sol = self._hard_solver(x0=x0, p=params, **self._hard, **self._multipliers)
        stats = ipopt_stats(self._hard_solver)
        iterations = int(stats["iter_count"])
        if stats["return_status"] not in IPOPT_SOLVED:
            x0 = np.concatenate([z_guess[1:].ravel(), v_guess.ravel(), s_guess.ravel(), np.zeros(self._n_extra)])
            sol = self._solver(x0=x0, p=params, **self._bounds, **self._multipliers)
            stats = ipopt_stats(self._solver)
            iterations += int(stats["iter_count"])
        w = np.asarray(sol["x"]).ravel()
        ok = stats["return_status"] in IPOPT_SOLVED
        if np.all(np.isfinite(w)):
            v = w[N * N_Z : N * (N_Z + N_V)].reshape(N, N_V)
            extra = w[N * (N_Z + N_V + o) :]
            slack = np.maximum(w[N * (N_Z + N_V) : N * (N_Z + N_V + o)].reshape(N, o), 0.0)
            terminal_slack = float(np.max(extra, initial=0.0))
            nb = len(pr.bounded)
            lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
            n_stage = N * (N_Z + N_V + o + nb)
            n_rows = N * (N_Z + o + 2 * nb)
            self._multipliers = {  # stage-major blocks shifted by one stage; terminal rows kept
                "lam_x0": np.concatenate([shift_stages(lam_x[:n_stage], (N_Z, N_V, o, nb), N), lam_x[n_stage:]]),
                "lam_g0": np.concatenate([shift_stages(lam_g[:n_rows], (N_Z, o, nb, nb), N), lam_g[n_rows:]]),
            }
        else:
            v, slack, ok, self._multipliers = v_guess, np.zeros((N, o)), False, {}
            terminal_slack = 0.0
        z = self.predict(z0, v)
        margin, violation = exact_violation(pr, z, spheres=spheres)
        status, elapsed = stats["return_status"], time.perf_counter() - t0
        plan = Plan(v, slack, margin, violation, status, 1, iterations, elapsed, ok, z=z, terminal_slack=terminal_slack)
        self.previous = plan
        return plan
