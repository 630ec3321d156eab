"""The MuJoCo plant: named read-outs of the quadrotor's state, actuation, stepping, and
safety measurements at every physics step.

Only this module knows ``qpos``/``qvel``/``ctrl`` layout and MuJoCo's quaternion
order (w, x, y, z). For a free joint MuJoCo stores the position and linear velocity of the body
frame's origin in the world frame and the angular velocity in the body frame; the controller's
``p`` and ``v`` are those of the centre of mass (:func:`~vtol_mj.model.readout.state_of_pose`).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ..model.readout import com_positions, pose_to_state
from .scene import Scene


class Plant:
    """Thin state wrapper around a compiled :class:`~vtol_mj.sim.scene.Scene`.

    Steps with raw ``mujoco.mj_step`` (the scene's RK4 integrator) for speed.
    """

    def __init__(self, scene: Scene):
        self.scene = scene
        self.m, self.d = scene.model, scene.data
        free = [j for j in range(self.m.njnt) if self.m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        if len(free) != 1:
            raise ValueError(f"scene must have exactly one free joint, found {len(free)}")
        self.free_joint = free[0]
        self.vehicle = scene.vehicle
        self._com = np.asarray(scene.vehicle.com)
        self._bodies = np.asarray(scene.vehicle_bodies, dtype=int)
        qa, va = self.m.jnt_qposadr[free[0]], self.m.jnt_dofadr[free[0]]
        self._scratch = mujoco.MjData(self.m)
        self._qpos = self.d.qpos[qa : qa + 7]  # views: stay valid for the MjData's lifetime
        self._qvel = self.d.qvel[va : va + 6]
        self._ctrl = self.d.ctrl
        self._warnings = self.d.warning.number  # each warning's count (mjNWARNING,), a view
        self._applied: bytes | None = None  # the force apply_force wrote last, its bits
        self._free_qpos = int(qa)
        self._vehicle_geoms = [int(g) for g in scene.vehicle_geoms]
        self._vehicle = set(int(g) for g in scene.vehicle_geoms)
        self._obstacle_index = {int(g): i for i, g in enumerate(scene.obstacle_geoms)}
        self._centers = scene.spheres.centers
        self._radii = scene.spheres.radii

    @property
    def time(self) -> float:
        return float(self.d.time)

    @property
    def timestep(self) -> float:
        return float(self.m.opt.timestep)

    def reset(self, position: np.ndarray, yaw: float, control: np.ndarray) -> None:
        """Rest with the centre of mass at ``position``, heading ``yaw``, zero velocity, actuators at
        ``control``."""
        mujoco.mj_resetData(self.m, self.d)
        self._applied = None  # xfrc_applied cleared
        attitude = [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]
        offset = self.com_positions(np.array([[0.0, 0.0, 0.0, *attitude]]))[0]  # R c
        self._qpos[:3] = np.asarray(position, dtype=float) - offset
        self._qpos[3:] = attitude
        self._ctrl[:] = control
        if self.m.na:  # lagged actuators start at their control
            self.d.act[:] = control
        mujoco.mj_forward(self.m, self.d)

    # -- named read-outs -------------------------------------------------------------------------
    def pose(self) -> np.ndarray:
        """The free joint's pose: the body frame's origin [m] and attitude quaternion (w, x, y, z),
        body to world: ``[p, q]`` (7,), a view valid until the next step."""
        return self._qpos

    def com_positions(self, poses: np.ndarray) -> np.ndarray:
        """Centre-of-mass positions (m, 3) of free-joint poses (m, 7)."""
        return com_positions(poses, self._com)

    def qvel(self) -> np.ndarray:
        """Linear velocity in the world frame [m/s] and angular velocity in the body frame [rad/s]
        (6,), a view valid until the next step."""
        return self._qvel

    def state(self) -> np.ndarray:
        """``x = [p, (phi, theta, psi), v, omega]`` (12,) of the centre of mass
        (:func:`~vtol_mj.model.readout.pose_to_state`)."""
        return pose_to_state(self._qpos, self._qvel, self._com)

    # -- actuation and stepping ------------------------------------------------------------------
    def actuate(self, u: np.ndarray) -> None:
        """Write the actuators' controls (MuJoCo clamps them to ``ctrlrange``)."""
        self._ctrl[:] = u

    def apply_force(self, force: np.ndarray) -> None:
        """A world-frame force [N] on the vehicle's centre of mass, held until changed: each body's
        share ``F m_b / m`` at its own centre of mass (``xfrc_applied``), which sums to ``F`` with no
        moment about the vehicle's centre of mass."""
        force = np.asarray(force, dtype=float)
        if self._applied == force.tobytes():
            return  # held: xfrc_applied holds it already
        masses = self.m.body_mass[self._bodies]
        self.d.xfrc_applied[self._bodies, :3] = np.outer(masses / masses.sum(), force)
        self._applied = force.tobytes()

    def scale_inertia(self, mass_scale: float, inertia_scale: float) -> None:
        """Scale the vehicle bodies' masses and principal inertias (plant mismatch), then MuJoCo's constants."""
        self.m.body_mass[self._bodies] *= mass_scale
        self._applied = None  # each body's share of a force changes with its mass
        self.m.body_inertia[self._bodies] *= inertia_scale
        mujoco.mj_setConst(self.m, self.d)

    def ctrl_range(self) -> np.ndarray:
        """Actuator ranges (n, 2) as MuJoCo clamps them (unlimited: +-inf)."""
        return self.vehicle.ranges.copy()

    def step(self) -> None:
        mujoco.mj_step(self.m, self.d)

    def warnings(self) -> list[str]:
        """The MuJoCo warnings raised so far, by name (``mjWARN_BADQVEL``, ...). Every one invalidates the
        run: on a bad qpos, qvel or qacc MuJoCo resets the state (the vehicle would jump back to its
        reference pose), a full contact or constraint buffer drops contacts, a bad inertia or control is
        not the physics the vehicle file describes."""
        if not self._warnings.any():
            return []
        return [mujoco.mjtWarning(int(w)).name for w in np.flatnonzero(self._warnings)]

    def warning_count(self) -> int:
        """How many MuJoCo warnings were raised so far (all kinds): a step that raises one changes it."""
        return int(self._warnings.sum())

    # -- safety measurements ---------------------------------------------------------------------
    def obstacle_contacts(self) -> int:
        """Number of active MuJoCo contacts between a vehicle geom and an obstacle."""
        if not self.d.ncon:
            return 0
        n = 0
        for i in range(self.d.ncon):
            g1, g2 = (int(g) for g in self.d.contact.geom[i])
            if (g1 in self._vehicle and g2 in self._obstacle_index) or (
                g2 in self._vehicle and g1 in self._obstacle_index
            ):
                n += 1
        return n

    def center_clearance(self, positions: np.ndarray) -> np.ndarray:
        """``||p - c|| - r`` (..., n_obstacles) [m] for positions (..., 3), real radii."""
        return np.linalg.norm(positions[..., None, :] - self._centers, axis=-1) - self._radii

    def geometric_clearance(self, pose: np.ndarray, obstacle: int) -> float:
        """Signed distance [m] between the nearest vehicle collision geom and an obstacle with the
        vehicle at the free-joint pose ``pose`` (7,: the body frame's origin and attitude, as
        :meth:`pose` and the trace hold it), from MuJoCo's ``mj_geomDistance`` (negative: penetration).

        Poses the vehicle in a scratch ``MjData`` (kinematics only), so it can be evaluated at
        any recorded physics step without touching the running simulation.
        """
        qa = self._free_qpos
        self._scratch.qpos[qa : qa + 7] = pose
        mujoco.mj_kinematics(self.m, self._scratch)
        og = int(self.scene.obstacle_geoms[obstacle])
        return min(mujoco.mj_geomDistance(self.m, self._scratch, g, og, 1e3, None) for g in self._vehicle_geoms)

    def min_geometric_clearance(self, poses: np.ndarray) -> np.ndarray:
        """Exact minimum over the free-joint poses (m, 7) of the geometric clearance, per obstacle (n_obs,).

        No vehicle point is farther than the bounding radius ``R_b`` from the centre of mass,
        so ``centre clearance - R_b`` bounds the geometric clearance from below. Poses are
        visited in increasing order of that bound and the search stops once the bound exceeds
        the best exact value found: the result equals the minimum over every pose.
        """
        lower = self.center_clearance(self.com_positions(poses)) - self.scene.bounding_radius
        out = np.full(self.scene.spheres.count, np.inf)
        for j in range(len(out)):
            for i in np.argsort(lower[:, j], kind="stable"):
                if lower[i, j] >= out[j]:
                    break
                out[j] = min(out[j], self.geometric_clearance(poses[i], j))
        return out
