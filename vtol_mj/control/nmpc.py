"""Baseline: nonlinear MPC with a discrete-time CBF on the full 12-state rigid-body model (NMPC-DCBF).

The competitor of the DFL + linear MPC cascade: no linearization, the optimizer sees the
rigid body of :func:`~vtol_mj.model.dynamics.rigid_body` itself, driven by the four actuators'
controls ``u`` through the vehicle's allocation (wrench ``B u``). Multiple shooting with RK4, on
IPOPT through CasADi (exact Hessian)::

    min   sum_{k=1}^{N-1} |x_k - x_ref|_Qx^2 + |x_N - x_ref|_Qf^2 + sum_{k=0}^{N-1} |u_k - u_hover|_Ru^2
          + slack_penalty / 2 * sum s^2
    s.t.  x_{k+1} = RK4(x_k, u_k, delta),  x_0 measured                  (k = 0..N-1)
          u_lo <= u_k <= u_hi                                            (ctrl_range: MuJoCo's actuators)
          z_lo <= (x, y, z, psi)_k <= z_hi,  |phi_k|, |theta_k| <= 1.2   (k = 1..N)
          margin_kj / (2 r_j) + s_kj >= 0,  s_kj >= 0                    (cbf: H(p_{k+1}) - (1 - gamma) H(p_k);
                                                                          ed: H(p_{k+1}); k = 0..N-1)

with ``x_ref = (p_goal, 0, 0, psi_goal, 0, ..., 0)``, ``u_hover = B^-1 (m g, 0, 0, 0)`` and ``H`` of
:func:`~vtol_mj.model.safety.barrier`. ``RK4`` takes ``rk4_steps`` classical RK4 sub-steps of
``delta / rk4_steps``, the input held (zero-order hold, as MuJoCo applies ``ctrl``).

Weights (:func:`weights`): the linear MPC's ``Q`` and ``R`` mapped through the hover linearization
of its chains (at psi = 0: ``a_x = g theta``, ``a_y = -g phi``, jerk ``(g q, -g p)``, snap
``(g tau_y / Iy, -g tau_x / Ix)``, ``a_z = (T - m g) / m``, ``psi_ddot = tau_z / Iz``), so both
controllers price the same motion alike to first order. ``Qx``: the chains' position and velocity
weights on ``p, v``, their acceleration weight ``* g^2`` on ``phi, theta`` and jerk weight ``* g^2`` on
the body rates ``p, q``, ``q_yaw`` on ``psi`` and ``r``. On the wrench ``w = B u``: the z-acceleration
weight ``/ m^2`` on the thrust, the snap weight ``* (g / I)^2`` on ``tau_x, tau_y``, the yaw-acceleration
weight ``/ Iz^2`` on ``tau_z`` (``I``: the diagonal of ``J``); on the controls ``Ru = B^T diag(.) B``. The z
jerk (a thrust rate) has no counterpart. ``Qf`` solves the DARE
of ``(A, B, Qx, Ru)``, the RK4 model linearized at hover with the goal's yaw: the infinite-horizon
cost of the LQR there, as the linear MPC's ``Qbar`` is for its chains. Measured in closed loop on the
model, the paper's task: within 0.1 m of the goal after 5.7 s (N = 20) and 5.8 s (N = 10); with
``Qf = 10 Qx`` instead, 11.8 s (N = 20), and still 0.5 m away after 20 s (N = 10).

The tilt bound 1.2 rad (69 deg) keeps the prediction away from the ZYX Euler singularity at
``|theta| = pi/2`` (``W(eta)^-1`` has ``1 / cos(theta)``); it stands in for the linear MPC's
acceleration bound, which has no state here (``problem.bounded`` beyond x, y, z, psi is ignored).

As :class:`~vtol_mj.control.qcqp.QcqpMpc`: the NLP is built once, with ``(x_0, p_goal, psi_goal, Qf)`` and the
sample's constrained spheres (stage-wise centres and radii, :func:`~vtol_mj.control.qcqp.sphere_parameters`) as
parameters; each solve is first attempted hard (slacks pinned at 0), and only if that fails with
the slacks free; it is warm started from the previous solution shifted by one sample (the last
stage extended by one more RK4 step under the last input), primal and dual, with
``mu_init = 1e-6``. The first solve starts from the hover input's roll-out from ``x_0``.

``nlp_solver="fatrop"`` solves the same NLP with fatrop (CasADi's ``fatrop`` plugin, the OCP structure
detected automatically): the same cost, dynamics and safety expressions, only ordered stage by stage,
``(x_0, u_0, s_0, x_1, ..., x_N)``, the gap-closing rows ``x_{k+1} - RK4(x_k, u_k)`` of each stage followed by
its safety rows. fatrop's stage-wise form needs two changes: ``x_0`` is a variable, pinned to the measurement
by its bounds, and in safety row ``k`` the position ``p_{k+1}`` is replaced by the shooting map's
``RK4(x_k, u_k)`` (so the row depends on stage ``k`` alone; where the dynamics hold, nothing changes). The
objective is scaled as IPOPT scales it by default (gradient-based: ``min(1, 100 / |grad f(w_0)|_inf)``). Hard,
then soft, as above; the hard problem has no slack variables at all (IPOPT too makes the pinned slacks
parameters). fatrop takes no dual initial guess: the warm start is the shifted plan, primal only, with
``mu_init = 1e-3`` and bound pushes of 1e-6 (:func:`fatrop_solver`).
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg

from ..model.dynamics import rigid_body
from ..model.plan import Plan, shift_stages
from ..model.problem import MpcProblem, sample_spheres
from ..model.safety import Spheres, barrier, condition, constraint_margin, scaled_margin
from ..model.state import N_U, N_X
from ..model.vehicle import GRAVITY, Vehicle
from .options import NLP_SOLVER, NLP_SOLVERS
from .qcqp import sphere_parameters, symbolic_spheres
from .solvers import IPOPT_SOLVED, ipopt_solver, ipopt_stats

#: IPOPT's ``nlp_scaling_max_gradient``: the fatrop variant scales its objective as IPOPT does by default.
OBJECTIVE_MAX_GRADIENT = 100.0
#: fatrop's return flags (``stats()["fatrop"]["return_flag"]``, its ``IpSolverReturnFlag``), by value.
FATROP_FLAGS = ("Success", "MaxIterExceeded", "StopAtTinyStep", "StopAtAcceptablePoint", "LocalInfeasibility",
                "FeasiblePointFound", "DivergingIterates", "ErrorInStepComputation", "InvalidOption",
                "InternalError", "Unknown")  # fmt: skip

#: Bound on |roll| and |pitch| [rad] of every predicted state: away from the Euler singularity at pi/2.
MAX_TILT = 1.2
#: Indices in x of the bounded outputs x, y, z, psi (``problem.z_lo[:4]``, ``problem.z_hi[:4]``).
X_OUTPUT = (0, 1, 2, 5)


def rk4(f: ca.Function, x: ca.SX, u: ca.SX, delta: float, steps: int) -> ca.SX:
    """``steps`` classical RK4 steps of ``delta / steps`` for ``x_dot = f(x, u)``, ``u`` held."""
    h = delta / steps
    for _ in range(steps):
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def weights(vehicle: Vehicle, problem: MpcProblem) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal stage weights ``Qx`` (12,) and the controls' ``Ru`` (4, 4) from the linear MPC's ``Q``, ``R``
    (module docstring)."""
    q, r = np.diag(problem.Q), np.diag(problem.R)
    g2, m = GRAVITY**2, vehicle.mass
    Ix, Iy, Iz = np.diag(vehicle.J)
    # Chains: x at z[0:4], y at z[4:8], z at z[8:12] (position, velocity, acceleration, jerk); psi at z[12:14].
    Qx = np.array(
        [
            q[0],
            q[4],
            q[8],  # p
            q[6] * g2,
            q[2] * g2,
            q[12],  # phi (a_y), theta (a_x), psi
            q[1],
            q[5],
            q[9],  # v
            q[7] * g2,
            q[3] * g2,
            q[13],
        ]
    )  # p (jerk y), q (jerk x), r (yaw rate)
    Rw = np.array([q[10] / m**2, r[1] * (GRAVITY / Ix) ** 2, r[0] * (GRAVITY / Iy) ** 2, r[3] / Iz**2])
    return Qx, vehicle.B.T @ np.diag(Rw) @ vehicle.B


