"""Stage-wise constrained spheres (vtol_mj.model.safety): every function of the barrier against stage k's spheres
at stage k, and every built-in backend reads its sample's spheres (static or stage-wise) from the caller.

A stage-wise set whose stages are all equal gives the static plan (to the solvers' tolerances); a centre moving
at constant velocity (stage k shifted by ``k delta velocity``) or a growing radius gives plans that meet the
time-varying margin ``H(p_{k+1}, t_{k+1}) - (1 - gamma) H(p_k, t_k) >= 0`` on their own predicted path, which
the static plan does not.
"""

import numpy as np
import pytest
from test_mpc import DT, problem
from test_nmpc import PAPER, paper_problem

from vtol_mj.control.cbfqp import CbfQp, barrier_derivatives, hocbf, sphere_motion
from vtol_mj.control.checked import CheckedMpc
from vtol_mj.control.fallback import FallbackChain
from vtol_mj.control.nmpc import Nmpc
from vtol_mj.control.qcqp import QcqpMpc
from vtol_mj.control.rti import RtiMpc
from vtol_mj.model.problem import exact_violation, meets_constraints, terminal_cbf_holds
from vtol_mj.model.safety import (
    Spheres,
    TieBreak,
    barrier,
    condition,
    constraint_margin,
    linearize_barrier,
    scaled_margin,
    tie_break_plane,
)
from vtol_mj.model.state import Z_POSITION, goal_state

P = list(Z_POSITION)
ORIGIN = goal_state([0, 0, 0], 0.0)
#: Tolerance [m^2] of a solver's plan on an exact margin (IPOPT tol 1e-10 / OSQP eps 1e-6 on rows scaled by 2 r).
MARGIN_TOL = 1e-4


def moving(static: Spheres, N: int, velocity, growth: float = 0.0) -> Spheres:
    """``static`` stage-wise over stages 0..N, its centres moving at ``velocity`` [m/s], its radii growing by
    ``growth`` [m] per stage."""
    k = np.arange(N + 1)
    centers = static.centers[None] + k[:, None, None] * DT * np.asarray(velocity, float)
    return Spheres(centers, static.radii[None] + growth * k[:, None])


