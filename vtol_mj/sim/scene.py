"""Scene composition with ``dm_control.mjcf``: the vehicle attached into an arena.

The arena holds one sphere geom per obstacle (and a floor plane only when the scenario asks for
one). The vehicle's free joint is moved from its free body onto the attachment frame, since MuJoCo
allows free joints only on top-level bodies, and the body is put at the frame's origin and axes, so
that the free joint's pose is the body's own (as in a model of the vehicle file alone). What else
the vehicle file's worldbody holds besides that body (other bodies, geoms, sites) and its keyframes
are left out. The physics is the harness's: its timestep, the RK4 integrator and gravity
``-GRAVITY e3``, and MuJoCo's defaults for every other ``<option>``, ``<flag>`` and ``<size>``
attribute; those the vehicle file set are replaced, and the summary names each one
(``physics_settings.replaced_from_vehicle_file``). Only the air's density and viscosity are the
vehicle file's ``<option>`` unless the scenario gives them. The vehicle
(:class:`~vtol_mj.model.vehicle.Vehicle`) is identified from the compiled scene
(:mod:`vtol_mj.sim.identify`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

# vtol-mj never renders: tell dm_control not to probe for an OpenGL backend (headless machines).
os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco
import numpy as np
from dm_control import mjcf

from ..model.safety import Spheres
from ..model.vehicle import GRAVITY, Vehicle
from .identify import VehicleError, identify, reference_data, subtree
from .vehicles import VehicleFile, load, reason_of

PREFIX = "quadrotor"
#: The vehicle file's only ``<option>`` attributes kept (unless the scenario gives them): the air. Its
#: timestep, integrator and gravity are replaced by the harness's, every other ``<option>``,
#: ``<option><flag>`` and ``<size>`` attribute by MuJoCo's default (the arena sets none), and the
#: summary names each one the file set.
FLUID_OPTIONS = ("density", "viscosity")


@dataclass(frozen=True)
class Scene:
    """A compiled scene, the vehicle identified from it, and the names/ids the plant needs."""

    mjcf_model: mjcf.RootElement
    model: mujoco.MjModel
    data: mujoco.MjData
    vehicle: Vehicle  # what the controller knows, identified from the compiled model
    vehicle_geoms: np.ndarray  # MuJoCo geom ids of the vehicle's collision geoms
    obstacle_geoms: np.ndarray  # one sphere geom id per obstacle
    spheres: Spheres  # the real obstacles (centres, radii)
    bounding_radius: float  # radius about the CoM enclosing every vehicle collision geom [m]
    vehicle_body: int  # MuJoCo body id of the free body (the frame carrying the free joint)
    vehicle_bodies: tuple[int, ...]  # every body of the vehicle (the free body's subtree)
    core_radius: float  # radius about the CoM enclosing the collision geom nearest the CoM (the hull) [m]
    physics_settings: dict[str, Any] = field(default_factory=dict)  # what MuJoCo runs with, and who set it
    shapes: list[dict[str, Any]] = field(default_factory=list)  # the collision geoms in the body frame (drawing)
    #: Per obstacle, the index of its mocap body in ``mocap_pos`` (a moving obstacle), -1 for a static one.
    mocap: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))


#: A body's pose attributes in MJCF (its position and the five ways to give its orientation).
POSE_ATTRIBUTES = ("pos", "quat", "axisangle", "xyaxes", "zaxis", "euler")


#: The ``<option>`` attributes the harness sets itself (every other one is MuJoCo's default).
HARNESS = ("timestep", "integrator", "gravity")


def _take(element) -> dict[str, Any]:
    """The attributes ``element`` sets, cleared from it."""
    given = element.get_attributes()
    for a in given:
        setattr(element, a, None)
    return given


def _mjcf_text(value: Any) -> str:
    """An attribute's value as MJCF writes it (arrays space-separated)."""
    return " ".join(str(v) for v in np.ravel(value)) if isinstance(value, np.ndarray) else str(value)


def _detach(quad: mjcf.RootElement, body_name: str) -> tuple[dict[str, Any], dict[str, str]]:
    """Leave the vehicle's free body only (joint removed: the frame gets it), at the frame's origin and
    axes, drop keyframes, and take the file's physics settings out: its ``<option>`` (the fluid ones
    returned, to be kept unless the scenario gives them), every ``<flag>`` and ``<size>`` attribute (the
    rest returned as MJCF text, ``flag.NAME`` and ``size.NAME``, for the summary: the arena's values or
    MuJoCo's defaults replace them). The file's headlight is the arena's too (rendering only, never
    reported).

    The body's pose in the file's world (Menagerie's vehicles sit at ``pos="0 0 0.1"``) is where a
    viewer first shows it, nothing more: clearing it puts the free joint on the body's own frame, so
    the free joint's pose is the body's, as in a model of the file alone (its ``qpos``), and the body
    axes are the vehicle's (level: body z up)."""
    for element in [*quad.worldbody.body, *quad.worldbody.geom, *quad.worldbody.site]:
        if element.tag != "body" or element.name != body_name:
            element.remove()
    body = quad.find("body", body_name)
    for joint in [*body.joint, *([body.freejoint] if body.freejoint is not None else [])]:
        joint.remove()
    for attribute in POSE_ATTRIBUTES:
        setattr(body, attribute, None)
    for key in quad.keyframe.all_children():
        key.remove()
    quad.visual.headlight.ambient = None
    options = _take(quad.option)
    fluid = {a: options.pop(a) for a in FLUID_OPTIONS if a in options}
    replaced = {a: _mjcf_text(v) for a, v in options.items()}
    for prefix, element in (("flag", quad.option.flag), ("size", quad.size)):
        replaced.update({f"{prefix}.{a}": _mjcf_text(v) for a, v in _take(element).items()})
    return fluid, replaced


