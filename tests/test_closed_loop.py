"""The whole cascade against MuJoCo physics."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import BASE_SCENARIO

import vtol_mj
from vtol_mj.sim.scenario import from_dict, with_overrides

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def paper():
    return vtol_mj.load_scenario(ROOT / "scenarios" / "paper.toml")


@pytest.fixture(scope="module")
def cbf(paper):
    return vtol_mj.run(paper)


@pytest.fixture(scope="module")
def ed(paper):
    return vtol_mj.run(paper, safety="ed")


def test_paper_cbf_reaches_the_goal_safely(cbf):
    s = cbf.summary
    assert s.outcome == "reached"
    assert s.contacts == 0
    assert s.min_center_clearance > 0 and s.min_geometric_clearance > 0
    assert s.final_position_error < 0.05
    assert s.time_to_goal is not None and s.time_to_goal < s.simulated_time_s
    assert s.failed_solves == 0 and s.samples == 400 and s.physics_steps == 10000


def test_linear_equivalence_holds_in_physics(cbf):
    """Noise-free, the MPC's one-step prediction of z matches Phi of MuJoCo's next state."""
    assert cbf.summary.max_prediction_error < 1e-3


def test_ed_runs_to_the_end_with_less_clearance(cbf, ed):
    s = ed.summary
    assert s.outcome in ("reached", "collided") and s.reason is None
    assert s.samples == 400
    assert s.min_center_clearance < cbf.summary.min_center_clearance


def test_inflation_keeps_the_airframe_clear(paper, ed):
    """The constrained radius is the obstacle's plus the vehicle's bounding radius. Without it
    (the paper's point mass) the distance constraint lets the rotors strike the sphere."""
    s = ed.summary
    assert s.inflation > 0.3 and s.contacts == 0 and s.min_geometric_clearance > 0
    assert s.min_center_clearance > s.inflation - 0.01  # ED rides the inflated sphere
    data = paper.model_dump()
    data["controller"].update(inflate=False, safety="ed")
    data["duration"] = 8.0
    bare = vtol_mj.run(from_dict(data)).summary
    assert bare.inflation == 0.0
    assert bare.outcome == "collided" and bare.contacts > 0 and bare.min_geometric_clearance < 0
    assert bare.min_center_clearance > 0  # the centre never entered: the airframe did


def test_time_series(cbf):
    n, m = cbf.summary.samples, cbf.summary.physics_steps
    assert cbf.t.shape == (n,) and cbf.z.shape == (n, 14) and cbf.v.shape == (n, 4)
    assert cbf.position.shape == (m, 3) and cbf.quaternion.shape == (m, 4) and cbf.ctrl.shape == (m, 4)
    assert cbf.center_clearance.shape == (n, 1) and cbf.geometric_clearance.shape == (n, 1)
    np.testing.assert_allclose(np.linalg.norm(cbf.quaternion, axis=1), 1.0, atol=1e-9)
    # The physics-rate minimum is never above the control-rate one, and geometric <= centre.
    assert cbf.summary.min_center_clearance <= cbf.center_clearance.min() + 1e-12
    assert np.all(cbf.geometric_clearance <= cbf.center_clearance)
    # The vehicle started at hover thrust m g and the first v keeps it there to first order.
    assert cbf.xbar[0, 9] == pytest.approx(0.7 * 9.81)


@pytest.mark.parametrize("name", ["offset", "multi", "realistic"])
def test_other_scenarios_are_safe(name):
    s = vtol_mj.run(vtol_mj.load_scenario(ROOT / "scenarios" / f"{name}.toml")).summary
    assert s.outcome == "reached", s
    assert s.contacts == 0 and s.min_geometric_clearance > 0


def test_yaw_is_tracked_across_pi():
    sc = from_dict(
        {
            "name": "yaw",
            "duration": 8.0,
            "start": {"position": [0, 0, 0], "yaw": 3.0},
            "goal": {"position": [1, 0, 0.5], "yaw": -3.0},
        }
    )
    r = vtol_mj.run(sc)
    assert r.summary.outcome == "reached"
    assert r.xbar[-1, 5] == pytest.approx(-3.0 + 2 * np.pi, abs=1e-3)  # the short way round


def _drop():
    """Commanding a drop faster than free fall (an acceleration bound above g on z lets the MPC)."""
    return from_dict(
        {
            "name": "drop",
            "duration": 6.0,
            "start": {"position": [0, 0, 0]},
            "goal": {"position": [0, 0, -40]},
            "controller": {
                "snap_max": 2000,
                "q_chain": [100, 1, 0.01, 0.0001],
                "r": [1e-6, 0.1],
                "acc_max": [6, 6, 30],
                "position_min": [-100, -100, -100],
            },
        }
    )


def test_singular_decoupling_aborts_with_a_reason():
    """Commanding a drop faster than free fall drives the thrust to zero: a clear abort.

    (An acceleration bound above g on z lets the MPC command it.)"""
    sc = _drop()
    s = vtol_mj.run(sc).summary
    assert s.outcome == "aborted" and "thrust" in s.reason
    assert s.samples < 120


def test_cli_run_json_matches_summary_file(tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "vtol_mj.cli",
            "run",
            str(ROOT / "scenarios" / "paper.toml"),
            "--duration",
            "3",
            "--gamma",
            "0.2",
            "--out",
            str(tmp_path / "out"),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert r.returncode == 1, r.stderr  # 3 s is too short to reach the goal: completed, not reached
    printed = json.loads(r.stdout)
    assert printed == json.loads((tmp_path / "out" / "summary.json").read_text())
    assert printed["outcome"] == "timeout" and printed["gamma"] == 0.2 and printed["samples"] == 60


def test_example_script_runs():
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scenarios" / "compare_gamma.py"),
            str(ROOT / "scenarios" / "paper.toml"),
            "0.05",
            "0.3",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    rows = [line.split() for line in r.stdout.splitlines()[1:]]
    clearances = [float(row[2].rstrip("m")) for row in rows]
    assert [row[1] for row in rows] == ["reached", "reached"]
    assert clearances[0] > clearances[1]  # smaller gamma: a larger margin


def test_obstacle_straight_above_is_passed():
    """Tie-break for a goal straight above an obstacle on the vertical line."""
    sc = from_dict({**BASE_SCENARIO, "name": "climb", "duration": 12.0, "start": {"position": [0, 0, 0]},
                    "goal": {"position": [0, 0, 6]}, "obstacles": [{"center": [0, 0, 3], "radius": 1.0}]})  # fmt: skip
    s = vtol_mj.run(sc).summary
    assert s.outcome == "reached" and s.contacts == 0 and s.min_geometric_clearance > 0


def test_airframe_inside_an_obstacle_at_the_start_is_refused():
    sc = from_dict(
        {**BASE_SCENARIO, "name": "tight", "duration": 2.0, "obstacles": [{"center": [6, 6, 0], "radius": 1.2}]}
    )
    with pytest.raises(vtol_mj.ScenarioError, match="start.position: the vehicle's collision geometry intersects"):
        vtol_mj.run(sc)


def test_compiled_inner_loop_flies_the_python_loop_exactly():
    """The C inner loop (DFL law + thrust integrator + mj_step + records) and the Python one
    give the same trajectory: same law, same libm, no FMA contraction (``-ffp-contract=off``)."""
    sc = with_overrides(vtol_mj.load_scenario(ROOT / "scenarios" / "paper.toml"), duration=2.0)
    fast, slow = vtol_mj.run(sc), vtol_mj.run(sc, compiled=False)
    for name in ("pose", "ctrl", "t_physics", "xbar", "contacts"):
        np.testing.assert_allclose(
            getattr(fast.trace, name), getattr(slow.trace, name), rtol=0, atol=1e-9, err_msg=name
        )
    assert fast.summary.min_center_clearance == pytest.approx(slow.summary.min_center_clearance, abs=1e-9)


def test_both_loops_stop_at_the_same_singular_step():
    """The compiled and the Python loop stop at the same physics step, with the same reason."""
    sc = _drop()
    fast, slow = (vtol_mj.run(sc, compiled=c).summary for c in (True, False))
    assert fast.outcome == slow.outcome == "aborted" and "thrust" in fast.reason
    assert fast.reason == slow.reason and fast.physics_steps == slow.physics_steps > 0
