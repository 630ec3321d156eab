"""Where a vehicle comes from: a preset (package data, ``vtol_mj/models``) or a user's MJCF file (``[vehicle] mjcf``).

A :class:`VehicleFile` names the MJCF, its free body and, for the ``realistic`` preset, the numbers
written into ``models/quadrotor.xml`` (:class:`Airframe`). :func:`load` reads it with
``dm_control.mjcf`` and refuses what cannot be flown with one line naming the file
(:class:`~vtol_mj.sim.identify.VehicleError`). Everything the controller needs is then identified
from the compiled scene (:mod:`vtol_mj.sim.identify`); nothing is typed in twice.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")  # vtol-mj never renders (headless machines)

import numpy as np
from dm_control import mjcf

from .identify import VehicleError

#: The presets' MJCF models: package data (``vtol_mj/models``, also ``models/`` in a checkout).
MODELS = Path(str(resources.files("vtol_mj") / "models"))
#: Rotors of ``models/quadrotor.xml`` (front-left, rear-left, rear-right, front-right).
ROTORS = ("fl", "rl", "rr", "fr")
#: Its wrench-set actuators: u1 (thrust), u2, u3, u4 (torque / arm length).
WRENCH_SET = ("thrust", "roll", "pitch", "yaw")


@dataclass(frozen=True)
class Airframe:
    """Numbers written into ``models/quadrotor.xml`` (its wrench set at the centre of mass): mass [kg],
    arm length d [m] (the torque gears), principal inertia [kg m^2], thrust range [N], the ranges of
    u2..u4 [N] (torque = d u_i), rotor radius [m]."""

    mass: float
    arm_length: float
    inertia: tuple[float, float, float]
    thrust_range: tuple[float, float]
    torque_input_range: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    rotor_radius: float


@dataclass(frozen=True)
class VehicleFile:
    """An MJCF vehicle: the file, its free body (None: the file's only one), the name it is reported by,
    where its numbers come from, and (``realistic``) the airframe written into it."""

    path: Path
    body: str | None
    name: str
    source: str
    airframe: Airframe | None = None


# The paper prints no actuator limits: the model's thrust goes up to 4 m g, and its torque inputs are
# wide enough (tau = 0.3 m * 100 N = 30 N m) that the paper's large inertia can still tilt.
PRESETS: dict[str, VehicleFile] = {
    "paper": VehicleFile(
        MODELS / "quadrotor.xml",
        "base",
        "paper",
        "models/quadrotor.xml: Ali, Hashim, Shen, ACC 2024, Sec. V: m, d and Ix = Iy = Iz as printed; "
        "limits and rotor size are ours (the paper gives none).",
    ),
    "realistic": VehicleFile(
        MODELS / "quadrotor.xml",
        "base",
        "realistic",
        "First-principles estimate for a 0.7 kg, 0.3 m-arm X quadrotor with 10-inch propellers (point-mass "
        "motors, 4.5 N per rotor, 0.016 m drag ratio), written into models/quadrotor.xml.",
        Airframe(
            mass=0.7,
            arm_length=0.3,
            # X-frame with four 50 g motor+prop sets at d = 0.3 m: Ix = Iy = 4 m_r (d/sqrt2)^2
            # = 9.0e-3, Iz = 4 m_r d^2 = 1.8e-2, plus about 1e-3 from the hull and battery.
            inertia=(1.0e-2, 1.0e-2, 1.9e-2),
            # Four rotors of 4.5 N each (thrust-to-weight 2.6). Roll/pitch: one rotor pair's
            # full differential, |u| <= 4.5 N. Yaw: drag-to-thrust ratio 0.016 m on all four
            # rotors, |tau_z| <= 0.016 * 2 * 4.5 * 2 = 0.29 N m, u4 = tau_z / d <= 0.96 N.
            thrust_range=(0.0, 18.0),
            torque_input_range=((-4.5, 4.5), (-4.5, 4.5), (-0.96, 0.96)),
            rotor_radius=0.12,
        ),
    ),
    "x4": VehicleFile(
        MODELS / "x4.xml",
        "x4",
        "x4",
        "models/x4.xml: an X quadrotor with four rotor motors, mass and inertia from its parts (models/README.md).",
    ),
}


def user_file(mjcf_path: str, body: str | None, base_dir: str) -> VehicleFile:
    """A user's MJCF (``[vehicle] mjcf``, relative to the scenario file's folder ``base_dir``)."""
    path = Path(base_dir or ".") / mjcf_path
    return VehicleFile(path, body, path.name, f"{mjcf_path} (identified from the compiled model)")


def apply_airframe(model: mjcf.RootElement, a: Airframe) -> None:
    """Write an :class:`Airframe` into ``models/quadrotor.xml``: mass and inertia, each arm and rotor
    (collision geom and its visual twin) moved to the arm length along the arm's own direction in the
    file, the torque gears and the control ranges."""
    base = model.find("body", "base")
    base.inertial.mass = a.mass
    base.inertial.diaginertia = list(a.inertia)
    for name in ROTORS:
        for suffix in ("", "_visual"):
            arm = model.find("geom", f"arm_{name}{suffix}")
            direction = np.asarray(arm.fromto[3:5], dtype=float)
            tip = a.arm_length * direction / np.linalg.norm(direction)
            arm.fromto = [0, 0, 0, tip[0], tip[1], 0]
            rotor = model.find("geom", f"rotor_{name}{suffix}")
            rotor.pos = [tip[0], tip[1], rotor.pos[2]]
            rotor.size = [a.rotor_radius, rotor.dclass.geom.size[1] if rotor.size is None else rotor.size[1]]
    ranges = (a.thrust_range, *a.torque_input_range)
    for i, (name, rng) in enumerate(zip(WRENCH_SET, ranges)):
        act = model.find("actuator", name)
        act.ctrlrange = list(rng)
        if i > 0:
            gear = np.zeros(6)
            gear[2 + i] = a.arm_length
            act.gear = list(gear)


def _free_bodies(model: mjcf.RootElement) -> list:
    return [b for b in model.worldbody.body if b.freejoint is not None or any(j.type == "free" for j in b.joint)]


def load(vf: VehicleFile) -> tuple[mjcf.RootElement, str]:
    """The vehicle's MJCF element (airframe written in) and the name of its free body.

    Raises :class:`VehicleError` naming the file: missing or unreadable, not MJCF, no free body or
    several without ``vehicle.body``, or a body of that name that is not free."""
    label = f"vehicle.mjcf: {vf.path}"
    if not vf.path.is_file():
        raise VehicleError(f"{label}: no such file")
    try:
        model = mjcf.from_path(str(vf.path))
    except Exception as err:  # dm_control raises ValueError, KeyError, OSError, lxml errors alike
        raise VehicleError(f"{label}: cannot read it ({reason_of(err)})") from None
    free = _free_bodies(model)
    if vf.body is not None:
        chosen = [b for b in free if b.name == vf.body]
        if not chosen:
            names = ", ".join(repr(b.name) for b in free) or "none"
            raise VehicleError(f"{label}: no free body named {vf.body!r} (free bodies: {names})")
    elif len(free) != 1:
        if not free:
            raise VehicleError(f"{label}: no free joint: the vehicle must be a top-level body with <freejoint/>")
        names = ", ".join(repr(b.name) for b in free)
        raise VehicleError(f"{label}: {len(free)} free bodies ({names}): name the vehicle with vehicle.body")
    else:
        chosen = free
    body = chosen[0]
    if body.name is None:
        body.name = "vehicle"
    if vf.airframe is not None:
        apply_airframe(model, vf.airframe)
    return model, body.name


def reason_of(err: Exception) -> str:
    """The reason in a few words: a missing asset file by its path, else the error's first line."""
    missing = re.search(r"No such file or directory: '([^']+)'", str(err))
    if missing:
        return f"asset file {missing.group(1)} not found"
    text = str(err).strip().splitlines()
    return (text[0] if text else type(err).__name__)[:200]