def compose(
    source: VehicleFile,
    spheres: Spheres,
    *,
    timestep: float,
    floor_height: float | None = None,
    motor_tau: float = 0.0,
    density: float | None = None,
    viscosity: float | None = None,
    moving: tuple[bool, ...] = (),
) -> Scene:
    """Arena + vehicle + sphere obstacles, compiled, and the vehicle identified.

    An obstacle ``moving[i]`` (default: none) is a mocap body at its centre carrying its sphere geom: the plant
    moves it (``mocap_pos``) at every physics step; a static one is a geom of the world body.

    Uses MuJoCo's RK4 integrator at ``timestep`` and gravity ``-GRAVITY e3``. ``motor_tau > 0``
    makes every actuator a first-order filter of its control (MJCF ``dyntype="filter"``). Raises
    :class:`~vtol_mj.sim.identify.VehicleError` (one line naming the file) for a vehicle that cannot
    be compiled or flown.
    """
    quad, body_name = load(source)
    quad.model = PREFIX
    if motor_tau > 0:
        for act in quad.actuator.all_children():
            act.dyntype, act.dynprm = "filter", [motor_tau]
    file_fluid, replaced = _detach(quad, body_name)

    arena = mjcf.RootElement(model="arena")
    arena.option.timestep = timestep
    arena.option.integrator = "RK4"
    arena.option.gravity = [0.0, 0.0, -GRAVITY]
    # What the file sets to the harness's own value is not replaced (a Crazyflie's integrator="RK4").
    replaced = {a: v for a, v in replaced.items() if a not in HARNESS or v != _mjcf_text(getattr(arena.option, a))}
    fluid = {"density": density, "viscosity": viscosity}
    for a in FLUID_OPTIONS:
        if fluid[a] is None:
            fluid[a] = float(file_fluid.get(a, 0.0))
        setattr(arena.option, a, fluid[a])
    arena.visual.headlight.ambient = [0.4, 0.4, 0.4]
    arena.worldbody.add("light", name="sun", pos=[0, 0, 20], dir=[0, 0, -1], directional=True)
    if floor_height is not None:
        arena.worldbody.add(
            "geom", name="floor", type="plane", size=[0, 0, 0.05], pos=[0, 0, floor_height], rgba=[0.8, 0.8, 0.8, 1]
        )
    moves = tuple(moving) + (False,) * (spheres.count - len(moving))
    for i, (c, r) in enumerate(zip(spheres.centers, spheres.radii)):
        parent, at = arena.worldbody, list(c)
        if moves[i]:
            parent, at = arena.worldbody.add("body", name=f"obstacle_{i}", mocap=True, pos=list(c)), [0.0, 0.0, 0.0]
        parent.add(
            "geom",
            name=f"obstacle_{i}",
            type="sphere",
            size=[r],
            pos=at,
            rgba=[0.85, 0.3, 0.2, 0.5],
            contype=1,
            conaffinity=1,
        )
    label = f"vehicle.mjcf: {source.path}"
    try:
        frame = arena.worldbody.attach(quad)
    except Exception as err:  # dm_control: a setting of the file's that conflicts with the arena's
        raise VehicleError(f"{label}: cannot attach it to the arena ({reason_of(err)})") from None
    frame.add("freejoint", name="root")
    try:
        physics = mjcf.Physics.from_mjcf_model(arena)
    except Exception as err:  # MuJoCo's compiler: a missing mesh or texture, a bad attribute
        raise VehicleError(f"{label}: MuJoCo cannot compile it ({reason_of(err)})") from None
    m = physics.model.ptr
    root = m.body(f"{PREFIX}/").id
    try:
        d = reference_data(m, root)
        vehicle = identify(m, d, root, source.name, source.source)
    except VehicleError as err:
        raise VehicleError(f"{label}: {err}") from None
    bodies = subtree(m, root)
    vehicle_geoms = np.array(
        [g for g in range(m.ngeom) if m.geom_bodyid[g] in bodies and m.geom_contype[g] | m.geom_conaffinity[g]],
        dtype=int,
    )
    if len(vehicle_geoms) == 0:
        raise VehicleError(f"{label}: the vehicle has no collision geom (contype or conaffinity): clearance needs one")
    obstacle_geoms = np.array([m.geom(f"obstacle_{i}").id for i in range(spheres.count)], dtype=int)
    mocap = np.array([m.body_mocapid[m.geom_bodyid[g]] if moves[i] else -1 for i, g in enumerate(obstacle_geoms)],
                     dtype=int)  # fmt: skip
    com = np.asarray(vehicle.com)
    reach = {int(g): float(np.linalg.norm(d.geom_xpos[g] - com) + m.geom_rbound[g]) for g in vehicle_geoms}
    core = int(min(vehicle_geoms, key=lambda g: np.linalg.norm(d.geom_xpos[g] - com)))
    shapes = [
        {
            "type": mujoco.mjtGeom(int(m.geom_type[g])).name.removeprefix("mjGEOM_").lower(),
            "size": m.geom_size[g].tolist(),
            "pos": d.geom_xpos[g].tolist(),
            "quat": _quaternion(d.geom_xmat[g]).tolist(),
            "aabb": m.geom_aabb[g].tolist(),
        }
        for g in vehicle_geoms
    ]
    settings = {"timestep": timestep, "integrator": "RK4", **fluid, "replaced_from_vehicle_file": replaced}
    return Scene(
        arena, m, physics.data.ptr, vehicle, vehicle_geoms, obstacle_geoms, spheres, max(reach.values()), root,
        tuple(bodies), reach[core], settings, shapes, mocap,
    )  # fmt: skip


def _quaternion(xmat: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(xmat, dtype=float))
    return q
