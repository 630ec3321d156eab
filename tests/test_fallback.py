"""The fallback chain: rejected plans are replaced by the shifted plan, the LQR law or hover, each
checked from the measured state; in the closed loop a failing solver never ends a run."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from test_mpc import problem

import vtol_mj
from vtol_mj.control import registry
from vtol_mj.control.fallback import FallbackChain, at_rest, brake_gain, braked, rollout
from vtol_mj.control.rti import RtiMpc
from vtol_mj.io.reader import read_log
from vtol_mj.io.writer import McapRecorder
from vtol_mj.model.problem import meets_constraints
from vtol_mj.model.safety import constraint_margin
from vtol_mj.model.state import Z_OUTPUT, Z_POSITION, goal_state
from vtol_mj.sim.trace import FALLBACK_KINDS as KINDS

P = list(Z_POSITION)
START, ORIGIN = goal_state([7, 7, 0], 0.0), goal_state([0, 0, 0], 0.0)
PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"


class Failing:
    """A backend that solves with OSQP until ``fail_from`` solves have been made, then fails."""

    def __init__(self, pr, fail_from: int, slack: float = 0.0):
        self.inner, self.fail_from, self.slack, self.calls = RtiMpc(pr), fail_from, slack, 0
        self.problem, self.N = pr, self.inner.N

    def warm_start(self, plan):
        self.inner.warm_start(plan)

    def solve(self, z0, z_ref, goal):
        plan = self.inner.solve(z0, z_ref, goal)
        self.calls += 1
        if self.calls <= self.fail_from:
            return plan
        if self.slack:  # solved, but only with this much slack
            return dataclasses.replace(plan, slack=np.full_like(plan.slack, self.slack))
        return dataclasses.replace(plan, ok=False, v=np.full_like(plan.v, np.nan), status="failed (test)")


def test_rollout_applies_the_head_then_the_terminal_law():
    pr = problem()
    head = np.ones((3, 4))
    z, v = rollout(pr, START, head, ORIGIN, pr.horizon)
    np.testing.assert_array_equal(v[:3], head)
    np.testing.assert_allclose(v[3], np.clip(-pr.K @ (z[3] - ORIGIN), pr.v_min, pr.v_max))
    for k in range(pr.horizon):
        np.testing.assert_allclose(z[k + 1], pr.A @ z[k] + pr.B @ v[k], atol=1e-12)


def test_a_failed_solve_flies_the_shifted_plan_from_the_measured_state():
    pr = problem()
    chain = FallbackChain(Failing(pr, fail_from=1))
    first = chain.solve(START, ORIGIN, ORIGIN[P])
    assert first.fallback == ""
    z1 = first.z[1] + 1e-3  # the plant is a little off the prediction
    plan = chain.solve(z1, ORIGIN, ORIGIN[P])
    assert plan.fallback == "shifted" and not plan.ok and plan.status == "failed (test)"
    np.testing.assert_array_equal(plan.v[: pr.horizon - 1], first.v[1:])
    np.testing.assert_array_equal(plan.z[0], z1)
    assert meets_constraints(pr, plan.z, constraint_margin(plan.z[:, P], pr.spheres, "ed", pr.gamma))
    # The shifted plan ages: two samples on it applies the plan's third input.
    np.testing.assert_array_equal(chain.solve(plan.z[1], ORIGIN, ORIGIN[P]).v[0], first.v[2])


def test_lqr_when_no_plan_is_left_and_its_path_is_clear():
    """Beside the obstacle with the goal in the open, the LQR law's path is safe: it is flown."""
    pr = problem()
    z0 = goal_state([3.5, 6.0, 0.0], 0.0)  # 2.5 m from the centre, the goal at (0, 7): clear
    goal = goal_state([0.0, 7.0, 0.0], 0.0)
    plan = FallbackChain(Failing(pr, fail_from=0)).solve(z0, goal, goal[P])
    assert plan.fallback == "lqr"
    np.testing.assert_allclose(plan.v[0], np.clip(-pr.K @ (z0 - goal), pr.v_min, pr.v_max))