def _stage_order(N: int, o: int, slack: bool) -> tuple[np.ndarray, np.ndarray]:
    """fatrop's stage order ``(x_0, u_0, s_0, x_1, ..., u_{N-1}, s_{N-1}, x_N)`` (without the ``s_k`` unless
    ``slack``) as indices into ``(x_0, vec(X), vec(U), s)``, and ``(gap_0, rows_0, ..., gap_{N-1}, rows_{N-1})``
    as indices into ``(vec(dynamics), rows)``: the IPOPT variant's layout, the measured x_0 in front."""
    x = [N_X * k + np.arange(N_X) for k in range(N + 1)]
    u = [N_X * (N + 1) + N_U * k + np.arange(N_U) for k in range(N)]
    s = [N_X * (N + 1) + N_U * N + o * k + np.arange(o if slack else 0) for k in range(N)]
    z = np.concatenate([i for k in range(N) for i in (x[k], u[k], s[k])] + [x[N]])
    g = np.concatenate([i for k in range(N) for i in (N_X * k + np.arange(N_X), N_X * N + o * k + np.arange(o))])
    return z, g


def fatrop_solver(
    name: str, nlp: dict, equality: np.ndarray, *, tol: float, max_iter: int, **options: Any
) -> ca.Function:
    """A CasADi ``nlpsol`` on fatrop, quiet, its OCP structure detected from the stage-ordered ``nlp``.

    ``equality`` flags the gap-closing rows ``x_{k+1} - F(x_k, u_k)`` of ``nlp["g"]``. fatrop takes no
    dual initial guess, so a warm start is primal only: ``mu_init = 1e-3`` (fatrop's default 0.1 costs
    5 iterations a sample in closed loop, 1e-6 strays to another local solution from an unsafe start)
    and bound pushes of 1e-6 (measured on the paper's task, N = 20, 10). ``options``: further fatrop
    options, overriding these.
    """
    fatrop: dict[str, Any] = {"print_level": 0, "tol": tol, "max_iter": max_iter, "mu_init": 1e-3,
                              "bound_push": 1e-6, "bound_frac": 1e-6, **options}  # fmt: skip
    opts: dict[str, Any] = {"structure_detection": "auto", "equality": [bool(e) for e in equality],
                            "print_time": False, "fatrop": fatrop}  # fmt: skip
    return ca.nlpsol(name, "fatrop", nlp, opts)