def test_stage_wise_barrier_is_the_static_one_stage_by_stage():
    rng = np.random.default_rng(3)
    N, o = 6, 2
    staged = Spheres(rng.normal(0, 2, (N + 1, o, 3)), rng.uniform(0.5, 1.5, (N + 1, o)))
    path = rng.normal(0, 3, (N + 1, 3))
    H = barrier(path, staged)
    for k in range(N + 1):
        np.testing.assert_array_equal(H[k], barrier(path[k], staged.at(k)))
    for safety in ("cbf", "ed"):
        margin = constraint_margin(path, staged, safety, 0.2)
        for k in range(N):
            expected = condition(barrier(path[k + 1], staged.at(k + 1)), barrier(path[k], staged.at(k)), safety, 0.2)
            np.testing.assert_allclose(margin[k], expected, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(scaled_margin(np.ones((N, o)), staged.row_radii(N)), 0.5 / staged.radii[1:])
    pts = rng.normal(0, 3, (N + 1, o, 3))
    g, h0 = linearize_barrier(pts, staged)
    for k in range(N + 1):
        g_k, h0_k = linearize_barrier(pts[k : k + 1], staged.at(k))
        np.testing.assert_array_equal(g[k], g_k[0])
        np.testing.assert_allclose(h0[k], h0_k[0], rtol=0, atol=1e-12)
    # The tie-break: point k against stage k's centre, its plane per stage.
    goal = np.zeros(3)
    points = staged.centers[:, 0] + np.array([0.8, 0.02, 0.0])  # near head-on for obstacle 0
    tie = TieBreak(staged, goal)
    i, j = tie_break_plane(staged, goal)
    assert i.shape == j.shape == (N + 1, o)
    for k in range(N + 1):
        static = TieBreak(staged.at(k), goal)
        np.testing.assert_array_equal(tie.turns(points)[k], static.turns(points[k : k + 1])[0])
        np.testing.assert_array_equal(tie.points(points)[k], static.points(points[k : k + 1])[0])


def test_static_spheres_staged_and_back():
    s = Spheres(np.array([[3.5, 3.5, 0.0], [1.0, 0.0, 2.0]]), np.array([1.4, 0.7]))
    staged = s.staged(4)
    assert not s.is_staged and staged.is_staged and staged.count == s.count == 2
    assert staged.centers.shape == (5, 2, 3) and staged.radii.shape == (5, 2)
    assert s.at(3) is s and s.window(1, 9) is s and s.same_centers(s) and s.same_centers(staged.at(2))
    assert not s.same_centers(staged) and not s.same_centers(None)
    path = np.random.default_rng(1).normal(0, 3, (5, 3))
    np.testing.assert_array_equal(constraint_margin(path, staged, "cbf", 0.1), constraint_margin(path, s, "cbf", 0.1))
    # Past its last stage a stage-wise set moves on at its last velocity, its radius held.
    m = moving(s, 3, [1.0, 0.0, 0.0], growth=0.1)
    np.testing.assert_allclose(m.at(6).centers, s.centers + [6 * DT, 0, 0], atol=1e-12)
    np.testing.assert_allclose(m.at(6).radii, s.radii + 0.3, atol=1e-12)
    assert m.window(2, 8).radii.shape == (6, 2)


def test_the_checks_read_the_sample_spheres():
    """exact_violation, meets_constraints and the terminal CBF condition against stage-wise spheres: a path that
    clears the static sphere fails against the same sphere grown by 0.3 m at every stage."""
    pr = problem("ed", horizon=5)
    N = pr.horizon
    z = np.zeros((N + 1, 14))
    z[:, 0] = z[:, 4] = np.linspace(3.5 + 1.5 / np.sqrt(2) + 0.05, 3.5 + 1.5 / np.sqrt(2), N + 1)  # 1.5 m off c
    grown = Spheres(pr.spheres.centers[None].repeat(N + 1, 0), np.full((N + 1, 1), 1.8))
    margin = exact_violation(pr, z)[0]
    assert meets_constraints(pr, z, margin) and margin.min() > 0
    margin_grown, violation = exact_violation(pr, z, spheres=grown)
    assert not meets_constraints(pr, z, margin_grown, spheres=grown) and violation > 0
    rest = goal_state(z[-1, P], 0.0)
    assert terminal_cbf_holds(pr, rest, rest) and not terminal_cbf_holds(pr, rest, rest, grown)


def test_cbf_qp_motion_terms_are_the_time_derivatives():
    """The CBF-QP's H', H'', H''' with a moving centre and a growing radius, against finite differences of
    ``H(p(t), c(t), r(t))`` along the chains' motion (inputs held at 0, centre and radius linear in time)."""
    rng = np.random.default_rng(5)
    z = rng.normal(0, 1, 14)
    s = Spheres(rng.normal(0, 2, (2, 3)), np.array([1.0, 0.6]))
    c_dot, r_dot = rng.normal(0, 1, (2, 3)), np.array([0.3, -0.2])
    H, _, _ = barrier_derivatives(z, s, (c_dot, r_dot))
    p, p1, p2, p3 = (z[[i + j for i in P]] for j in range(4))

    def h(t):
        pt = p + p1 * t + p2 * t**2 / 2 + p3 * t**3 / 6
        return barrier(pt, Spheres(s.centers + c_dot * t, s.radii + r_dot * t))

    e = 1e-3
    fd = [(h(e) - h(-e)) / (2 * e), (h(e) - 2 * h(0) + h(-e)) / e**2,
          (h(2 * e) - 2 * h(e) + 2 * h(-e) - h(-2 * e)) / (2 * e**3)]  # fmt: skip
    for order, (exact, approx) in enumerate(zip(H[1:], fd), start=1):
        np.testing.assert_allclose(exact, approx, rtol=1e-4, atol=1e-4, err_msg=f"H^({order})")
    staged = moving(s, 3, c_dot[0], growth=0.0)
    now, motion = sphere_motion(staged, DT)
    np.testing.assert_allclose(motion[0], np.repeat(c_dot[:1], 2, axis=0), atol=1e-12)
    assert sphere_motion(s, DT) == (s, None)


BACKENDS = {
    "rti": RtiMpc,
    "checked": CheckedMpc,
    "qcqp": QcqpMpc,
    "cbf-qp": CbfQp,
    "fallback": lambda pr: FallbackChain(CheckedMpc(pr)),
}
#: At rest 2.2 m from the constrained sphere's surface, the goal beyond it.
NEAR = goal_state([5.6, 5.4, 0.0], 0.0)


def solve(name: str, N: int, spheres=None):
    """A new backend ``name``'s first plan from :data:`NEAR` (the problem's own spheres where None)."""
    pr = problem("cbf", horizon=N)
    return pr, BACKENDS[name](pr).solve(NEAR, ORIGIN, ORIGIN[P], *([] if spheres is None else [spheres]))


@pytest.mark.parametrize("name", sorted(BACKENDS))
def test_equal_stages_give_the_static_plan(name):
    N = 10
    pr, static = solve(name, N)
    _, same = solve(name, N, pr.spheres.staged(N))
    np.testing.assert_allclose(same.v, static.v, rtol=0, atol=1e-6 * max(1.0, np.abs(static.v).max()))
    np.testing.assert_allclose(same.margin, static.margin, rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", ["rti", "checked", "qcqp", "fallback"])
@pytest.mark.parametrize("velocity, growth", [(0.7, 0.01), (0.0, 0.06)], ids=["moving", "growing"])
def test_mpc_backends_meet_the_time_varying_margin(name, velocity, growth):
    """The centre moving towards the vehicle at ``velocity`` per axis [m/s] and the radius growing by ``growth`` a
    stage: the plan meets the time-varying margin on its own path without slack; the static plan does not (so the
    check can fail); the plan's margins are those margins."""
    N = 10
    pr, static = solve(name, N)
    towards = moving(pr.spheres, N, [velocity, velocity, 0.0], growth)
    _, plan = solve(name, N, towards)
    assert plan.ok and not plan.used_slack and not plan.fallback, plan.status
    margin = constraint_margin(plan.positions, towards, pr.safety, pr.gamma)
    np.testing.assert_allclose(plan.margin, margin, rtol=0, atol=1e-12)
    assert margin.min() >= -MARGIN_TOL
    assert constraint_margin(static.positions, towards, pr.safety, pr.gamma).min() < -MARGIN_TOL


def test_the_cbf_qp_meets_the_moving_high_order_cbf():
    """The obstacle approaching at 1 m/s per axis: the filter's input meets ``psi_4 >= 0`` with the motion terms,
    the static filter's input does not, and its one-step plan keeps the discrete margin against stages 0, 1."""
    N = 10
    pr, static = solve("cbf-qp", N)
    towards = moving(pr.spheres, N, [1.0, 1.0, 0.0])
    filt = CbfQp(pr)
    plan = filt.solve(NEAR, ORIGIN, ORIGIN[P], towards)
    assert plan.ok and not plan.used_slack
    now, motion = sphere_motion(towards, DT)
    assert hocbf(NEAR, plan.v[0], now, filt.pole, motion).min() >= -1e-5
    assert hocbf(NEAR, static.v[0], now, filt.pole, motion).min() < -1.0
    margin = constraint_margin(plan.positions, towards, pr.safety, pr.gamma)
    np.testing.assert_allclose(plan.margin, margin, rtol=0, atol=1e-12)
    assert margin.min() >= -MARGIN_TOL


@pytest.mark.parametrize("nlp_solver", ["ipopt", "fatrop"])
def test_nmpc_reads_stage_wise_spheres(nlp_solver):
    """The NMPC baseline: the same three checks, its centres and radii NLP parameters."""
    N = 10
    pr = paper_problem(horizon=N)
    mpc = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver=nlp_solver)
    x0 = np.zeros(12)
    x0[:3] = NEAR[P]
    goal = np.zeros(3)
    static = mpc.solve(x0, goal, 0.0)
    mpc.previous = None
    same = mpc.solve(x0, goal, 0.0, pr.spheres.staged(N))
    np.testing.assert_allclose(same.v, static.v, rtol=0, atol=1e-4 * np.abs(static.v).max())
    mpc.previous = None
    towards = moving(pr.spheres, N, [0.7, 0.7, 0.0], growth=0.01)
    plan = mpc.solve(x0, goal, 0.0, towards)
    assert plan.ok and not plan.softened, plan.status
    margin = constraint_margin(plan.x[:, :3], towards, pr.safety, pr.gamma)
    np.testing.assert_allclose(plan.margin, margin, rtol=0, atol=1e-12)
    assert margin.min() >= -MARGIN_TOL
    assert constraint_margin(static.x[:, :3], towards, pr.safety, pr.gamma).min() < -MARGIN_TOL


def test_the_fast_path_keeps_its_tie_break_while_the_spheres_stay():
    """The head-on tie-break is recomputed when the sample's centres change, kept while they are the same (a new
    object with equal centres, or only the radii changed)."""
    N = 10
    pr = problem("cbf", horizon=N)
    mpc = RtiMpc(pr)
    mpc.solve(NEAR, ORIGIN, ORIGIN[P])
    first = mpc._tie
    mpc.solve(NEAR, ORIGIN, ORIGIN[P], pr.spheres)
    assert mpc._tie is first
    towards = moving(pr.spheres, N, [1.0, 1.0, 0.0])
    mpc.solve(NEAR, ORIGIN, ORIGIN[P], towards)
    assert mpc._tie is not first and mpc._tie.spheres.is_staged
    kept = mpc._tie
    mpc.solve(NEAR, ORIGIN, ORIGIN[P], moving(pr.spheres, N, [1.0, 1.0, 0.0]))  # equal, a new object
    assert mpc._tie is kept
    mpc.solve(NEAR, ORIGIN, ORIGIN[P], moving(pr.spheres, N, [1.0, 1.0, 0.0], growth=0.01))  # radii only
    assert mpc._tie is kept
    mpc.solve(NEAR, ORIGIN, ORIGIN[P], moving(pr.spheres, N, [1.0, 0.9, 0.0]))
    assert mpc._tie is not kept
    with pytest.raises(ValueError, match="hold 2 obstacles, the problem 1"):
        mpc.solve(NEAR, ORIGIN, ORIGIN[P], Spheres(np.zeros((2, 3)), np.ones(2)))
