"""Plant-side disturbances and mismatch: wind, gusts, mass and inertia error, motor lag."""

from pathlib import Path

import numpy as np
import pytest

import vtol_mj
from vtol_mj.sim.build import scene_for, vehicle_for_preset
from vtol_mj.sim.scenario import ScenarioError, from_dict, load_scenario

ROOT = Path(__file__).resolve().parent.parent
PAPER = load_scenario(ROOT / "scenarios" / "paper.toml")


def _with(duration=4.0, noise=None, **disturbance):
    data = PAPER.model_dump(mode="json")
    data["duration"], data["disturbance"] = duration, disturbance
    if noise is not None:
        data["noise"] = noise
    return from_dict(data)


def test_mass_error_leaves_the_steady_state_offset_dfl_predicts():
    """A heavier plant than the model: hover needs m_true g, which the DFL reads as an upward
    acceleration (zeta / m - g > 0), and the MPC (no integral action) settles below the goal."""
    heavy = vtol_mj.run(_with(duration=20.0, mass_error_percent=20))
    light = vtol_mj.run(_with(duration=20.0, mass_error_percent=-20))
    assert heavy.trace.position[-1, 2] < -1.0 < 1.0 < light.trace.position[-1, 2]
    m_nom = vehicle_for_preset("paper").mass
    assert heavy.trace.xbar[-1, 9] == pytest.approx(1.2 * m_nom * 9.81, rel=1e-3)  # thrust holds the true weight
    assert heavy.summary.contacts == 0


def test_motor_lag_is_an_mjcf_filter_that_starts_at_hover():
    sc = _with(motor_tau=0.03)
    scene = scene_for(sc)
    assert np.all(scene.model.actuator_dyntype == 2)  # mjDYN_FILTER
    np.testing.assert_allclose(scene.model.actuator_dynprm[:, 0], 0.03)
    lagged, ideal = vtol_mj.run(sc), vtol_mj.run(_with())
    assert lagged.summary.outcome != "aborted"
    assert lagged.summary.max_prediction_error > 100 * ideal.summary.max_prediction_error
    assert abs(lagged.trace.position[0, 2]) < 1e-5  # no drop at the start: act = ctrl at reset


def test_wind_pushes_the_vehicle_and_gusts_are_seeded():
    calm, windy = vtol_mj.run(_with(duration=10.0)), vtol_mj.run(_with(duration=10.0, wind_force=[0, 0.5, 0]))
    assert windy.trace.position[-1, 1] - calm.trace.position[-1, 1] > 0.2  # blown along +y, not corrected
    a, b, c = (
        vtol_mj.run(_with(duration=2.0, gust_amplitude=0.5, noise={"variance": 0.0, "seed": s})) for s in (1, 1, 2)
    )
    np.testing.assert_array_equal(a.trace.pose, b.trace.pose)
    assert np.abs(a.trace.pose - c.trace.pose).max() > 1e-4


def test_compiled_and_python_loops_agree_under_disturbances():
    sc = _with(duration=1.0, motor_tau=0.02, wind_force=[0.3, 0, 0], mass_error_percent=10)
    fast, slow = vtol_mj.run(sc), vtol_mj.run(sc, compiled=False)
    np.testing.assert_allclose(fast.trace.pose, slow.trace.pose, rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    "field, value",
    [
        ("motor_tau", -0.1),
        ("mass_error_percent", -95),
        ("gust_period", 0),
        ("wind_force", [0, 1]),
        ("inertia_error_percent", float("inf")),
    ],
)
def test_bad_disturbances_are_named(field, value):
    with pytest.raises(ScenarioError, match=f"disturbance.{field}"):
        _with(**{field: value})


def test_noise_per_signal_group():
    """Group variances replace ``variance`` per group; all groups equal to it is the same run."""
    sc = _with(duration=1.0, noise={"variance": 0.05, "seed": 4})
    same = _with(
        duration=1.0,
        noise={"variance": 0.0, "position": 0.05, "attitude": 0.05, "velocity": 0.05, "rates": 0.05, "seed": 4},
    )
    np.testing.assert_array_equal(sc.noise.variances(), same.noise.variances())
    np.testing.assert_array_equal(vtol_mj.run(sc).trace.pose, vtol_mj.run(same).trace.pose)
    pos_only = _with(duration=1.0, noise={"position": 0.01, "seed": 4})
    np.testing.assert_array_equal(pos_only.noise.variances(), [0.01] * 3 + [0.0] * 9)
    r = vtol_mj.run(pos_only)
    # z read by the MPC: noisy positions, exact (DFL-derived) velocities from the noise-free attitude/rates
    assert np.abs(r.trace.z[:, 0] - r.trace.xbar[:, 0]).max() > 1e-3
    np.testing.assert_allclose(r.trace.z[:, 1], r.trace.xbar[:, 6], atol=1e-12)
    assert r.summary.noise_variances == [0.01] * 3 + [0.0] * 9
    with pytest.raises(ScenarioError, match="noise.rates"):
        _with(noise={"rates": -1.0})


def test_sensing_delay_reads_the_state_of_k_steps_ago():
    from vtol_mj.sim.runner import _state_at

    tr = vtol_mj.run(_with(duration=0.5)).trace
    velocity = np.arange(6.0 * len(tr.pose)).reshape(-1, 6)
    com = (0.0, 0.0, 0.0)  # the paper's vehicle: centre of mass at the body origin
    x = _state_at(10, tr, velocity, com)  # after 10 steps: pose[9], qvel[9]
    np.testing.assert_array_equal(x[:3], tr.pose[9, :3])
    np.testing.assert_array_equal(x[6:], velocity[9])
    start = _state_at(0, tr, velocity, com)
    np.testing.assert_array_equal(start[:3], tr.start_pose[:3])
    np.testing.assert_array_equal(start[6:], 0)
    late = vtol_mj.run(_with(duration=6.0, sensing_delay_steps=25))  # one MPC sample late
    prompt = vtol_mj.run(_with(duration=6.0))
    assert late.summary.outcome != "aborted"
    assert late.summary.max_prediction_error > 100 * prompt.summary.max_prediction_error
    sc = _with(duration=1.0, sensing_delay_steps=7)
    np.testing.assert_allclose(
        vtol_mj.run(sc).trace.pose, vtol_mj.run(sc, compiled=False).trace.pose, rtol=0, atol=1e-9
    )
