"""The CBF-QP baseline: a nominal LQR minimally modified by a high-order CBF, one small QP per sample.

On the linear-equivalent chains (``p, p', p'', p'''`` of x, y, z; snap ``s = v_xyz``) the
barrier ``H = |d|^2 - r^2``, ``d = p - c``, has relative degree 4 in the snap. Its time
derivatives along ``z_dot = A_z z + B_z v`` are::

    H'    = 2 d.p'
    H''   = 2 (p'.p' + d.p'')
    H'''  = 2 (3 p'.p'' + d.p''')
    H'''' = 2 (3 p''.p'' + 4 p'.p''' + d.s)              (affine in v)

The high-order CBF with every class-K function linear with the pole ``a`` (Nguyen & Sreenath;
Xiao & Belta) is ``psi_4 = (d/dt + a)^4 H = H'''' + 4a H''' + 6a^2 H'' + 4a^3 H' + a^4 H >= 0``.
While ``psi_0 = H, psi_1, ..., psi_3`` (``psi_{i+1} = psi_i' + a psi_i``) are >= 0 at the start
(from rest with ``H > 0`` they are ``a^i H``), ``psi_4 >= 0`` keeps them all >= 0 and in
particular ``H(t + delta) >= e^{-a delta} H(t)``. With the default pole
``e^{-a delta} = 1 - gamma`` this is the MPC's discrete CBF (eq. 46) sample to sample.

Each sample solves, for the measured ``z`` held over the sample::

    min_v |v - v_nom|^2   s.t.  psi_4(z, v) >= 0 per obstacle,   v_min <= v <= v_max
    v_nom = clip(-K (z - z_ref), v_min, v_max)        (the MPC's LQR gain)

and, only when that QP is infeasible, the same QP with one free slack per obstacle row under
``slack_penalty / 2 * s^2`` (the box stays hard), as :class:`~vtol_mj.control.rti.RtiMpc` does. The
state bounds of :class:`~vtol_mj.model.problem.MpcProblem` are not constraints of the filter; the returned
plan reports their violation. ``psi_4 >= 0`` is imposed at the sample instants with ``v`` held
in between: the guarantee above is the continuous-time one.

**Moving obstacles, changing radii.** With the sample's constrained spheres stage-wise (an
:class:`~vtol_mj.control.protocol.Observation` whose ``constrained`` has stages ``k = 0..N``), the filter
reads stage 0's centres and radii and their rates over the first sample, ``c' = (c_1 - c_0) / delta``,
``r' = (r_1 - r_0) / delta`` (:func:`sphere_motion`), and assumes both linear in time over the sample
(``c'' = c''' = c'''' = 0``, ``r'' = 0``: piecewise-constant velocity). With ``d = p - c(t)``, ``d' = p' - c'``::

    H     = |d|^2 - r^2
    H'    = 2 d.d' - 2 r r'
    H''   = 2 (d'.d' + d.p'') - 2 r'^2
    H'''  = 2 (3 d'.p'' + d.p''')
    H'''' = 2 (3 p''.p'' + 4 d'.p''' + d.s)

(the static forms above with ``c' = 0``, ``r' = 0``; a static set keeps them, computed as before). Its plan's
margins are the MPC's discrete ones against stages 0 and 1.

**Head-on tie-break.** With start, obstacle centre and goal collinear, ``v_nom`` and ``grad H``
are parallel: the filter only brakes along the line, and the vehicle stalls on the barrier in
front of the obstacle (a saddle; measured on the paper's task: stuck for good on the line, 21 s
to the goal from 1 um off it). :func:`tie_broken_nominal` turns ``v_nom`` by at most
:data:`~vtol_mj.model.safety.TIE_BREAK_ANGLE` where it points at an obstacle's centre, so the vehicle
passes on the side the MPC's tie-break takes. Only the objective changes; the constraint stays exact.
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.sparse as sp

from ..model.plan import Plan, one_step_plan
from ..model.problem import MpcProblem, sample_spheres
from ..model.safety import TIE_BREAK_ANGLE, Spheres, barrier, tie_break_plane
from ..model.state import N_V, Z_CHAIN, Z_POSITION
from .solvers import QP_SOLVED, QpResult, osqp_setup, osqp_solve

#: OSQP's eps_abs = eps_rel.
_EPS = 1e-8


def default_pole(problem: MpcProblem) -> float:
    """``a = -ln(1 - gamma) / delta``: the continuous rate of the MPC's decay, ``e^{-a delta} = 1 - gamma``.

    The same pole serves ``safety = "ed"``, whose MPC has no decay of its own.
    """
    if problem.gamma >= 1.0:
        raise ValueError("gamma = 1 gives an infinite pole: pass pole explicitly")
    return -math.log(1.0 - problem.gamma) / problem.delta


#: The motion of a sample's spheres over it: the centres' velocities (o, 3) [m/s], the radii's rates (o,) [m/s].
Motion = tuple[np.ndarray, np.ndarray]


def barrier_derivatives(
    z: np.ndarray, spheres: Spheres, motion: Motion | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``H, H', H'', H'''`` (4, o) at ``z`` (14,), and ``H'''' = drift + grad . s``: drift (o,), grad (o, 3).

    ``spheres`` static (one stage); ``motion``: the moving forms of the module docstring (None: at rest, the
    static forms)."""
    p, p1, p2, p3 = z[Z_CHAIN]
    d = p - spheres.centers  # (o, 3)
    if motion is None:
        H = np.stack([barrier(p, spheres), 2.0 * d @ p1, 2.0 * (p1 @ p1 + d @ p2), 2.0 * (3.0 * p1 @ p2 + d @ p3)])
        drift = np.full(spheres.count, 2.0 * (3.0 * p2 @ p2 + 4.0 * p1 @ p3))
        return H, drift, 2.0 * d
    c_dot, r_dot = motion
    d1, r = p1 - c_dot, spheres.radii  # d' (o, 3)
    H1 = 2.0 * np.einsum("oi,oi->o", d, d1) - 2.0 * r * r_dot
    H2 = 2.0 * (np.einsum("oi,oi->o", d1, d1) + d @ p2) - 2.0 * r_dot**2
    H = np.stack([barrier(p, spheres), H1, H2, 2.0 * (3.0 * d1 @ p2 + d @ p3)])
    return H, 2.0 * (3.0 * p2 @ p2 + 4.0 * d1 @ p3), 2.0 * d


