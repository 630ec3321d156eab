"""Nmpc: the NMPC-DCBF baseline on the 12-state rigid-body model (no MuJoCo: the loop runs on the model)."""

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from vtol_mj.control.nmpc import Nmpc
from vtol_mj.control.solvers import IPOPT_SOLVED as SUCCESS
from vtol_mj.model.dynamics import rigid_body
from vtol_mj.model.safety import Spheres, barrier, constraint_margin
from vtol_mj.model.vehicle import GRAVITY
from vtol_mj.sim.build import problem_for, vehicle_for_preset
from vtol_mj.sim.scenario import load_scenario, with_overrides

SCENARIO = load_scenario(Path(__file__).parents[1] / "scenarios" / "paper.toml")
PAPER = vehicle_for_preset("paper")
START = np.array([7.0, 7.0, 0.0])
GOAL = np.zeros(3)


def paper_problem(horizon: int | None = None, safety: str | None = None):
    """The MpcProblem of scenarios/paper.toml, as a run builds it."""
    return problem_for(with_overrides(SCENARIO, horizon=horizon, safety=safety))


def hover(position) -> np.ndarray:
    x = np.zeros(12)
    x[:3] = position
    return x


def test_rk4_step_matches_accurate_integration(vehicle):
    """One shooting step against DOP853 at 1e-13 from a tilted, spinning, moving state.

    Classical RK4 has a local error C h^5 per step: at delta = 0.05 s it is 1.0e-6 (paper) and
    2.1e-5 (realistic, whose small inertia gives large angular accelerations), measured; asserted
    5e-5. Two sub-steps cut it by 2^4 (fourth order; measured 16.0): asserted between 12 and 20.
    """
    pr = dataclasses.replace(paper_problem(horizon=2), spheres=Spheres(np.zeros((0, 3)), np.zeros(0)))
    x = np.array([1.0, -2.0, 0.5, 0.3, -0.2, 0.7, 1.0, -0.5, 0.3, 0.5, -0.4, 0.3])
    lo, hi = vehicle.ranges.T
    u = (lo + hi) / 2 + 0.3 * (hi - lo) * np.array([0.2, 0.3, -0.2, 0.1])
    model = rigid_body(vehicle)
    f = ca.Function("f", [model.x, model.u], [model.rhs()])
    delta = SCENARIO.controller.dt
    ref = solve_ivp(
        lambda t, y: np.asarray(f(y, vehicle.wrench(u))).ravel(),
        (0.0, delta),
        x,
        method="DOP853",
        rtol=1e-13,
        atol=1e-13,
    ).y[:, -1]
    assert np.abs(ref - x).max() > 0.5  # a non-trivial step
    err = [
        np.abs(np.asarray(Nmpc(vehicle, pr, vehicle.ranges, rk4_steps=s).step(x, u)).ravel() - ref).max()
        for s in (1, 2)
    ]
    assert err[0] < 5e-5
    assert 12.0 < err[0] / err[1] < 20.0


@pytest.mark.parametrize("safety", ["cbf", "ed"])
def test_first_solve_from_hover(safety):
    """From hover at (7, 7, 0) towards the origin past the inflated sphere: a feasible plan that heads for the goal."""
    pr = paper_problem(safety=safety)
    N = pr.horizon
    mpc = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="ipopt")
    assert mpc.delta == SCENARIO.controller.dt
    x0 = hover(START)
    plan = mpc.solve(x0, GOAL, 0.0)
    assert plan.ok and not plan.used_slack and plan.status in SUCCESS and mpc.previous is plan
    assert plan.x.shape == (N + 1, 12) and plan.v.shape == (N, 4)
    assert plan.slack.shape == plan.margin.shape == (N, 1) and np.all(plan.slack == 0.0)
    np.testing.assert_array_equal(plan.x[0], x0)
    np.testing.assert_allclose(plan.x, mpc.rollout(x0, plan.v), atol=1e-12)
    np.testing.assert_allclose(plan.margin, constraint_margin(plan.x[:, :3], pr.spheres, safety, pr.gamma))
    assert plan.margin.min() >= -1e-6 and plan.violation <= 1e-6
    lo, hi = PAPER.ranges.T
    assert np.all((lo <= plan.v) & (plan.v <= hi))
    assert np.all(np.abs(plan.x[:, 3:5]) <= 1.2 + 1e-6)
    assert (plan.x[1, :3] - START) @ (GOAL - START) > 0  # the first step already heads for the goal
    assert np.linalg.norm(plan.x[-1, :3] - GOAL) < np.linalg.norm(START - GOAL) - 0.1


@pytest.mark.parametrize("horizon", [20, 10])
def test_closed_loop_on_the_model(horizon):
    """60 samples (3 s): u[0] applied through the model's RK4, re-solved each sample.

    The realized path keeps the CBF condition to 1e-6 at every sample (IPOPT's tolerance), no
    solve needs slack, and the vehicle gets closer to the goal (measured: 9.9 m to 1.7 m at
    N = 20, 2.3 m at N = 10).
    """
    pr = paper_problem(horizon=horizon)
    mpc = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="ipopt")
    x = hover(START)
    path = [x[:3]]
    for _ in range(60):
        plan = mpc.solve(x, GOAL, 0.0)
        assert plan.ok and not plan.used_slack
        assert plan.margin.min() >= -1e-6
        x = np.asarray(mpc.step(x, plan.v[0])).ravel()
        np.testing.assert_allclose(x, plan.x[1], atol=1e-12)
        path.append(x[:3])
    path = np.array(path)
    assert constraint_margin(path, pr.spheres, "cbf", pr.gamma).min() >= -1e-6
    assert barrier(path, pr.spheres).min() >= 0.0
    assert np.linalg.norm(path[-1] - GOAL) < np.linalg.norm(START - GOAL) - 5.0


def test_unsafe_start_falls_back_to_slack():
    """Moving at 5 m/s straight at the inflated sphere, 2 m from its centre: the hard problem is infeasible.

    In one sample, any input moves p_1 at most ``rho = (u1_max / m) delta^2 / 2`` from the
    free-fall point ``p_0 + v_0 delta - g e3 delta^2 / 2``, so ``H(p_1) <= (|free - c| + rho)^2 - r^2``,
    which is below ``(1 - gamma) H(p_0)``: the first CBF row cannot hold for any input.
    """
    pr = paper_problem()
    mpc = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="ipopt")
    x0 = hover(pr.spheres.centers[0] + [2.0, 0.0, 0.0])
    x0[6] = -5.0
    delta, r, c = mpc.delta, pr.spheres.radii[0], pr.spheres.centers[0]
    free = x0[:3] + x0[6:9] * delta - np.array([0.0, 0.0, GRAVITY]) * delta**2 / 2
    rho = PAPER.ranges[0, 1] / PAPER.mass * delta**2 / 2
    assert (np.linalg.norm(free - c) + rho) ** 2 - r**2 < (1 - pr.gamma) * barrier(x0[:3], pr.spheres)[0]
    plan = mpc.solve(x0, GOAL, 0.0)
    assert plan.ok and plan.used_slack and plan.status in SUCCESS
    assert plan.slack.max() > 0.0 and plan.violation > 0.0 and plan.margin[0, 0] < 0.0
    # The softened rows hold: margin / (2 r) + s >= 0.
    assert np.min(plan.margin / (2 * r) + plan.slack) >= -1e-6
    lo, hi = PAPER.ranges.T
    assert np.all((lo <= plan.v) & (plan.v <= hi))
