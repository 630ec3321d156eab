"""Scene composition with ``dm_control.mjcf``: the quadrotor attached into an arena.

The arena holds one sphere geom per obstacle (and a floor plane only when the
scenario asks for one). The quadrotor's free joint is moved from the model's
base body onto the attachment frame, since MuJoCo allows free joints only on
top-level bodies. The selected vehicle preset is written into the model here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

# vtol-mj never renders: tell dm_control not to probe for an OpenGL backend (headless machines).
os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco
import numpy as np
from dm_control import mjcf

from ..model.safety import Spheres
from ..model.vehicle import ACTUATORS, GRAVITY, MODEL_PATH, VehiclePreset

PREFIX = "quadrotor"
ROTORS = ("fl", "rl", "rr", "fr")


def _apply_preset(model: mjcf.RootElement, vehicle: VehiclePreset) -> None:
    """Write a preset into the model: mass and inertia, each arm and rotor (collision geom and its
    visual twin) moved to the arm length along the arm's own direction in the file, gears, ranges."""
    base = model.find("body", "base")
    base.inertial.mass = vehicle.mass
    base.inertial.diaginertia = list(vehicle.inertia)
    for name in ROTORS:
        for suffix in ("", "_visual"):
            arm = model.find("geom", f"arm_{name}{suffix}")
            direction = np.asarray(arm.fromto[3:5], dtype=float)
            tip = vehicle.arm_length * direction / np.linalg.norm(direction)
            arm.fromto = [0, 0, 0, tip[0], tip[1], 0]
            rotor = model.find("geom", f"rotor_{name}{suffix}")
            rotor.pos = [tip[0], tip[1], rotor.pos[2]]
            rotor.size = [vehicle.rotor_radius, rotor.dclass.geom.size[1] if rotor.size is None else rotor.size[1]]
    for i, (name, rng) in enumerate(zip(ACTUATORS, vehicle.ctrl_range)):
        act = model.find("actuator", name)
        act.ctrlrange = list(rng)
        if i > 0:
            gear = np.zeros(6)
            gear[2 + i] = vehicle.arm_length
            act.gear = list(gear)


@dataclass(frozen=True)
class Scene:
    """A compiled scene and the names/ids the plant needs."""

    mjcf_model: mjcf.RootElement
    physics: mjcf.Physics
    vehicle_geoms: np.ndarray  # MuJoCo geom ids of the vehicle's collision geoms
    obstacle_geoms: np.ndarray  # one sphere geom id per obstacle
    spheres: Spheres  # the real obstacles (centres, radii)
    bounding_radius: float  # radius about the CoM enclosing every vehicle collision geom [m]
    vehicle_body: int  # MuJoCo body id of the airframe (its mass, inertia and centre of mass)
    core_radius: float  # radius about the CoM enclosing the collision geom nearest the CoM (the hull) [m]

    @property
    def model(self) -> mujoco.MjModel:
        return self.physics.model.ptr

    @property
    def data(self) -> mujoco.MjData:
        return self.physics.data.ptr


def compose(
    vehicle: VehiclePreset,
    spheres: Spheres,
    *,
    timestep: float,
    floor_height: float | None = None,
    motor_tau: float = 0.0,
) -> Scene:
    """Arena + quadrotor (preset applied) + sphere obstacles, compiled.

    Uses MuJoCo's RK4 integrator at ``timestep`` and gravity ``-GRAVITY e3``. ``motor_tau > 0``
    makes every actuator a first-order filter of its control (MJCF ``dyntype="filter"``).
    """
    quad = mjcf.from_path(str(MODEL_PATH))
    quad.model = PREFIX
    _apply_preset(quad, vehicle)
    if motor_tau > 0:
        for act in quad.actuator.all_children():
            act.dyntype, act.dynprm = "filter", [motor_tau]
    quad.find("joint", "root").remove()
    for key in quad.keyframe.all_children():
        key.remove()

    arena = mjcf.RootElement(model="arena")
    arena.option.timestep = timestep
    arena.option.integrator = "RK4"
    arena.option.gravity = [0.0, 0.0, -GRAVITY]
    arena.visual.headlight.ambient = [0.4, 0.4, 0.4]
    arena.worldbody.add("light", name="sun", pos=[0, 0, 20], dir=[0, 0, -1], directional=True)
    if floor_height is not None:
        arena.worldbody.add(
            "geom", name="floor", type="plane", size=[0, 0, 0.05], pos=[0, 0, floor_height], rgba=[0.8, 0.8, 0.8, 1]
        )
    for i, (c, r) in enumerate(zip(spheres.centers, spheres.radii)):
        arena.worldbody.add(
            "geom",
            name=f"obstacle_{i}",
            type="sphere",
            size=[r],
            pos=list(c),
            rgba=[0.85, 0.3, 0.2, 0.5],
            contype=1,
            conaffinity=1,
        )
    frame = arena.worldbody.attach(quad)
    frame.add("freejoint", name="root")
    physics = mjcf.Physics.from_mjcf_model(arena)
    m = physics.model.ptr

    body = m.body(f"{PREFIX}/base").id
    vehicle_geoms = np.array(
        [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_contype[g] | m.geom_conaffinity[g]]
    )
    obstacle_geoms = np.array([m.geom(f"obstacle_{i}").id for i in range(spheres.count)], dtype=int)
    com = m.body_ipos[body]
    reach = {int(g): float(np.linalg.norm(m.geom_pos[g] - com) + m.geom_rbound[g]) for g in vehicle_geoms}
    core = int(min(vehicle_geoms, key=lambda g: np.linalg.norm(m.geom_pos[g] - com)))
    return Scene(arena, physics, vehicle_geoms, obstacle_geoms, spheres, max(reach.values()), body, reach[core])
