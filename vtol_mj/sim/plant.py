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

from ..model.motion import Obstacles
from ..model.readout import com_positions, pose_to_state
from .scene import Scene


class Plant:
    """Thin state wrapper around a compiled :class:`~vtol_mj.sim.scene.Scene`.

    Steps with raw ``mujoco.mj_step`` (the scene's RK4 integrator) for speed.
    """

    def __init__(self, scene: Scene, motion: Obstacles | None = None):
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
        #: The obstacles' motions when some move (None: all static, the scene's centres).
        self.motion = motion if motion is not None and motion.moving.any() else None
        #: The moving obstacles (indices: the scene's mocap ones) and their mocap bodies (in ``mocap_pos``).
        self.moving = np.flatnonzero(scene.mocap >= 0)
        self._mocap = scene.mocap[self.moving]
        if self.motion is not None and not np.array_equal(np.flatnonzero(self.motion.moving), self.moving):
            raise ValueError("the scene's mocap obstacles are not the moving ones")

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

    # -- moving obstacles --------------------------------------------------------------------------
    def obstacle_centres(self, times: np.ndarray) -> np.ndarray:
        """Every obstacle's centre at ``times`` (m,): (m, o, 3) (static ones: the scene's centres)."""
        times = np.asarray(times, dtype=float)
        if self.motion is None:
            return np.broadcast_to(self._centers, (*times.shape, *self._centers.shape)).copy()
        return self.motion.centres(times)

    def mocap_positions(self, centres: np.ndarray) -> np.ndarray:
        """The ``mocap_pos`` rows (m, n_mocap * 3) that put the moving obstacles at ``centres`` (m, o, 3), C order."""
        out = np.zeros((len(centres), self.m.nmocap, 3))
        out[:, self._mocap] = centres[:, self.moving]
        return np.ascontiguousarray(out.reshape(len(centres), -1))

    def place_obstacles(self, centres: np.ndarray, data: mujoco.MjData | None = None) -> None:
        """Put the moving obstacles at ``centres`` (o, 3) in ``data`` (default: the running simulation)."""
        if len(self._mocap):
            (self.d if data is None else data).mocap_pos[self._mocap] = centres[self.moving]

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

    def center_clearance(self, positions: np.ndarray, centres: np.ndarray | None = None) -> np.ndarray:
        """``||p - c|| - r`` (..., n_obstacles) [m] for positions (..., 3), real radii; ``centres`` (..., o, 3):
        the obstacles' centres at each position's time (default: the scene's)."""
        c = self._centers if centres is None else centres
        d = positions[..., None, :] - c
        return np.sqrt(np.add.reduce(d * d, axis=-1)) - self._radii  # np.linalg.norm's own sum, without its checks

    def geometric_clearance(self, pose: np.ndarray, obstacle: int, centres: np.ndarray | None = None) -> float:
        """Signed distance [m] between the nearest vehicle collision geom and an obstacle with the
        vehicle at the free-joint pose ``pose`` (7,: the body frame's origin and attitude, as
        :meth:`pose` and the trace hold it), from MuJoCo's ``mj_geomDistance`` (negative: penetration);
        ``centres`` (o, 3): where the obstacles are at that pose's time (a moving one's mocap body is put
        there; default: the scene's centres).

        Poses the vehicle in a scratch ``MjData`` (kinematics only), so it can be evaluated at
        any recorded physics step without touching the running simulation.
        """
        self._pose_scratch(pose, centres)
        return self._nearest(int(self.scene.obstacle_geoms[obstacle]))

    def geometric_clearances(self, pose: np.ndarray, centres: np.ndarray | None = None) -> np.ndarray:
        """:meth:`geometric_clearance` to every obstacle (n_obstacles,) at one pose, its kinematics computed once."""
        self._pose_scratch(pose, centres)
        return np.array([self._nearest(int(og)) for og in self.scene.obstacle_geoms], dtype=float)

    def _pose_scratch(self, pose: np.ndarray, centres: np.ndarray | None) -> None:
        """The scratch ``MjData`` at the free-joint ``pose``, the moving obstacles at ``centres`` (None: the scene's,
        wherever an earlier call put them), kinematics only."""
        qa = self._free_qpos
        self._scratch.qpos[qa : qa + 7] = pose
        self.place_obstacles(self._centers if centres is None else centres, self._scratch)
        mujoco.mj_kinematics(self.m, self._scratch)

    def _nearest(self, og: int) -> float:
        """The signed distance from the posed scratch vehicle's nearest collision geom to obstacle geom ``og``."""
        return min(mujoco.mj_geomDistance(self.m, self._scratch, g, og, 1e3, None) for g in self._vehicle_geoms)

    def min_geometric_clearance(self, poses: np.ndarray, centres: np.ndarray | None = None) -> np.ndarray:
        """Exact minimum over the free-joint poses (m, 7) of the geometric clearance, per obstacle (n_obs,);
        ``centres`` (m, o, 3): the obstacles' centres at each pose's time (default: the scene's).

        No vehicle point is farther than the bounding radius ``R_b`` from the centre of mass,
        so ``centre clearance - R_b`` bounds the geometric clearance from below. Poses are
        visited in increasing order of that bound and the search stops once the bound exceeds
        the best exact value found: the result equals the minimum over every pose.
        """
        lower = self.center_clearance(self.com_positions(poses), centres) - self.scene.bounding_radius
        out = np.full(self.scene.spheres.count, np.inf)
        for j in range(len(out)):
            for i in np.argsort(lower[:, j], kind="stable"):
                if lower[i, j] >= out[j]:
                    break
                at = None if centres is None else centres[i]
                out[j] = min(out[j], self.geometric_clearance(poses[i], j, at))
        return out