def sphere_motion(spheres: Spheres, delta: float) -> tuple[Spheres, Motion | None]:
    """A sample's spheres as the filter reads them: stage 0's (static), and for stage-wise spheres their motion
    over the first sample, ``c' = (c_1 - c_0) / delta``, ``r' = (r_1 - r_0) / delta`` (None for static ones)."""
    now = spheres.at(0)
    if not spheres.is_staged:
        return now, None
    nxt = spheres.at(1)
    return now, ((nxt.centers - now.centers) / delta, (nxt.radii - now.radii) / delta)


def hocbf_row(
    z: np.ndarray, spheres: Spheres, pole: float, motion: Motion | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``psi_4 = grad . s + offset`` at ``z`` (14,): grad (o, 3) = 2 d and offset (o,).

    ``offset = 2 (3 p''.p'' + 4 p'.p''') + 4a H''' + 6a^2 H'' + 4a^3 H' + a^4 H`` (with ``motion``, the
    spheres' velocities and radius rates: ``d' = p' - c'`` for ``p'`` in the drift, :func:`barrier_derivatives`).
    """
    H, drift, grad = barrier_derivatives(z, spheres, motion)
    weights = np.array([1.0, 4.0, 6.0, 4.0]) * pole ** np.arange(4, 0, -1)  # a^4, 4a^3, 6a^2, 4a on H..H'''
    return grad, drift + weights @ H


def hocbf(z: np.ndarray, v: np.ndarray, spheres: Spheres, pole: float, motion: Motion | None = None) -> np.ndarray:
    """``psi_4 = (d/dt + a)^4 H`` (o,) at ``z`` (14,) under the input ``v`` (4,)."""
    grad, offset = hocbf_row(z, spheres, pole, motion)
    return grad @ v[:3] + offset


def tie_broken_nominal(
    v: np.ndarray, p: np.ndarray, spheres: Spheres, goal: np.ndarray, v_min: np.ndarray, v_max: np.ndarray
) -> np.ndarray:
    """The nominal input ``v`` (4,) at the position ``p`` (3,), turned off a head-on course.

    Where the snap ``v_xyz`` points within :data:`~vtol_mj.model.safety.TIE_BREAK_ANGLE` of an obstacle's
    centre (bearings in the plane of :func:`~vtol_mj.model.safety.tie_break_plane`: normal to world z,
    or to world y when the goal lies straight above or below the obstacle), it is turned about that
    axis onto the bearing ``-TIE_BREAK_ANGLE`` from the centre. That moves the vehicle round the
    obstacle in the positive sense, the side the MPC's tie-break passes on. A turned snap that
    leaves ``[v_min, v_max]`` (which contains 0) is shrunk back into it, its direction kept.
    """
    s = v[:3].copy()
    for c, i, j in zip(spheres.centers, *tie_break_plane(spheres, goal)):
        w = c - p
        if math.hypot(s[i], s[j]) <= 1e-12 or math.hypot(w[i], w[j]) <= 1e-12:
            continue
        bearing = (math.atan2(s[j], s[i]) - math.atan2(w[j], w[i]) + math.pi) % (2.0 * math.pi) - math.pi
        if abs(bearing) < TIE_BREAK_ANGLE:
            turn = -TIE_BREAK_ANGLE - bearing
            cs, sn = math.cos(turn), math.sin(turn)
            s[i], s[j] = cs * s[i] - sn * s[j], sn * s[i] + cs * s[j]
    if np.array_equal(s, v[:3]):
        return v
    bound = np.where(s > 0, v_max[:3], v_min[:3])
    reach = np.divide(bound, s, out=np.full(3, np.inf), where=s != 0)
    out = v.copy()
    out[:3] = s * min(1.0, float(reach.min()))
    return out


class _FilterQP:
    """One OSQP problem over ``v`` (4) and, with ``slack_weight``, one slack per obstacle.

    Cost ``|v - v_nom|^2 (+ slack_weight / 2 |s|^2)``; rows: the box on ``v``, then
    ``n_j . v_xyz (+ s_j) >= lower_j`` per obstacle, whose 3 coefficients are updated in place.
    """

    def __init__(
        self, o: int, v_min: np.ndarray, v_max: np.ndarray, *, slack_weight: float | None, eps: float, max_iter: int
    ):
        ns = o if slack_weight is not None else 0
        # CSC by hand: columns v_x, v_y, v_z hold (box row, o safety rows); v_psi its box row; each slack its row.
        indices = [r for a in range(3) for r in (a, *range(N_V, N_V + o))] + [3] + list(range(N_V, N_V + ns))
        indptr = np.concatenate([np.arange(3) * (1 + o), 3 * (1 + o) + np.arange(ns + 2)])
        self.A_data = np.ones(len(indices))
        self.safe_idx = np.arange(3)[None, :] * (1 + o) + 1 + np.arange(o)[:, None]  # (o, 3) into A_data
        A = sp.csc_matrix((self.A_data, indices, indptr), shape=(N_V + o, N_V + ns))
        P = sp.diags(np.concatenate([np.full(N_V, 2.0), np.full(ns, slack_weight or 0.0)]), format="csc")
        self.q = np.zeros(N_V + ns)
        self.l = np.concatenate([v_min, np.zeros(o)])
        self.u = np.concatenate([v_max, np.full(o, np.inf)])
        self.solver = osqp_setup(P, self.q, A, self.l, self.u, eps=eps, max_iter=max_iter)

    def solve(self, v_nom: np.ndarray, coef: np.ndarray, lower: np.ndarray) -> QpResult:
        """Write the values (the pattern never changes) and solve."""
        self.q[:N_V] = -2.0 * v_nom
        self.l[N_V:] = lower
        self.A_data[self.safe_idx] = coef
        self.solver.update(q=self.q, l=self.l, Ax=self.A_data)
        return osqp_solve(self.solver)


class CbfQp:
    """Nominal LQR on the linear-equivalent model, minimally modified by a QP with a high-order CBF.

    ``v = argmin |v - v_nom|^2`` s.t. ``psi_4 = (d/dt + a)^4 H >= 0`` per obstacle and
    ``v_min <= v <= v_max``, with ``v_nom = clip(-K (z - z_ref))`` turned off a head-on course
    (:func:`tie_broken_nominal`) and ``a`` = ``pole`` or :func:`default_pole`. Each safety row is
    divided by ``2 |d|`` to read ``d/|d| . s >= lower`` in m/s^4 (the unit of the slack), and
    raised by ``backoff`` (OSQP's primal tolerance, below 1e-6 m/s^4), so that a solution within
    OSQP's tolerance meets ``psi_4 >= 0`` exactly. Same interface as :class:`~vtol_mj.control.rti.RtiMpc`;
    ``solve`` returns a one-step :class:`~vtol_mj.model.plan.Plan` whose margins are the MPC's exact
    discrete ones (``problem.safety``, ``gamma``) of ``z_0, A_d z_0 + B_d v``.
    """

    #: Stages of a plan (``RtiMpc.N`` is the horizon): the filter ignores ``problem.horizon``.
    N = 1

    def __init__(self, problem: MpcProblem, *, pole: float | None = None):
        self.problem = problem
        self.pole = float(default_pole(problem) if pole is None else pole)
        if not (math.isfinite(self.pole) and self.pole > 0):
            raise ValueError(f"pole must be finite and > 0, got {self.pole}")
        self.o = o = problem.spheres.count
        # OSQP stops at |A x - z|_inf <= eps (1 + max(|A x|, |z|)), and |n . s| <= sqrt(3) |v|_inf.
        self.backoff = _EPS * (1.0 + 2.0 * float(np.max(np.abs([problem.v_min, problem.v_max]))))
        self.hard = _FilterQP(o, problem.v_min, problem.v_max, slack_weight=None, eps=_EPS, max_iter=4000)
        self.soft = (
            _FilterQP(o, problem.v_min, problem.v_max, slack_weight=problem.slack_penalty, eps=_EPS, max_iter=4000)
            if o
            else None
        )

    def nominal(
        self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None = None
    ) -> np.ndarray:
        """``v_nom = clip(-K (z0 - z_ref), v_min, v_max)``, turned off a head-on course (about the static
        ``spheres``, None: ``problem.spheres``)."""
        pr = self.problem
        v = pr.terminal_law(z0, z_ref)
        spheres = pr.spheres if spheres is None else spheres
        return tie_broken_nominal(v, z0[list(Z_POSITION)], spheres, goal, pr.v_min, pr.v_max)

    def warm_start(self, plan: Plan | None) -> None:
        """Nothing to warm: each sample's QP stands alone."""

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None = None) -> Plan:
        """Filter the nominal input at the measured ``z0`` (14,) towards ``z_ref``; ``goal`` sets the tie-break;
        ``spheres``: the sample's (static, or stage-wise: stage 0 and its motion, the module docstring)."""
        t0 = time.perf_counter()
        pr, _o = self.problem, self.o
        spheres = sample_spheres(pr, spheres)
        now, motion = sphere_motion(spheres, pr.delta)
        v_nom = self.nominal(z0, z_ref, goal, now)
        grad, offset = hocbf_row(z0, now, self.pole, motion)
        scale = 1.0 / np.maximum(np.linalg.norm(grad, axis=1), 1e-9)
        coef, lower = grad * scale[:, None], self.backoff - offset * scale
        res = self.hard.solve(v_nom, coef, lower)
        qp_iters, soft = res.iterations, False
        if res.status not in QP_SOLVED and self.soft is not None:
            res = self.soft.solve(v_nom, coef, lower)
            qp_iters, soft = qp_iters + res.iterations, True
        ok = res.status in QP_SOLVED
        v = res.x[:N_V].copy() if ok else v_nom  # no QP solved: the nominal input, flagged not ok
        plan = one_step_plan(
            pr,
            z0,
            v,
            spheres,
            status=res.status,
            iterations=1,
            qp_iterations=int(qp_iters),
            solve_time=time.perf_counter() - t0,
            ok=ok,
        )
        if ok and soft:
            plan.slack[0] = np.abs(res.x[N_V:])
        return plan