def test_hover_when_the_lqr_path_is_not_safe():
    """Flying at the obstacle with the goal behind it: the LQR law's straight path is unsafe, so
    the chain brakes to rest where it is (the last resort, flown unchecked)."""
    pr = problem()
    z0 = goal_state([5.0, 5.0, 0.0], 0.0)
    z0[[1, 5]] = -2.0  # 2.8 m/s towards the obstacle (its surface 1.4 m ahead) and the goal beyond
    lqr_z, _ = rollout(pr, z0, (), ORIGIN, pr.horizon)
    assert not meets_constraints(pr, lqr_z, constraint_margin(lqr_z[:, P], pr.spheres, "ed", pr.gamma))
    plan = FallbackChain(Failing(pr, fail_from=0)).solve(z0, ORIGIN, ORIGIN[P])
    assert plan.fallback == "hover" and plan.rejected == "failed solve"
    target = at_rest(z0)
    np.testing.assert_array_equal(target[list(Z_OUTPUT)], z0[list(Z_OUTPUT)])
    gain, _ = brake_gain(pr)
    np.testing.assert_allclose(plan.v[0], np.clip(-gain @ (z0 - target), pr.v_min, pr.v_max))
    speed = np.linalg.norm(plan.z[:, [1, 5, 9]], axis=1)
    assert np.all(np.diff(speed) < 0)  # braking all the way


def test_the_brake_stops_where_it_can_without_flying_back():
    """The braking law takes velocity, acceleration and jerk to zero with the position free: from 3.5 m/s
    the vehicle comes to rest ahead, moving forward all the way (the terminal gain towards the rest state
    where the braking began overshoots by metres at that speed and flies back)."""
    pr = problem()
    z0 = goal_state([5.0, 5.0, 0.0], 0.3)
    z0[[1, 5]] = -2.5
    gain, samples = brake_gain(pr)
    z, _ = braked(pr, z0, gain, samples)
    velocity = z[:, [1, 5, 9]]
    assert np.linalg.norm(velocity[-1]) < 0.02 * np.linalg.norm(velocity[0])
    assert velocity[:, :2].max() < 0.02 * 2.5  # does not turn back (1.6 % of the speed, 3 cm, measured)
    assert z[-1, 12] == pytest.approx(0.3, abs=1e-6) and np.all(np.abs(z[:, 2:4]) <= pr.z_hi[2])  # yaw held
    lqr, _ = rollout(pr, z0, (), at_rest(z0), samples)
    assert np.any(lqr[:, [1, 5]] > 0.5)  # the old hover law: back towards where it began


def test_too_much_slack_is_rejected():
    pr = problem()
    chain = FallbackChain(Failing(pr, fail_from=1, slack=0.3), max_slack=0.2)
    chain.solve(START, ORIGIN, ORIGIN[P])
    assert chain.solve(START, ORIGIN, ORIGIN[P]).fallback != ""
    lenient = FallbackChain(Failing(pr, fail_from=1, slack=0.3), max_slack=0.5)
    lenient.solve(START, ORIGIN, ORIGIN[P])
    assert lenient.solve(START, ORIGIN, ORIGIN[P]).fallback == ""


class Flaky(Failing):
    """Fails every third solve (the closed loop's backend, built from the problem alone)."""

    def __init__(self, pr, fast_path=None):
        super().__init__(pr, fail_from=0)

    def solve(self, z0, z_ref, goal):
        self.calls += 1
        plan = self.inner.solve(z0, z_ref, goal)
        if self.calls % 3:
            return plan
        return dataclasses.replace(plan, ok=False, v=np.full_like(plan.v, np.nan), status="failed (test)")


