"""Real vehicles: identification, allocation and the centre-of-mass, full-inertia model against MuJoCo;
Menagerie-style files flown unedited; invalid vehicle files refused; motor limits measured and planned for."""

import json
import shutil
from pathlib import Path

import casadi as ca
import mujoco
import numpy as np
import pytest
from conftest import BASE_SCENARIO

import vtol_mj
from vtol_mj.cli import main
from vtol_mj.model.dynamics import rigid_body
from vtol_mj.model.envelope import AGILITY, actuator_extremes, agility
from vtol_mj.model.readout import pose_to_state
from vtol_mj.model.safety import Spheres
from vtol_mj.sim.plant import Plant
from vtol_mj.sim.scenario import ScenarioError, from_dict, load_scenario
from vtol_mj.sim.scene import compose
from vtol_mj.sim.vehicles import PRESETS, user_file

ROOT = Path(__file__).resolve().parents[1]
MENAGERIE_STYLE = ROOT / "tests" / "data" / "menagerie_style.xml"
NONE = Spheres(np.zeros((0, 3)), np.zeros(0))
#: The vehicles of these tests: the presets and the Menagerie-style file (CoM offset, rotated axes, drag off here).
SOURCES = {**PRESETS, "menagerie_style": user_file(str(MENAGERIE_STYLE), None, "")}


@pytest.fixture(scope="module", params=sorted(SOURCES))
def plant(request):
    """Each vehicle in a scene without drag (the rigid-body model has none)."""
    return Plant(compose(SOURCES[request.param], NONE, timestep=0.002, density=0.0, viscosity=0.0))


def _random_state(plant: Plant, rng: np.random.Generator) -> None:
    """A random pose and velocity of the free joint, and controls inside the ranges."""
    v = plant.vehicle
    q = rng.normal(size=4)
    plant.pose()[:] = [*rng.uniform(-3, 3, 3), *(q / np.linalg.norm(q))]
    plant.qvel()[:] = rng.normal(0.0, 1.5, 6)
    lo, hi = v.ranges.T
    plant.actuate(v.hover_ctrl + 0.2 * (np.minimum(hi, 1e3) - v.hover_ctrl) * rng.uniform(-1, 1, v.n_actuators))


def _rotation(quaternion: np.ndarray) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quaternion)
    return R.reshape(3, 3)