class _FatropOcp:
    """The NLP in ``z = (x_0, vec(X), vec(U), s)`` with cost ``cost`` and constraints ``g`` (the IPOPT
    layout's rows), on fatrop in stage order (:func:`_stage_order`), the objective scaled as IPOPT does."""

    def __init__(self, cost: ca.SX, g: ca.SX, z: ca.SX, p: ca.SX, N: int, o: int, slack: bool, options: dict):
        self.z_order, self.g_order = _stage_order(N, o, slack)
        w, scale = z[self.z_order], ca.SX.sym("scale")
        self.cost_gradient = ca.Function("grad_f", [w, p], [ca.gradient(cost, w)])
        nlp = {"x": w, "p": ca.vertcat(p, scale), "f": scale * cost, "g": g[self.g_order]}
        self.solver = fatrop_solver("nmpc", nlp, self.g_order < N * N_X, **options)

    def __call__(self, z0: np.ndarray, lbz: np.ndarray, ubz: np.ndarray, p: np.ndarray, lbg: np.ndarray,
                 ubg: np.ndarray) -> tuple[np.ndarray, dict]:  # fmt: skip
        """Solve from ``z0`` within ``lbz, ubz`` (all in the ``z`` layout); the solution in that layout (0 for
        the slacks of the hard problem) and the statistics."""
        zo, go = self.z_order, self.g_order
        w0 = z0[zo]
        # IPOPT's default gradient-based objective scaling (max gradient 100 at the initial point): fatrop has none.
        gradient = float(np.max(np.abs(np.asarray(self.cost_gradient(w0, p)))))
        scale = OBJECTIVE_MAX_GRADIENT / gradient if gradient > OBJECTIVE_MAX_GRADIENT else 1.0
        sol = self.solver(x0=w0, p=np.append(p, scale), lbx=lbz[zo], ubx=ubz[zo], lbg=lbg[go], ubg=ubg[go])
        z = np.zeros(len(z0))
        z[zo] = np.asarray(sol["x"]).ravel()
        return z, self.solver.stats()


