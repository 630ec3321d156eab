"""The CBF-QP baseline: HOCBF derivatives against AD, the filter QP, the paper's task on the linear model."""

import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from vtol_mj.control import cbfqp
from vtol_mj.control.cbfqp import CbfQp, barrier_derivatives, default_pole, hocbf, tie_broken_nominal
from vtol_mj.model.dfl import linear_equivalent
from vtol_mj.model.problem import build_problem, discretize
from vtol_mj.model.safety import Spheres, barrier, constraint_margin
from vtol_mj.model.state import N_Z, Z_POSITION, goal_state
from vtol_mj.sim.build import agility_for, problem_for, scene_for
from vtol_mj.sim.scenario import load_scenario, with_overrides

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
P = list(Z_POSITION)


def paper_problem(spheres: Spheres | None = None, safety: str | None = None):
    """The MpcProblem of scenarios/paper.toml as a run builds it, optionally with other constrained spheres."""
    sc = with_overrides(load_scenario(PAPER), safety=safety)
    pr = problem_for(sc)
    return sc, pr if spheres is None else build_problem(
        sc.controller.mpc_settings(agility_for(sc, scene_for(sc).vehicle)), spheres
    )


def inflation() -> float:
    """The paper vehicle's bounding radius, by which a run inflates the obstacles."""
    return scene_for(load_scenario(PAPER)).bounding_radius


def state(p, v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), j=(0.0, 0.0, 0.0)) -> np.ndarray:
    z = goal_state(p, 0.0)
    for k, x in enumerate((v, a, j), start=1):
        z[[i + k for i in P]] = x
    return z