def test_allocation_is_exact_against_mujocos_applied_wrench(plant):
    """At random poses: MuJoCo's generalized actuator force on the free joint (world force, body torque about
    the body origin), moved to the centre of mass in body axes, is ``B ctrl`` to 1e-9 with no lateral force."""
    rng = np.random.default_rng(3)
    v, m, d = plant.vehicle, plant.m, plant.d
    va = m.jnt_dofadr[plant.free_joint]
    c = np.asarray(v.com)
    for _ in range(20):
        _random_state(plant, rng)
        mujoco.mj_forward(m, d)
        R = _rotation(plant.pose()[3:])
        force_body = R.T @ d.qfrc_actuator[va : va + 3]
        torque_com = d.qfrc_actuator[va + 3 : va + 6] - np.cross(c, force_body)
        expected = v.wrench(d.ctrl)
        scale = np.abs(expected).max()
        np.testing.assert_allclose(force_body[:2], 0.0, atol=1e-9 * scale)
        np.testing.assert_allclose([force_body[2], *torque_com], expected, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(v.wrench(v.to_ctrl(expected)), expected, atol=1e-9 * scale)  # B B^+ = 1


def test_centre_of_mass_readout_is_mujocos(plant):
    """``x``'s position and velocity are MuJoCo's subtree centre of mass and its linear velocity."""
    rng = np.random.default_rng(4)
    m, d = plant.m, plant.d
    root = plant.scene.vehicle_body
    for _ in range(10):
        _random_state(plant, rng)
        mujoco.mj_forward(m, d)
        mujoco.mj_subtreeVel(m, d)
        x = pose_to_state(plant.pose(), plant.qvel(), plant.vehicle.com)
        np.testing.assert_allclose(x[:3], d.subtree_com[root], atol=1e-12)
        np.testing.assert_allclose(x[6:9], d.subtree_linvel[root], atol=1e-12)


def test_rigid_body_model_is_mujocos_qacc(plant):
    """The controller's model (centre of mass, full inertia tensor, allocation) gives MuJoCo's accelerations:
    ``omega_dot`` is the free joint's angular ``qacc``; the centre of mass accelerates at
    ``a_o + R (omega_dot x c + omega x (omega x c))`` with ``a_o`` its linear ``qacc``. To 1e-9."""
    rng = np.random.default_rng(5)
    v, m, d = plant.vehicle, plant.m, plant.d
    model = rigid_body(v)
    f = ca.Function("f", [model.x, model.u], [model.rhs()])
    va, c = m.jnt_dofadr[plant.free_joint], np.asarray(v.com)
    for _ in range(20):
        _random_state(plant, rng)
        mujoco.mj_forward(m, d)
        x = pose_to_state(plant.pose(), plant.qvel(), c)
        x_dot = np.asarray(f(x, v.wrench(d.ctrl))).ravel()
        a_o, omega_dot = d.qacc[va : va + 3], d.qacc[va + 3 : va + 6]
        omega = plant.qvel()[3:]
        a_com = a_o + _rotation(plant.pose()[3:]) @ (np.cross(omega_dot, c) + np.cross(omega, np.cross(omega, c)))
        np.testing.assert_allclose(x_dot[9:12], omega_dot, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(x_dot[6:9], a_com, rtol=1e-9, atol=1e-9)


def test_reset_puts_the_centre_of_mass_at_the_start():
    plant = Plant(compose(PRESETS["x4"], NONE, timestep=0.002))
    plant.reset(np.array([1.0, -2.0, 3.0]), 0.7, plant.vehicle.hover_ctrl)
    np.testing.assert_allclose(plant.state()[:3], [1.0, -2.0, 3.0], atol=1e-12)
    assert plant.state()[5] == pytest.approx(0.7)


def test_derived_bounds_keep_every_rotor_inside_its_range():
    """x4 (thrust-to-weight 2.1): the harness's agility is scaled down until the worst actuator over the
    nominal envelope just reaches its limit; the paper's vehicle keeps the agility unscaled."""
    x4 = compose(PRESETS["x4"], NONE, timestep=0.002).vehicle
    b = agility(x4)
    assert 0.5 < b.scale < 1.0
    ext = actuator_extremes(x4, b.acc_max, b.snap_max, b.yaw_acc_max)
    lo, hi = x4.ranges.T
    assert np.all(ext[:, 0] >= lo) and np.all(ext[:, 1] <= hi)
    assert np.max(ext[:, 1] - hi) == pytest.approx(0.0, abs=1e-9)  # tight: one rotor at its limit
    paper = compose(PRESETS["paper"], NONE, timestep=0.002).vehicle
    assert agility(paper) == agility(paper, *AGILITY) and agility(paper).scale == 1.0
    assert agility(x4, acc_max=(2.0, 2.0, 2.0)).acc_max == (2.0, 2.0, 2.0)  # given bounds are kept


@pytest.fixture(scope="module")
def rotors():
    return vtol_mj.run(load_scenario(ROOT / "scenarios" / "paper-rotors.toml"))


def test_the_paper_task_on_rotors_reaches_inside_the_motor_limits(rotors):
    """scenarios/paper-rotors.toml: reached without contact; no rotor saturated, every command below its
    limit (the derived bounds at work); the model's one-step prediction error at the presets' level."""
    s = rotors.summary
    assert s.outcome == "reached" and s.contacts == 0 and s.min_geometric_clearance > 0.1
    assert s.saturated_steps == 0 and set(s.actuator_saturated_steps.values()) == {0}
    assert 0.2 < max(s.max_actuator_fraction.values()) < 1.0
    assert s.max_prediction_error < 1e-4
    assert s.mpc_bounds["derived_scale"] < 1.0


def test_drag_is_measured_as_model_mismatch(rotors):
    """scenarios/paper-rotors-drag.toml: MuJoCo's air drag, unknown to the controller, completes the task
    and shows as a larger one-step prediction error (measured 5.9e-3 against 1.2e-5 without)."""
    drag = vtol_mj.run(load_scenario(ROOT / "scenarios" / "paper-rotors-drag.toml")).summary
    assert drag.outcome == "reached" and drag.contacts == 0
    assert drag.physics_settings["density"] == 1.225
    assert drag.max_prediction_error > 30 * rotors.summary.max_prediction_error


def test_a_menagerie_style_file_flies_unedited(tmp_path):
    """The file, copied beside a scenario that names it: its per-rotor motors, CoM offset, rotated axes and
    fluid drag fly the paper's task; the summary names the timestep it replaced and keeps its air."""
    shutil.copy(MENAGERIE_STYLE, tmp_path / "quad.xml")
    sc = from_dict({**BASE_SCENARIO, "duration": 20.0, "vehicle": {"mjcf": "quad.xml"}}, source_dir=str(tmp_path))
    s = vtol_mj.run(sc).summary
    assert s.outcome == "reached" and s.contacts == 0 and s.vehicle == "quad.xml"
    assert s.physics_settings["replaced_from_vehicle_file"] == {"timestep": "0.01"}
    assert s.physics_settings["density"] == 1.225 and s.physics_settings["viscosity"] == 1.8e-5
    assert s.saturated_steps == 0


def _variant(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


BAD_FILES = {
    "missing.xml": (None, "no such file"),
    "nofree.xml": (lambda s: s.replace("<freejoint/>", ""), "no free joint"),
    # Menagerie's skydio_x2 before its fix (mujoco_menagerie#219): rotors on one side spin alike.
    "rank3.xml": (
        lambda s: s.replace('site="thrust3" gear="0 0 1 0 0 -.02"', 'site="thrust3" gear="0 0 1 0 0 .02"').replace(
            'site="thrust4" gear="0 0 1 0 0 .02"', 'site="thrust4" gear="0 0 1 0 0 -.02"'
        ),
        "span only 3 of thrust and three torques",
    ),
    "mesh.xml": (
        lambda s: s.replace("<worldbody>", '<asset><mesh name="hull" file="hull.obj"/></asset><worldbody>').replace(
            '<site name="imu" pos="0 0 .02"/>', '<site name="imu" pos="0 0 .02"/><geom type="mesh" mesh="hull"/>'
        ),
        "hull.obj",
    ),
    "three.xml": (
        lambda s: s.replace('<motor class="quad" name="thrust4" site="thrust4" gear="0 0 1 0 0 .02"/>', ""),
        "3 actuators",
    ),  # fmt: skip
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_invalid_vehicle_files_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, name):
    edit, reason = BAD_FILES[name]
    if edit is not None:
        _variant(tmp_path, name, edit(MENAGERIE_STYLE.read_text()))
    scenario = dict(BASE_SCENARIO, vehicle={"mjcf": name})
    (tmp_path / "s.toml").write_text(_toml(scenario))
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "s.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and name in err and reason in err and "Traceback" not in err
    assert not out.exists()


def _toml(d: dict) -> str:
    """A scenario dict as TOML (the few shapes BASE_SCENARIO has)."""
    lines = [f"name = {json.dumps(d['name'])}", f"duration = {d['duration']}"]
    for key in ("vehicle", "start", "goal"):
        lines.append(f"[{key}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in d[key].items()]
    for ob in d["obstacles"]:
        lines.append("[[obstacles]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in ob.items()]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    "vehicle, message", [({"preset": "x4", "mjcf": "a.xml"}, "not both"), ({"body": "b"}, "vehicle.mjcf")]
)
def test_vehicle_section_is_one_source(vehicle, message):
    with pytest.raises(ScenarioError, match=message):
        from_dict({**BASE_SCENARIO, "vehicle": vehicle})


def _hexacopter(path: Path) -> Path:
    """Six rotor motors at 60 degrees (alternating spin), 1.2 kg from a hull and six motors."""
    rotors = [(0.25 * np.cos(a), 0.25 * np.sin(a)) for a in np.arange(6) * np.pi / 3]
    geoms = "".join(f'<geom type="cylinder" size=".1 .005" pos="{x:.6f} {y:.6f} .02" mass=".1"/>' for x, y in rotors)
    sites = "".join(f'<site name="r{i}" pos="{x:.6f} {y:.6f} .02"/>' for i, (x, y) in enumerate(rotors))
    motors = "".join(
        f'<motor name="r{i}" site="r{i}" ctrlrange="0 6" gear="0 0 1 0 0 {0.02 * (-1) ** i}"/>' for i in range(6)
    )
    path.write_text(
        f'<mujoco><worldbody><body name="hex"><freejoint/><geom type="box" size=".1 .1 .04" mass=".6"/>'
        f"{geoms}{sites}</body></worldbody><actuator>{motors}</actuator></mujoco>"
    )
    return path


def test_six_rotors_go_through_the_pseudo_inverse(tmp_path):
    """N > 4 actuators: B is 4 x 6, B B^+ = 1, and the hexacopter flies 1.1 m to a goal in physics."""
    path = _hexacopter(tmp_path / "hex.xml")
    v = compose(user_file(str(path), None, ""), NONE, timestep=0.002).vehicle
    assert v.B.shape == (4, 6)
    np.testing.assert_allclose(v.B @ v.B_pinv, np.eye(4), atol=1e-12)
    sc = from_dict(
        {**BASE_SCENARIO, "duration": 6.0, "vehicle": {"mjcf": "hex.xml"}, "goal": {"position": [6, 7, 0.5]}},
        source_dir=str(tmp_path),
    )
    s = vtol_mj.run(sc).summary
    assert s.outcome == "reached" and s.saturated_steps == 0 and s.max_prediction_error < 1e-4
    assert len(s.max_actuator_fraction) == 6


def test_settings_a_vehicle_file_shares_with_the_harness_are_not_called_replaced(tmp_path):
    """The probe: a file with integrator="RK4" was told "the vehicle file's integrator RK4 replaced". What the file
    sets to the harness's own value (its timestep, RK4, its gravity) is not named; what differs is."""
    text = MENAGERIE_STYLE.read_text()
    same = text.replace('<option timestep="0.01"', '<option timestep="0.002" integrator="RK4" gravity="0 0 -9.81"')
    (tmp_path / "same.xml").write_text(same)
    assert (
        compose(user_file("same.xml", None, str(tmp_path)), NONE, timestep=0.002).physics_settings[
            "replaced_from_vehicle_file"
        ]
        == {}
    )
    (tmp_path / "other.xml").write_text(same.replace('integrator="RK4"', 'integrator="Euler"'))
    settings = compose(user_file("other.xml", None, str(tmp_path)), NONE, timestep=0.002).physics_settings
    assert settings["replaced_from_vehicle_file"] == {"integrator": "Euler"}