def test_a_flaky_solver_in_the_closed_loop_is_counted_and_logged(monkeypatch, tmp_path):
    monkeypatch.setitem(registry.BACKENDS, "rti", Flaky)
    result = vtol_mj.run(vtol_mj.load_scenario(PAPER), duration=10.0, recorder=McapRecorder(tmp_path, rrd=False))
    s = result.summary
    assert s.outcome != "aborted", s.reason
    assert s.failed_solves >= s.samples // 3 and s.fallbacks >= s.failed_solves
    assert set(s.fallback_kinds) == set(KINDS) and sum(s.fallback_kinds.values()) == s.fallbacks
    assert s.fallback_kinds["shifted"] > 0 and s.contacts == 0
    log = read_log(tmp_path / "run.mcap")
    np.testing.assert_array_equal(log.trace.fallback, result.trace.fallback)


class Wild(Failing):
    """Converges to an absurd (finite) input: the DFL law's controls overflow."""

    def __init__(self, pr, fast_path=None):
        super().__init__(pr, fail_from=0)

    def solve(self, z0, z_ref, goal):
        plan = self.inner.solve(z0, z_ref, goal)
        return dataclasses.replace(plan, v=np.full_like(plan.v, 1e306))


def test_non_finite_control_aborts_with_a_reason(monkeypatch):
    monkeypatch.setitem(registry.BACKENDS, "rti", Wild)
    s = vtol_mj.run(vtol_mj.load_scenario(PAPER), duration=2.0).summary
    assert s.outcome == "aborted"
    # The step MuJoCo warned about (it zeroes a bad control) is not counted as flown.
    assert s.reason.startswith("non-finite control") and "mjWARN_BADCTRL" in s.reason
    assert s.physics_steps == 0 and s.max_thrust is None


class Unchecked(Failing):
    """Solves, then reports failure with its (finite) plan, as the checked path does for a plan that
    misses the exact CBF decay."""

    def solve(self, z0, z_ref, goal):
        self.last = plan = self.inner.solve(z0, z_ref, goal)
        self.calls += 1
        return plan if self.calls <= self.fail_from else dataclasses.replace(plan, ok=False, status="failed (test)")


def test_a_rejected_plan_whose_path_is_clear_is_flown_as_its_own():
    pr = problem()
    chain = FallbackChain(Unchecked(pr, fail_from=1))
    first = chain.solve(START, ORIGIN, ORIGIN[P])
    plan = chain.solve(first.z[1], ORIGIN, ORIGIN[P])
    assert plan.fallback == "own" and not plan.ok
    np.testing.assert_array_equal(plan.v, chain.mpc.last.v)  # the solver's inputs, rolled out from z0
    np.testing.assert_allclose(plan.z, chain.mpc.last.z, atol=1e-9)
    # It is the plan the next sample's shifted link starts from.
    chain.mpc = Failing(pr, fail_from=0)
    nxt = chain.solve(plan.z[1], ORIGIN, ORIGIN[P])
    assert nxt.fallback == "shifted"
    np.testing.assert_array_equal(nxt.v[: pr.horizon - 1], plan.v[1:])


def test_the_default_slack_limit_keeps_the_hull_out_of_the_obstacle():
    """``controller.max_slack`` defaults to the bounding radius less the hull's, both from MuJoCo's
    geometry: the paper vehicle's hull box (half sizes 0.08, 0.06, 0.035 m about the centre of mass)."""
    from vtol_mj.sim.build import max_slack_for, scene_for

    sc = vtol_mj.load_scenario(PAPER)
    scene = scene_for(sc)
    hull = float(np.linalg.norm([0.08, 0.06, 0.035]))
    assert scene.core_radius == pytest.approx(hull, rel=1e-9)
    assert max_slack_for(sc, scene) == pytest.approx(scene.bounding_radius - hull, rel=1e-12)
    data = sc.model_dump(mode="python")
    data["controller"]["max_slack"] = 0.1
    assert max_slack_for(vtol_mj.sim.scenario.from_dict(data), scene) == 0.1