def test_barrier_derivatives_are_the_lie_derivatives():
    """H, H', H'', H''' and H'''' along z_dot = A_z z + B_z v, against CasADi AD; psi_4 likewise."""
    rng = np.random.default_rng(0)
    spheres = Spheres(rng.normal(0, 3, (3, 3)), rng.uniform(0.5, 2.0, 3))
    A_z, B_z = linear_equivalent()
    z_s, v_s = ca.SX.sym("z", N_Z), ca.SX.sym("v", 4)
    f = ca.mtimes(ca.DM(A_z), z_s) + ca.mtimes(ca.DM(B_z), v_s)
    d = z_s[P] - ca.DM(spheres.centers.T)  # (3, o)
    lie = [ca.sum1(d * d).T - ca.DM(spheres.radii**2)]
    for _ in range(4):
        lie.append(ca.mtimes(ca.jacobian(lie[-1], z_s), f))  # H'''' needs no dv/dt: H''' does not depend on v
    pole = 2.1
    psi = sum(math.comb(4, k) * pole ** (4 - k) * lie[k] for k in range(5))
    fn = ca.Function("lie", [z_s, v_s], [ca.horzcat(*lie), psi])
    for _ in range(20):
        z, v = rng.normal(0, 2, N_Z), rng.normal(0, 10, 4)
        L, psi_ad = (np.asarray(x) for x in fn(z, v))
        H, drift, grad = barrier_derivatives(z, spheres)
        np.testing.assert_allclose(H, L[:, :4].T, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(drift + grad @ v[:3], L[:, 4], rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(hocbf(z, v, spheres, pole), psi_ad.ravel(), rtol=1e-12, atol=1e-9)


def test_default_pole_is_the_mpc_decay():
    sc, pr = paper_problem()
    assert pr.A[0, 1] == pytest.approx(sc.controller.dt, rel=1e-12)  # A_d = e^{A_z delta}: delta on the superdiagonal
    a = default_pole(pr)
    assert math.exp(-a * sc.controller.dt) == pytest.approx(1.0 - sc.controller.gamma, rel=1e-12)
    assert CbfQp(paper_problem(safety="ed")[1]).pole == a


def test_far_from_obstacles_the_filter_returns_the_nominal_input():
    far = Spheres(np.array([[3.5, -3.5, 0.0], [-20.0, 0.0, 5.0]]), np.array([1.42, 2.0]))
    _, pr = paper_problem(far)
    qp = CbfQp(pr)
    z0, z_ref = state([7, 7, 0], v=[-1.0, -0.5, 0.2], a=[0.3, 0, 0]), goal_state([0, 0, 0], 0.0)
    plan = qp.solve(z0, z_ref, np.zeros(3))
    v_nom = np.clip(-pr.K @ (z0 - z_ref), pr.v_min, pr.v_max)
    np.testing.assert_array_equal(qp.nominal(z0, z_ref, np.zeros(3)), v_nom)  # not head-on: not turned
    assert plan.ok and plan.status == "solved" and not plan.used_slack
    np.testing.assert_allclose(plan.v[0], v_nom, atol=1e-6)
    assert np.all(hocbf(z0, plan.v[0], pr.spheres, qp.pole) > 1.0)  # inactive
    assert plan.z.shape == (2, N_Z) and plan.v.shape == (1, 4) and plan.slack.shape == plan.margin.shape == (1, 2)
    np.testing.assert_allclose(plan.z[1], pr.A @ z0 + pr.B @ plan.v[0], atol=1e-15)
    np.testing.assert_allclose(plan.margin, constraint_margin(plan.z[:, P], pr.spheres, "cbf", pr.gamma))
    no_obstacles = CbfQp(paper_problem(Spheres(np.zeros((0, 3)), np.zeros(0)))[1])
    np.testing.assert_allclose(no_obstacles.solve(z0, z_ref, np.zeros(3)).v[0], v_nom, atol=1e-6)


def test_near_an_obstacle_the_input_is_projected_onto_the_cbf_half_space():
    """Active psi_4 row: the solution is v_nom projected onto {psi_4 >= 0}, with psi_4 >= -1e-9."""
    spheres = Spheres(np.zeros((1, 3)), np.array([1.42]))
    _, pr = paper_problem(spheres)
    qp = CbfQp(pr)
    z0, z_ref, goal = state([2.6, 0.4, 0.0], v=[-1.0, 0.1, 0.0]), goal_state([-4, 0.5, 0], 0.0), np.array([-4, 0.5, 0])
    plan = qp.solve(z0, z_ref, goal)
    psi = hocbf(z0, plan.v[0], spheres, qp.pole)
    assert plan.ok and not plan.used_slack
    assert psi[0] >= -1e-9 and psi[0] < 1e-4  # active, and met
    v_nom = qp.nominal(z0, z_ref, goal)
    grad = barrier_derivatives(z0, spheres)[2]
    n = grad[0] / np.linalg.norm(grad[0])
    shortfall = -hocbf(z0, v_nom, spheres, qp.pole)[0] / np.linalg.norm(grad[0])
    assert shortfall > 1.0  # the nominal input would break the CBF
    projected = v_nom.copy()
    projected[:3] += shortfall * n
    assert np.all(np.abs(projected) < pr.v_max)  # the box is inactive: the projection is the QP's solution
    np.testing.assert_allclose(plan.v[0], projected, atol=1e-5)


def test_infeasible_cbf_falls_back_to_slack():
    """Jerking at the barrier: no snap in the box meets psi_4 >= 0, so the soft QP takes the least slack."""
    spheres = Spheres(np.zeros((1, 3)), np.array([1.42]))
    _, pr = paper_problem(spheres)
    qp = CbfQp(pr)
    z0 = state([1.8, 0.0, 0.0], j=[-30.0, 0.0, 0.0])  # 4a H''' = 8a d.j = -910 outweighs 2 |d| 40 = 144
    plan = qp.solve(z0, goal_state([-4, 0, 0], 0.0), np.array([-4.0, 0, 0]))
    assert plan.ok and plan.used_slack and plan.status == "solved"
    assert plan.v[0, 0] == pytest.approx(pr.v_max[0], abs=1e-5)  # full snap away from the obstacle
    need = -hocbf(z0, plan.v[0], spheres, qp.pole)[0] / (2 * np.linalg.norm(z0[P]))  # row shortfall, m/s^4
    assert need > 1.0
    assert plan.slack[0, 0] == pytest.approx(need, rel=1e-4)
    feasible = qp.solve(state([1.8, 0.0, 0.0], j=[-5.0, 0.0, 0.0]), goal_state([-4, 0, 0], 0.0), np.array([-4.0, 0, 0]))
    assert feasible.ok and not feasible.used_slack  # hard first: no slack when it is not needed


def test_tie_break_turns_a_head_on_nominal_input():
    _, pr = paper_problem()
    c = pr.spheres.centers[0]
    z0, z_ref = state([7, 7, 0]), goal_state([0, 0, 0], 0.0)
    raw = np.clip(-pr.K @ (z0 - z_ref), pr.v_min, pr.v_max)
    turned = tie_broken_nominal(raw, z0[P], pr.spheres, np.zeros(3), pr.v_min, pr.v_max)
    w = c - z0[P]
    bearing = math.atan2(turned[1], turned[0]) - math.atan2(w[1], w[0])
    assert math.atan2(raw[1], raw[0]) == pytest.approx(math.atan2(w[1], w[0]))  # head-on
    assert bearing == pytest.approx(-cbfqp.TIE_BREAK_ANGLE)  # turned clockwise: the vehicle goes round anticlockwise
    assert np.all(turned[:3] <= pr.v_max[:3]) and np.all(turned[:3] >= pr.v_min[:3])
    assert turned[3] == raw[3] and turned[2] == pytest.approx(raw[2], abs=1e-12)
    off_line = raw.copy()
    off_line[:2] = [-40.0, -30.0]  # 8 degrees off the centre
    assert tie_broken_nominal(off_line, z0[P], pr.spheres, np.zeros(3), pr.v_min, pr.v_max) is off_line


def fly(qp: CbfQp, pr, seconds: float, fine: int = 10, start=(7.0, 7.0, 0.0)):
    """Closed loop on the linear-equivalent model, the input held over each sample: positions at ``fine``
    points per sample (exact ZOH), the plans, and psi_4 at each sample."""
    dt = pr.A[0, 1]
    A_f, B_f = discretize(*linear_equivalent(), dt / fine)
    z, z_ref, goal = state(start), goal_state([0, 0, 0], 0.0), np.zeros(3)
    positions, plans, psi = [z[P]], [], []
    for _ in range(round(seconds / dt)):
        plan = qp.solve(z, z_ref, goal)
        plans.append(plan)
        psi.append(hocbf(z, plan.v[0], pr.spheres, qp.pole))
        for _ in range(fine):
            z = A_f @ z + B_f @ plan.v[0]
            positions.append(z[P])
        np.testing.assert_allclose(z, plan.z[1], atol=1e-9)
    return np.array(positions), plans, np.array(psi)


def test_paper_task_passes_the_obstacle_safely():
    """From (7, 7, 0) at rest to the origin, head-on past the sphere: H >= 0 at and between samples."""
    sc, pr = paper_problem()
    qp = CbfQp(pr)
    positions, plans, psi = fly(qp, pr, sc.duration)
    assert barrier(positions, pr.spheres).min() >= 0.0
    assert psi.min() >= -1e-9
    assert not any(p.used_slack for p in plans) and all(p.ok for p in plans)
    assert max(p.violation for p in plans) <= 1e-9  # the MPC's discrete CBF (eq. 46) holds sample to sample
    errors = np.linalg.norm(positions - np.array(sc.goal.position), axis=1)
    assert errors.min() < 0.1 and errors[-1] < 0.1
    c = pr.spheres.centers[0]
    closest = positions[np.argmin(np.linalg.norm(positions - c, axis=1))]
    assert np.cross(c - np.array(sc.goal.position), closest - c)[2] > 0  # round the obstacle anticlockwise


def test_without_the_tie_break_the_filter_stalls_head_on(monkeypatch):
    """The deadlock the tie-break exists for: braking along the line only, the vehicle stops on the barrier.

    The paper's encounter turned onto the x axis (start 7 sqrt 2 along x, the sphere half-way), so that
    "never left the line" is exact on any CPU: every term that could move y or z is a product with an
    exact zero (the chains' gains are exactly decoupled), whatever the order of floating-point sums.
    """
    monkeypatch.setattr(cbfqp, "TIE_BREAK_ANGLE", 0.0)
    d = 7.0 * math.sqrt(2.0)
    sc, pr = paper_problem(Spheres(np.array([[d / 2, 0.0, 0.0]]), np.array([1.0 + inflation()])))
    positions, _, _ = fly(CbfQp(pr), pr, sc.duration, fine=1, start=(d, 0.0, 0.0))
    assert np.linalg.norm(positions[-1]) > 5.0
    assert barrier(positions[-1], pr.spheres)[0] < 1e-3
    np.testing.assert_array_equal(positions[:, 1:], 0.0)  # never left the line