class Nmpc:
    """NMPC-DCBF: multiple shooting, RK4, IPOPT (or fatrop) through CasADi (see the module docstring).

    Parameters
    ----------
    vehicle : Vehicle
        Mass, inertia, allocation (four actuators) of the model; ``hover_ctrl`` for the input reference.
    problem : MpcProblem
        Horizon, sample time ``delta``, weights, obstacles, safety form, gamma,
        slack penalty and the x, y, z, psi bounds.
    ctrl_range : ndarray (4, 2)
        Input bounds: the actuators' ranges as MuJoCo clamps them.
    rk4_steps : int
        RK4 sub-steps per sample.
    tol, max_iter : float, int
        The NLP solver's ``tol`` and ``max_iter``.
    ipopt_options : dict, optional
        Further IPOPT options (without the ``ipopt.`` prefix), overriding the defaults.
    nlp_solver : str
        ``ipopt`` or ``fatrop`` (:data:`NLP_SOLVERS`; the module docstring).
    fatrop_options : dict, optional
        Further fatrop options (without the ``fatrop.`` prefix), overriding those of :func:`fatrop_solver`.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        problem: MpcProblem,
        ctrl_range: np.ndarray,
        *,
        rk4_steps: int = 1,
        tol: float = 1e-6,
        max_iter: int = 100,
        ipopt_options: dict | None = None,
        nlp_solver: str = NLP_SOLVER,
        fatrop_options: dict | None = None,
    ):
        if nlp_solver not in NLP_SOLVERS:
            raise ValueError(f"nlp_solver must be one of {', '.join(NLP_SOLVERS)}, not {nlp_solver!r}")
        self.nlp_solver = nlp_solver
        self.vehicle, self.problem = vehicle, problem
        self.N, self.o = N, o = problem.horizon, problem.spheres.count
        self.delta = problem.delta
        if vehicle.n_actuators != N_U:
            raise ValueError(f"the nmpc baseline plans {N_U} actuator controls; this vehicle has {vehicle.n_actuators}")
        model = rigid_body(vehicle)
        u_act = ca.SX.sym("u", N_U)
        wrench = ca.mtimes(ca.sparsify(ca.DM(vehicle.B)), u_act)
        f = ca.Function("f", [model.x, u_act], [ca.substitute(model.rhs(), model.u, wrench)])
        self.step = ca.Function("rk4", [model.x, u_act], [rk4(f, model.x, u_act, self.delta, rk4_steps)])
        self._rollout = self.step.mapaccum("rollout", N)
        self.u_hover = vehicle.hover_ctrl
        self.ctrl_range = np.asarray(ctrl_range, dtype=float).reshape(N_U, 2)

        x_sym, u_sym = ca.SX.sym("x", N_X), ca.SX.sym("u", N_U)
        x_next = self.step(x_sym, u_sym)
        self._linearization = ca.Function(
            "AB", [x_sym, u_sym], [ca.jacobian(x_next, x_sym), ca.jacobian(x_next, u_sym)]
        )
        self.Qx, self.Ru = weights(vehicle, problem)
        self._terminal: tuple[float, np.ndarray] | None = None  # (goal yaw, Qf) of the last goal

        x0, p_goal, psi_goal = ca.SX.sym("x0", N_X), ca.SX.sym("p_goal", 3), ca.SX.sym("psi_goal")
        P = ca.SX.sym("P", N_X, N_X)
        X, U, s = ca.SX.sym("X", N_X, N), ca.SX.sym("U", N_U, N), ca.SX.sym("s", N * o)
        c_sym, r_sym = ca.SX.sym("c", (N + 1) * o * 3), ca.SX.sym("r", (N + 1) * o)
        spheres = symbolic_spheres(c_sym, r_sym, N + 1, o)  # the sample's, stages 0..N: NLP parameters
        x_ref = ca.vertcat(p_goal, 0, 0, psi_goal, ca.SX.zeros(6))
        E, D = X - ca.repmat(x_ref, 1, N), U - ca.repmat(ca.DM(self.u_hover), 1, N)
        cost = (
            ca.sum2(ca.mtimes(ca.DM(self.Qx).T, E[:, :-1] ** 2))
            + ca.bilin(P, E[:, -1], E[:, -1])
            + ca.sum2(ca.sum1(D * ca.mtimes(ca.sparsify(ca.DM(self.Ru)), D)))
            + 0.5 * problem.slack_penalty * ca.sumsqr(s)
        )
        shot = self.step.map(N)(ca.horzcat(x0, X[:, :-1]), U)  # RK4(x_k, u_k), k = 0..N-1
        dynamics = X - shot
        path = np.array([[x0[i] for i in range(3)]] + [[X[i, k] for i in range(3)] for k in range(N)], dtype=object)
        H = barrier(path, spheres)  # (N+1, o) of SX: H(p_k, t_k), k = 0..N
        rows = [
            scaled_margin(condition(H[k + 1, j], H[k, j], problem.safety, problem.gamma), spheres.radii[k + 1, j])
            + s[k * o + j]
            for k in range(N)
            for j in range(o)
        ]
        x_lo, x_hi = np.full(N_X, -np.inf), np.full(N_X, np.inf)
        x_lo[list(X_OUTPUT)], x_hi[list(X_OUTPUT)] = problem.z_lo[:4], problem.z_hi[:4]
        x_lo[3:5], x_hi[3:5] = -MAX_TILT, MAX_TILT
        lbx = np.concatenate([np.tile(x_lo, N), np.tile(self.ctrl_range[:, 0], N), np.zeros(N * o)])
        ubx = np.concatenate([np.tile(x_hi, N), np.tile(self.ctrl_range[:, 1], N), np.full(N * o, np.inf)])
        g_bounds = {"lbg": np.zeros(N * (N_X + o)), "ubg": np.concatenate([np.zeros(N * N_X), np.full(N * o, np.inf)])}
        self._soft = dict(lbx=lbx, ubx=ubx, **g_bounds)
        self._hard = dict(lbx=lbx, ubx=np.concatenate([ubx[: N * (N_X + N_U)], np.zeros(N * o)]), **g_bounds)
        if nlp_solver == "ipopt":
            nlp = {
                "x": ca.vertcat(ca.vec(X), ca.vec(U), s),
                "p": ca.vertcat(x0, p_goal, psi_goal, ca.vec(P), c_sym, r_sym),
                "f": cost,
                "g": ca.vertcat(ca.vec(dynamics), *rows),
            }
            self._solver = ipopt_solver("nmpc", nlp, tol=tol, max_iter=max_iter, hessian_approximation="exact",
                                        **(ipopt_options or {}))  # fmt: skip
        else:
            # The same expressions in stage order, x_0 a variable (pinned to the measurement by its bounds). Row
            # k couples p_k and p_{k+1}; fatrop's stage k sees only (x_k, u_k, s_k): p_{k+1} = RK4(x_k, u_k) there.
            staged = [ca.substitute(ca.vertcat(*rows[k * o : (k + 1) * o]), X[:, k], shot[:, k]) for k in range(N)]
            z, p = ca.vertcat(x0, ca.vec(X), ca.vec(U), s), ca.vertcat(p_goal, psi_goal, ca.vec(P), c_sym, r_sym)
            g = ca.vertcat(ca.vec(dynamics), *(staged if o else []))
            options = dict(tol=tol, max_iter=max_iter, **(fatrop_options or {}))
            # Two solvers of fixed structure: CasADi rebuilds its fatrop solver when the split into equalities and
            # inequalities changes (as pinning the slacks by their bounds would), and the rebuilt one then solves as
            # with fatrop's default tol 1e-8 (casadi 3.8.2, measured). Hard: no slacks (IPOPT makes them parameters).
            no_slack = ca.SX.zeros(N * o)
            self._fatrop = (
                _FatropOcp(ca.substitute(cost, s, no_slack), ca.substitute(g, s, no_slack), z, p, N, o, False, options),
                _FatropOcp(cost, g, z, p, N, o, True, options),
            )
        self._multipliers: dict[str, np.ndarray] = {}
        self.previous: Plan | None = None

    def rollout(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        """States ``x_0..x_N`` (N+1, 12) under inputs ``u`` (N, 4), by the NLP's own RK4."""
        return np.vstack([x0, np.asarray(self._rollout(x0, u.T)).T])

    def terminal_weight(self, goal_yaw: float) -> np.ndarray:
        """``Qf`` (12, 12): the DARE solution of the RK4 model linearized at hover with yaw ``goal_yaw``."""
        if self._terminal is None or self._terminal[0] != goal_yaw:
            x_ref = np.zeros(N_X)
            x_ref[5] = goal_yaw
            A, B = (np.asarray(M) for M in self._linearization(x_ref, self.u_hover))
            self._terminal = float(goal_yaw), scipy.linalg.solve_discrete_are(A, B, np.diag(self.Qx), self.Ru)
        return self._terminal[1]

    def _guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (N, 12) and inputs (N, 4) of the initial guess: the previous plan shifted, else the hover
        input's roll-out from x0."""
        if self.previous is None:
            u = np.tile(self.u_hover, (self.N, 1))
            return self.rollout(x0, u)[1:], u
        x, u = self.previous.x, self.previous.v
        last = np.asarray(self.step(x[-1], u[-1])).ravel()
        return np.vstack([x[2:], last]), np.vstack([u[1:], u[-1:]])

    def solve(self, x0: np.ndarray, goal_position: np.ndarray, goal_yaw: float, spheres: Spheres | None = None) -> Plan:
        """Solve from the measured state ``x0`` (12,) towards ``goal_position`` (3,), ``goal_yaw`` (continuous),
        keeping out of the sample's ``spheres`` (static or stage-wise, NLP parameters; None: ``problem.spheres``)."""
        t0 = time.perf_counter()
        pr, N, o = self.problem, self.N, self.o
        spheres = sample_spheres(pr, spheres)
        x0 = np.asarray(x0, dtype=float)
        x_guess, u_guess = self._guess(x0)
        params = np.concatenate([x0, goal_position, [goal_yaw], self.terminal_weight(goal_yaw).ravel(),
                                 sphere_parameters(spheres, N)])  # fmt: skip
        w0 = np.concatenate([x_guess.ravel(), u_guess.ravel(), np.zeros(N * o)])
        sol, stats = self._call(w0, params, soft=False)
        iterations, used_slack = int(stats["iter_count"]), not self._solved(stats)
        if used_slack:
            path = np.vstack([x0, x_guess])[:, :3]
            margin = constraint_margin(path, spheres, pr.safety, pr.gamma)
            s0 = np.maximum(scaled_margin(-margin, spheres.row_radii(N)), 0.0)
            sol, stats = self._call(np.concatenate([w0[: N * (N_X + N_U)], s0.ravel()]), params, soft=True)
            iterations += int(stats["iter_count"])
        w = np.asarray(sol["x"]).ravel()
        ok = self._solved(stats) and bool(np.all(np.isfinite(w)))
        if ok:
            # IPOPT relaxes bounds by 1e-8 relative (bound_relax_factor): clip to what the actuators apply.
            u = np.clip(w[N * N_X : N * (N_X + N_U)].reshape(N, N_U), *self.ctrl_range.T)
            slack = np.maximum(w[N * (N_X + N_U) :].reshape(N, o), 0.0) if used_slack else np.zeros((N, o))
            if self.nlp_solver == "ipopt":  # fatrop takes no dual initial guess
                lam_x, lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel()
                self._multipliers = {"lam_x0": shift_stages(lam_x, (N_X, N_U, o), N),
                                     "lam_g0": shift_stages(lam_g, (N_X, o), N)}  # fmt: skip
        else:  # keep the shifted plan, clipped to the input bounds
            u, slack, self._multipliers = np.clip(u_guess, *self.ctrl_range.T), np.zeros((N, o)), {}
        x = self.rollout(x0, u)
        margin = constraint_margin(x[:, :3], spheres, pr.safety, pr.gamma)
        out = x[1:, list(X_OUTPUT)]
        bound_violation = np.maximum(pr.z_lo[:4] - out, out - pr.z_hi[:4])
        violation = max(0.0, float(np.max(-margin, initial=0.0)), float(np.max(bound_violation, initial=0.0)))
        status, elapsed = self._status(stats), time.perf_counter() - t0
        plan = Plan(u, slack, margin, violation, status, iterations, 0, elapsed, ok, x=x, softened=used_slack)
        self.previous = plan
        return plan

    def _call(self, w0: np.ndarray, params: np.ndarray, soft: bool) -> tuple[dict, dict]:
        """One solve of the hard or the soft problem from ``w0`` (the layout ``X, U, s``); the solution ``x`` in
        that layout."""
        bounds = self._soft if soft else self._hard
        if self.nlp_solver == "ipopt":
            sol = self._solver(x0=w0, p=params, **bounds, **self._multipliers)
            return sol, ipopt_stats(self._solver)
        x0 = params[:N_X]  # fatrop: a variable, pinned by its bounds
        z, stats = self._fatrop[soft](np.concatenate([x0, w0]), np.concatenate([x0, bounds["lbx"]]),
                                      np.concatenate([x0, bounds["ubx"]]), params[N_X:], bounds["lbg"],
                                      bounds["ubg"])  # fmt: skip
        return {"x": z[N_X:]}, stats

    def _solved(self, stats: dict) -> bool:
        """Whether a solve's ``stats`` tell a usable solution."""
        if self.nlp_solver == "ipopt":
            return stats["return_status"] in IPOPT_SOLVED
        return bool(stats["success"])

    def _status(self, stats: dict) -> str:
        """The solver's word: IPOPT's return status, or fatrop's return flag by name."""
        if self.nlp_solver == "ipopt":
            return stats["return_status"]
        flag = int(stats["fatrop"]["return_flag"])
        return f"fatrop {FATROP_FLAGS[flag] if 0 <= flag < len(FATROP_FLAGS) else flag}"
