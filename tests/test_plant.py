"""Phi of the MuJoCo state agrees with MuJoCo's own velocities, accelerations and jerk (of the centre of
mass: for x4 it is off the body origin, and its inertia tensor is not diagonal)."""

import mujoco
import numpy as np
import pytest
from conftest import random_xbar
from scipy.spatial.transform import Rotation

from vtol_mj.model.safety import Spheres
from vtol_mj.sim.plant import Plant
from vtol_mj.sim.scene import compose
from vtol_mj.sim.vehicles import PRESETS


def _posed_plant(vehicle, xb, u_torque):
    """The vehicle with its centre of mass at ``xb``'s state, thrust ``xb[9]`` and torque ``u_torque``
    (control clamping off: these tests are about the model, not the rotors' ranges)."""
    scene = compose(PRESETS[vehicle.name], Spheres(np.zeros((0, 3)), np.zeros(0)), timestep=1e-6)
    plant = Plant(scene)
    plant.m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL
    rot = Rotation.from_euler("ZYX", xb[3:6][::-1])
    x, y, z, w = rot.as_quat()
    c, R = np.asarray(vehicle.com), rot.as_matrix()
    plant.pose()[:3] = xb[0:3] - R @ c
    plant.pose()[3:7] = [w, x, y, z]
    plant.qvel()[:3], plant.qvel()[3:6] = xb[6:9] - R @ np.cross(xb[11:14], c), xb[11:14]
    plant.actuate(vehicle.to_ctrl(np.array([xb[9], *u_torque])))
    mujoco.mj_forward(plant.m, plant.d)
    return plant


def _com_acceleration(plant) -> np.ndarray:
    """The centre of mass's acceleration from MuJoCo's ``qacc`` of the body origin and the rotation."""
    c, omega, omega_dot = np.asarray(plant.vehicle.com), plant.qvel()[3:], plant.d.qacc[3:6]
    R = Rotation.from_quat(plant.pose()[[4, 5, 6, 3]]).as_matrix()
    return plant.d.qacc[:3] + R @ (np.cross(omega_dot, c) + np.cross(omega, np.cross(omega, c)))


def test_plant_state_reads_the_pose(vehicle):
    rng = np.random.default_rng(0)
    xb = random_xbar(rng, vehicle, 1)[0]
    xb[5] = 0.7
    plant = _posed_plant(vehicle, xb, np.zeros(3))
    x = plant.state()
    np.testing.assert_allclose(x[0:6], xb[0:6], atol=1e-12)
    np.testing.assert_allclose(x[6:9], xb[6:9])
    np.testing.assert_allclose(x[9:12], xb[11:14])
    # MuJoCo's own: the subtree's centre of mass and its velocity, the body-frame angular velocity.
    root = plant.scene.vehicle_body
    mujoco.mj_subtreeVel(plant.m, plant.d)
    np.testing.assert_allclose(plant.d.subtree_com[root], xb[0:3], atol=1e-12)
    np.testing.assert_allclose(plant.d.subtree_linvel[root], xb[6:9], atol=1e-12)
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(plant.m, plant.d, mujoco.mjtObj.mjOBJ_BODY, root, vel, 1)
    np.testing.assert_allclose(vel[:3], xb[11:14], atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_phi_matches_mujoco_derivatives(dfls, vehicle, seed):
    """z2, z3 from MuJoCo's qvel, qacc; z4 and yaw rate z14 by finite differences of MuJoCo."""
    rng = np.random.default_rng(seed)
    xb = random_xbar(rng, vehicle, 1)[0]
    u_torque = rng.normal(0, 0.3, 3)
    z = dfls[vehicle.name].Phi(xb)
    plant = _posed_plant(vehicle, xb, u_torque)
    acc0 = _com_acceleration(plant)
    for axis, start in enumerate((0, 4, 8)):
        assert z[start + 1] == pytest.approx(plant.state()[6 + axis], abs=1e-12)
        assert z[start + 2] == pytest.approx(acc0[axis], rel=1e-9, abs=1e-9)

    def acc_after(eps):
        p = _posed_plant(vehicle, xb, u_torque)
        p.m.opt.timestep = eps
        p.actuate(vehicle.to_ctrl(np.array([xb[9] + 0.5 * eps * xb[10], *u_torque])))  # mean thrust over the step
        p.step()
        p.actuate(vehicle.to_ctrl(np.array([xb[9] + eps * xb[10], *u_torque])))
        mujoco.mj_forward(p.m, p.d)
        return _com_acceleration(p), p.state()[5]

    eps = 1e-5
    (a1, psi1), (a2, psi2) = acc_after(eps), acc_after(2 * eps)
    jerk = 2 * (a1 - acc0) / eps - (a2 - acc0) / (2 * eps)  # Richardson: O(eps^2)
    np.testing.assert_allclose(z[[3, 7, 11]], jerk, rtol=1e-5, atol=1e-5)
    yaw_rate = 2 * (psi1 - xb[5]) / eps - (psi2 - xb[5]) / (2 * eps)
    assert z[13] == pytest.approx(yaw_rate, rel=1e-5, abs=1e-5)
