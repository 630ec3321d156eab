"""The MJCF model, the presets written into it, and the scene composer."""

import mujoco
import numpy as np
import pytest

from vtol_mj.model.safety import Spheres
from vtol_mj.model.vehicle import ACTUATORS, MODEL_PATH, PAPER
from vtol_mj.sim.plant import Plant
from vtol_mj.sim.scene import compose

ONE_OBSTACLE = Spheres(np.array([[3.0, 0.0, 0.0]]), np.array([1.0]))


def test_model_file_holds_the_paper_preset():
    """The preset read from the MJCF's text equals what MuJoCo compiles from the same file."""
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    assert m.geom("rotor_fl").size[0] == pytest.approx(PAPER.rotor_radius)
    tip = m.geom("rotor_fl").pos[:2]
    assert np.linalg.norm(tip) == pytest.approx(PAPER.arm_length, abs=1e-6)  # the rotors sit at the gear's d
    base = m.body("base").id
    assert m.body_mass[base] == pytest.approx(PAPER.mass)
    np.testing.assert_allclose(m.body_inertia[base], PAPER.inertia)
    for i, name in enumerate(ACTUATORS):
        a = m.actuator(name)
        expected = np.zeros(6)
        expected[2 + i] = 1.0 if i == 0 else PAPER.arm_length
        np.testing.assert_allclose(a.gear, expected)
        np.testing.assert_allclose(a.ctrlrange, PAPER.ctrl_range[i], atol=1e-3)
    assert m.nkey == 1 and m.key("hover").ctrl[0] == pytest.approx(PAPER.hover_thrust, abs=1e-3)


def test_every_element_is_named():
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    for kind, count in (
        (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom),
        (mujoco.mjtObj.mjOBJ_SITE, m.nsite),
        (mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu),
        (mujoco.mjtObj.mjOBJ_JOINT, m.njnt),
    ):
        for i in range(count):
            assert mujoco.mj_id2name(m, kind, i), (kind, i)


def test_compose_writes_each_preset(vehicle):
    scene = compose(vehicle, ONE_OBSTACLE, timestep=0.002)
    m = scene.model
    base = m.body("quadrotor/base").id
    assert m.body_mass[base] == pytest.approx(vehicle.mass)
    np.testing.assert_allclose(m.body_inertia[base], vehicle.inertia)
    np.testing.assert_allclose(m.actuator_ctrlrange, vehicle.ctrl_range)
    np.testing.assert_allclose(m.actuator_gear[1:, 3:6], vehicle.arm_length * np.eye(3))
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert m.opt.timestep == 0.002
    assert m.opt.gravity[2] == pytest.approx(-9.81)
    assert len(scene.vehicle_geoms) == 9  # hull, 4 arms, 4 rotors; their visual twins and the nose do not collide
    assert m.ngeom == 20  # + 10 visual geoms + the obstacle; no floor unless asked
    for name in ("arm_fl", "rotor_rr"):  # visual twins follow the preset
        np.testing.assert_allclose(m.geom(f"quadrotor/{name}_visual").pos, m.geom(f"quadrotor/{name}").pos)
        np.testing.assert_allclose(m.geom(f"quadrotor/{name}_visual").size, m.geom(f"quadrotor/{name}").size)


def test_floor_only_on_request():
    scene = compose(PAPER, ONE_OBSTACLE, timestep=0.002, floor_height=-1.0)
    assert scene.model.geom("floor").type == mujoco.mjtGeom.mjGEOM_PLANE


def test_bounding_radius_encloses_the_airframe():
    """Every vehicle geom point is inside the bounding radius; the radius is tight to 1 cm."""
    scene = compose(PAPER, ONE_OBSTACLE, timestep=0.002)
    plant = Plant(scene)
    plant.reset(np.zeros(3), 0.3, np.zeros(4))
    rng = np.random.default_rng(0)
    worst = 0.0
    for d in rng.normal(size=(400, 3)):
        d /= np.linalg.norm(d)
        # place the obstacle far along d: clearance = dist - r - (extent of the airframe along d)
        c = 20.0 * d
        scene.model.geom_pos[scene.obstacle_geoms[0]] = c
        dist = plant.geometric_clearance(np.zeros(3), np.array([np.cos(0.15), 0, 0, np.sin(0.15)]), 0)
        worst = max(worst, 20.0 - 1.0 - dist)
    assert worst <= scene.bounding_radius + 1e-9
    assert worst >= scene.bounding_radius - 0.01


def test_stepping_with_noisy_controls_raises_no_warning(vehicle):
    """Menagerie-style smoke test: a second of noisy hover controls, no MuJoCo warning."""
    scene = compose(vehicle, ONE_OBSTACLE, timestep=0.002)
    plant = Plant(scene)
    plant.reset(np.zeros(3), 0.0, np.array([vehicle.hover_thrust, 0, 0, 0]))
    rng = np.random.default_rng(1)
    span = vehicle.ctrl_range[:, 1] - vehicle.ctrl_range[:, 0]
    for _ in range(500):
        plant.actuate(np.array([vehicle.hover_thrust, 0, 0, 0]) + 0.01 * span * rng.normal(size=4))
        plant.step()
    assert plant.warnings() == []
    assert np.all(np.isfinite(plant.state()))


def test_scene_file_opens_with_the_paper_vehicle():
    """models/scene.xml (for the MuJoCo viewer) compiles, shows the visual twins and steps cleanly."""
    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH.with_name("scene.xml")))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("start").id)
    for _ in range(250):
        mujoco.mj_step(m, d)
    assert not any(w.number for w in d.warning)
    visual = [g for g in range(m.ngeom) if m.geom_group[g] == 2 and m.geom_bodyid[g] == m.body("base").id]
    assert len(visual) == 10 and np.linalg.norm(d.qpos[:3] - [7, 7, 1]) < 1e-3
