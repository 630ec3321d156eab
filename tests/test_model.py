"""The MJCF models, the presets identified from them, and the scene composer."""

import mujoco
import numpy as np
import pytest

from vtol_mj.model.safety import Spheres
from vtol_mj.sim.build import vehicle_for_preset
from vtol_mj.sim.plant import Plant
from vtol_mj.sim.scene import compose
from vtol_mj.sim.vehicles import MODELS, PRESETS

ONE_OBSTACLE = Spheres(np.array([[3.0, 0.0, 0.0]]), np.array([1.0]))
PAPER_FILE = PRESETS["paper"]


def test_the_paper_preset_is_the_papers_vehicle():
    """Identified from models/quadrotor.xml: m = 0.7 kg, J = 1.241 I kg m^2 and arm length d = 0.3 m as
    printed (Sec. V), the wrench set at the centre of mass: B = diag(1, d, d, d); the hover keyframe holds m g."""
    v = vehicle_for_preset("paper")
    assert v.mass == pytest.approx(0.7, abs=1e-12)
    np.testing.assert_allclose(v.J, 1.241 * np.eye(3), atol=1e-12)
    np.testing.assert_allclose(v.B, np.diag([1.0, 0.3, 0.3, 0.3]), atol=1e-12)
    np.testing.assert_allclose(v.com, 0.0, atol=1e-12)
    m = mujoco.MjModel.from_xml_path(str(PAPER_FILE.path))
    np.testing.assert_allclose(m.key("hover").ctrl, v.hover_ctrl, atol=1e-3)


def test_x4_keyframe_hovers_and_its_centre_of_mass_is_offset():
    """models/x4.xml: its hover keyframe is B^-1 (m g, 0, 0, 0) of the identified vehicle, its centre of mass
    is off the body origin and its principal axes are not the body axes (what the preset is for)."""
    v = vehicle_for_preset("x4")
    m = mujoco.MjModel.from_xml_path(str(MODELS / "x4.xml"))
    np.testing.assert_allclose(m.key("hover").ctrl, v.hover_ctrl, atol=1e-4)
    assert np.linalg.norm(v.com) > 0.01
    off_diagonal = v.J - np.diag(np.diag(v.J))
    assert np.abs(off_diagonal).max() > 0.05 * np.abs(np.diag(v.J)).min()
    assert v.n_actuators == 4 and v.actuators == ("thrust_fl", "thrust_rl", "thrust_rr", "thrust_fr")


@pytest.mark.parametrize("name", ["quadrotor.xml", "x4.xml"])
def test_every_element_is_named(name):
    m = mujoco.MjModel.from_xml_path(str(MODELS / name))
    for kind, count in (
        (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom),
        (mujoco.mjtObj.mjOBJ_SITE, m.nsite),
        (mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu),
        (mujoco.mjtObj.mjOBJ_JOINT, m.njnt),
    ):
        for i in range(count):
            assert mujoco.mj_id2name(m, kind, i), (name, kind, i)


def test_compose_writes_the_realistic_airframe():
    """The realistic preset's numbers are written into models/quadrotor.xml and identified back."""
    a = PRESETS["realistic"].airframe
    scene = compose(PRESETS["realistic"], ONE_OBSTACLE, timestep=0.002)
    v, m = scene.vehicle, scene.model
    assert v.mass == pytest.approx(a.mass)
    np.testing.assert_allclose(v.J, np.diag(a.inertia), atol=1e-12)
    np.testing.assert_allclose(v.B, np.diag([1.0, a.arm_length, a.arm_length, a.arm_length]), atol=1e-12)
    np.testing.assert_allclose(v.ranges, [a.thrust_range, *a.torque_input_range])
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.opt.timestep == 0.002
    assert m.opt.gravity[2] == pytest.approx(-9.81)
    assert len(scene.vehicle_geoms) == 9  # hull, 4 arms, 4 rotors; their visual twins and the nose do not collide
    assert m.ngeom == 20  # + 10 visual geoms + the obstacle; no floor unless asked
    for name in ("arm_fl", "rotor_rr"):  # visual twins follow the preset
        np.testing.assert_allclose(m.geom(f"quadrotor/{name}_visual").pos, m.geom(f"quadrotor/{name}").pos)
        np.testing.assert_allclose(m.geom(f"quadrotor/{name}_visual").size, m.geom(f"quadrotor/{name}").size)
    tip = m.geom("quadrotor/rotor_fl").pos[:2]
    assert np.linalg.norm(tip) == pytest.approx(a.arm_length, abs=1e-6)  # the rotors sit at the gear's d


def test_floor_only_on_request():
    scene = compose(PAPER_FILE, ONE_OBSTACLE, timestep=0.002, floor_height=-1.0)
    assert scene.model.geom("floor").type == mujoco.mjtGeom.mjGEOM_PLANE


def test_bounding_radius_encloses_the_airframe():
    """Every vehicle geom point is inside the bounding radius; the radius is tight to 1 cm."""
    scene = compose(PAPER_FILE, ONE_OBSTACLE, timestep=0.002)
    plant = Plant(scene)
    plant.reset(np.zeros(3), 0.3, np.zeros(4))
    rng = np.random.default_rng(0)
    worst = 0.0
    for d in rng.normal(size=(400, 3)):
        d /= np.linalg.norm(d)
        # place the obstacle far along d: clearance = dist - r - (extent of the airframe along d)
        c = 20.0 * d
        scene.model.geom_pos[scene.obstacle_geoms[0]] = c
        dist = plant.geometric_clearance(np.array([0, 0, 0, np.cos(0.15), 0, 0, np.sin(0.15)]), 0)
        worst = max(worst, 20.0 - 1.0 - dist)
    assert worst <= scene.bounding_radius + 1e-9
    assert worst >= scene.bounding_radius - 0.01


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_stepping_with_noisy_controls_raises_no_warning(preset):
    """Menagerie-style smoke test: a second of noisy hover controls, no MuJoCo warning."""
    scene = compose(PRESETS[preset], ONE_OBSTACLE, timestep=0.002)
    plant, vehicle = Plant(scene), scene.vehicle
    plant.reset(np.zeros(3), 0.0, vehicle.hover_ctrl)
    rng = np.random.default_rng(1)
    span = vehicle.ranges[:, 1] - vehicle.ranges[:, 0]
    for _ in range(500):
        plant.actuate(vehicle.hover_ctrl + 0.01 * span * rng.normal(size=4))
        plant.step()
    assert plant.warnings() == []
    assert np.all(np.isfinite(plant.state()))


def test_scene_file_opens_with_the_paper_vehicle():
    """models/scene.xml (for the MuJoCo viewer) compiles, shows the visual twins and steps cleanly."""
    m = mujoco.MjModel.from_xml_path(str(MODELS / "scene.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("start").id)
    for _ in range(250):
        mujoco.mj_step(m, d)
    assert not any(w.number for w in d.warning)
    visual = [g for g in range(m.ngeom) if m.geom_group[g] == 2 and m.geom_bodyid[g] == m.body("base").id]
    assert len(visual) == 10 and np.linalg.norm(d.qpos[:3] - [7, 7, 1]) < 1e-3
