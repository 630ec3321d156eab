"""Phi of the MuJoCo state agrees with MuJoCo's own velocities, accelerations and jerk."""

import mujoco
import numpy as np
import pytest
from conftest import random_xbar
from scipy.spatial.transform import Rotation

from vtol_mj.model.safety import Spheres
from vtol_mj.sim.plant import Plant
from vtol_mj.sim.scene import compose


def _posed_plant(vehicle, xb, u_torque):
    scene = compose(vehicle, Spheres(np.zeros((0, 3)), np.zeros(0)), timestep=1e-6)
    plant = Plant(scene)
    x, y, z, w = Rotation.from_euler("ZYX", xb[3:6][::-1]).as_quat()
    plant.reset(xb[0:3], 0.0, np.zeros(4))
    plant.pose()[3:7] = [w, x, y, z]
    plant._qvel[:3], plant._qvel[3:6] = xb[6:9], xb[11:14]
    plant.actuate(np.array([xb[9], *u_torque]))
    mujoco.mj_forward(plant.m, plant.d)
    return plant


def test_plant_state_reads_the_pose(vehicle):
    rng = np.random.default_rng(0)
    xb = random_xbar(rng, vehicle, 1)[0]
    xb[5] = 0.7
    plant = _posed_plant(vehicle, xb, np.zeros(3))
    x = plant.state()
    np.testing.assert_allclose(x[0:6], xb[0:6], atol=1e-12)
    np.testing.assert_allclose(x[6:9], xb[6:9])
    np.testing.assert_allclose(x[9:12], xb[11:14])
    # MuJoCo's own object velocity: world-frame linear, body-frame angular.
    vel = np.zeros(6)
    mujoco.mj_objectVelocity(plant.m, plant.d, mujoco.mjtObj.mjOBJ_BODY, plant.m.body("quadrotor/base").id, vel, 0)
    np.testing.assert_allclose(vel[3:], xb[6:9], atol=1e-12)
    mujoco.mj_objectVelocity(plant.m, plant.d, mujoco.mjtObj.mjOBJ_BODY, plant.m.body("quadrotor/base").id, vel, 1)
    np.testing.assert_allclose(vel[:3], xb[11:14], atol=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_phi_matches_mujoco_derivatives(dfls, vehicle, seed):
    """z2, z3 from MuJoCo's qvel, qacc; z4 and yaw rate z14 by finite differences of MuJoCo."""
    rng = np.random.default_rng(seed)
    xb = random_xbar(rng, vehicle, 1)[0]
    u_torque = rng.normal(0, 1, 3)
    z = dfls[vehicle.name].Phi(xb)
    plant = _posed_plant(vehicle, xb, u_torque)
    acc0 = plant.d.qacc[:3].copy()
    for axis, start in enumerate((0, 4, 8)):
        assert z[start + 1] == pytest.approx(plant.d.qvel[axis], abs=1e-12)
        assert z[start + 2] == pytest.approx(acc0[axis], rel=1e-9, abs=1e-9)

    def acc_after(eps):
        p = _posed_plant(vehicle, xb, u_torque)
        p.m.opt.timestep = eps
        p.actuate(np.array([xb[9] + 0.5 * eps * xb[10], *u_torque]))  # mean thrust over the step
        p.step()
        p.actuate(np.array([xb[9] + eps * xb[10], *u_torque]))
        mujoco.mj_forward(p.m, p.d)
        return p.d.qacc[:3].copy(), p.state()[5]

    eps = 1e-5
    (a1, psi1), (a2, psi2) = acc_after(eps), acc_after(2 * eps)
    jerk = 2 * (a1 - acc0) / eps - (a2 - acc0) / (2 * eps)  # Richardson: O(eps^2)
    np.testing.assert_allclose(z[[3, 7, 11]], jerk, rtol=1e-5, atol=1e-5)
    yaw_rate = 2 * (psi1 - xb[5]) / eps - (psi2 - xb[5]) / (2 * eps)
    assert z[13] == pytest.approx(yaw_rate, rel=1e-5, abs=1e-5)
