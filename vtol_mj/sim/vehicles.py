"""Where a vehicle comes from: a preset (package data, ``vtol_mj/models``) or a user's MJCF file (``[vehicle] mjcf``).

A :class:`VehicleFile` names the MJCF, its free body and, for the ``realistic`` preset, the numbers
written into ``models/quadrotor.xml`` (:class:`Airframe`). :func:`load` reads it with
``dm_control.mjcf`` and refuses what cannot be flown with one line naming the file
(:class:`~vtol_mj.sim.identify.VehicleError`). Before dm_control or MuJoCo reads anything,
:func:`read_mjcf` checks the file and every file it names (included files, meshes, textures, height
fields, skins), as dm_control will find them, against :data:`MAX_MJCF_BYTES`, :data:`MAX_ELEMENTS`
and :data:`MAX_ASSET_BYTES`: a vehicle file cannot make the setup read without end (``/dev/zero``)
or run away. Everything the controller needs is then identified from the compiled scene
(:mod:`vtol_mj.sim.identify`); nothing is typed in twice.
"""

from __future__ import annotations

import math
import os
import re
import stat
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")  # vtol-mj never renders (headless machines)

import numpy as np
from dm_control import mjcf
from dm_control.mjcf import attribute, schema
from lxml import etree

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


#: Largest MJCF read for a vehicle [bytes]: the file and the files it includes, together (Menagerie's
#: vehicle files are a few kB).
MAX_MJCF_BYTES = 1 << 20
#: Most XML elements in them (with the points a ``<flexcomp>`` generates): dm_control names every
#: unnamed element in quadratic time (measured: 1000 geoms set up in 1.6 s, 5000 in 27 s, 150 000 in
#: more than 300 s).
MAX_ELEMENTS = 1000
#: Most asset data [bytes], together: each file an element names (or its pixels, 4 bytes each, for a
#: PNG, which MuJoCo decodes), and what MuJoCo generates (a builtin texture's pixels, a height field's
#: ``nrow x ncol``, a ``<numeric size>``). A real Menagerie vehicle's largest asset is a few MB.
MAX_ASSET_BYTES = 64 << 20
#: An XML parser that reads the file alone: no DTD, no entities, no network.
_PARSER = etree.XMLParser(resolve_entities=False, load_dtd=False, no_network=True)


def _mb(n: float) -> str:
    return f"{n / 2**20:.3g} MB"


def _regular_size(path: str) -> int:
    """Size [bytes] of the regular, non-empty file at ``path``; :class:`VehicleError` with the reason
    otherwise: missing, not a regular file (``/dev/zero``, a pipe, a folder), or empty (which a
    ``/proc`` file says it is, however much it gives)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise VehicleError("not found") from None
    except OSError as err:
        raise VehicleError(f"cannot read it ({err.strerror or err})") from None
    if not stat.S_ISREG(st.st_mode):
        raise VehicleError("not a regular file (vtol-mj reads regular files only)")
    if st.st_size == 0:
        raise VehicleError("empty")
    return st.st_size


def _pixels(path: str) -> int:
    """Width x height of a PNG file (its IHDR chunk), 0 for another format."""
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return 0
    return int.from_bytes(head[16:20], "big") * int.from_bytes(head[20:24], "big")


def _integers(text: str | None) -> list[int]:
    """An MJCF integer attribute's values (negative or malformed ones as 0: MuJoCo refuses those)."""
    out = []
    for word in (text or "").split():
        try:
            out.append(max(int(float(word)), 0))
        except (ValueError, OverflowError):
            out.append(0)
    return out or [0]


def _generated(element) -> tuple[int, int]:
    """What MuJoCo generates for an element besides its files: (bytes of data, points, counted as elements)."""
    a, tag = element.attrib, element.tag
    if tag == "texture" and a.get("builtin", "none") != "none":
        w, h = _integers(a.get("width"))[0], _integers(a.get("height"))[0]
        return 4 * (6 * w * w if a.get("type") in ("cube", "skybox") else w * h), 0
    if tag == "hfield" and not a.get("file"):
        return 4 * _integers(a.get("nrow"))[0] * _integers(a.get("ncol"))[0], 0
    if tag == "numeric":
        return 8 * _integers(a.get("size"))[0], 0
    if tag == "flexcomp":
        return 0, math.prod(_integers(a.get("count")))
    return 0, 0


class _Budget:
    """What a vehicle's files have used of :data:`MAX_MJCF_BYTES`, :data:`MAX_ELEMENTS` and
    :data:`MAX_ASSET_BYTES`; one line naming the place (``where``) and the limit when over."""

    def __init__(self) -> None:
        self.mjcf = self.elements = self.assets = 0

    def add(self, where: str, mjcf: int = 0, elements: int = 0, assets: int = 0) -> None:
        self.mjcf, self.elements, self.assets = self.mjcf + mjcf, self.elements + elements, self.assets + assets
        if self.mjcf > MAX_MJCF_BYTES:
            reason = f"{_mb(self.mjcf)} of MJCF with its includes, more than the {_mb(MAX_MJCF_BYTES)} vtol-mj reads"
        elif self.elements > MAX_ELEMENTS:
            reason = f"more than the {MAX_ELEMENTS} XML elements vtol-mj sets up"
        elif self.assets > MAX_ASSET_BYTES:
            reason = f"{_mb(self.assets)} of asset data in all, more than the {_mb(MAX_ASSET_BYTES)} vtol-mj reads"
        else:
            return
        raise VehicleError(f"{where}: {reason} for a vehicle" if where else f"{reason} for a vehicle")


def _asset_path(value: str, namespace: str | None, base: dict[str, str], model_dir: str) -> str:
    """Where dm_control reads an asset file: ``value`` below its namespace's base path (``meshdir``,
    ``texturedir``; ``assetdir`` for both), below the MJCF file's folder."""
    prefix = base.get(namespace or "") or (base.get("asset") if namespace in ("mesh", "texture") else None)
    relative = os.path.normpath(os.path.join(prefix, value)) if prefix else value
    return os.path.join(model_dir, relative) if model_dir else relative


def _checked(path: str, what: str) -> int:
    """:func:`_regular_size`, its reason prefixed with ``what`` (the element and attribute naming the file)."""
    try:
        return _regular_size(path)
    except VehicleError as err:
        raise VehicleError(f"{what}: {err}") from None


def _scan(path: str, budget: _Budget, including: tuple[str, ...] = ()) -> bytes:
    """The bytes of the MJCF file at ``path`` once it, the files it includes and every file its elements
    name passed ``budget``, each found where dm_control reads it: an ``<include>`` (a child of
    ``<mujoco>``) relative to the including file's folder, an asset below the ``meshdir``,
    ``texturedir`` or ``assetdir`` set so far in document order. A DOCTYPE is refused (dm_control's
    parser would read the entities it names). ``including``: the files that include this one; the
    vehicle file itself is named by the caller."""
    here = f"{path}: " if including else ""
    size = _regular_size(path)
    with open(path, "rb") as f:
        data = f.read(MAX_MJCF_BYTES + 1)  # no more than the budget, whatever the file says or became
    budget.add(here.removesuffix(": "), mjcf=max(size, len(data)))
    try:
        root = etree.fromstring(data, _PARSER)
    except etree.XMLSyntaxError as err:
        raise VehicleError(f"{here}not MJCF ({err})") from None
    if root.getroottree().docinfo.doctype:
        raise VehicleError(f"{here}a DOCTYPE (MJCF has none; vtol-mj reads no DTD or entity)")
    if not root.tag.startswith("mujoco"):
        return data  # dm_control refuses it before reading anything else
    model_dir = os.path.dirname(path)
    chain = {os.path.realpath(p) for p in (path, *including)}
    base: dict[str, str] = {}

    def line(element) -> str:
        return f"{path} line {element.sourceline}" if including else f"line {element.sourceline}"

    for include in root.findall("include"):
        budget.add(line(include), elements=1)
        if include.get("file"):  # dm_control refuses an include without one
            target = os.path.join(model_dir, include.get("file"))
            what = f"{line(include)}: <include file> {target}"
            if os.path.realpath(target) in chain:
                raise VehicleError(f"{what}: includes itself")
            _checked(target, what)
            _scan(target, budget, (*including, path))

    def walk(xml, spec) -> None:
        for child in xml:
            child_spec = spec.children.get(child.tag) if isinstance(child.tag, str) else None
            if child_spec is None or (xml is root and child.tag == "include"):
                continue  # a comment, an include (read above), or an element dm_control refuses
            generated, points = _generated(child)
            budget.add(f"{line(child)}: <{child.tag}>", elements=1 + points, assets=generated)
            for attr, value in child.attrib.items():
                kind = child_spec.attributes.get(attr)
                if kind is None or not value:
                    continue
                if kind.type is attribute.BasePath:
                    base[kind.other_kwargs["path_namespace"]] = value
                elif kind.type is attribute.File:
                    file = _asset_path(value, kind.other_kwargs["path_namespace"], base, model_dir)
                    what = f"{line(child)}: <{child.tag} {attr}> {file}"
                    budget.add(what, assets=max(_checked(file, what), 4 * _pixels(file)))
            walk(child, child_spec)

    walk(root, schema.MUJOCO)
    return data


def read_mjcf(path: Path) -> bytes:
    """The vehicle file's bytes (for ``dm_control.mjcf.from_xml_string``), once it and every file it names
    passed the checks of :func:`_scan`; :class:`VehicleError` naming the file, the line and the limit."""
    return _scan(str(path), _Budget())


def _free_bodies(model: mjcf.RootElement) -> list:
    return [b for b in model.worldbody.body if b.freejoint is not None or any(j.type == "free" for j in b.joint)]


def load(vf: VehicleFile) -> tuple[mjcf.RootElement, str]:
    """The vehicle's MJCF element (airframe written in) and the name of its free body.

    Raises :class:`VehicleError` naming the file: missing or unreadable, not MJCF, no free body or
    several without ``vehicle.body``, or a body of that name that is not free."""
    label = f"vehicle.mjcf: {vf.path}"
    if not vf.path.exists():
        raise VehicleError(f"{label}: no such file")
    try:
        text = read_mjcf(vf.path)
    except VehicleError as err:
        raise VehicleError(f"{label}: {err}") from None
    try:
        model = mjcf.from_xml_string(text, model_dir=os.path.dirname(str(vf.path)))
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


#: dm_control's advice, on MuJoCo's compile errors, to run again with a flag vtol-mj does not have.
_DM_CONTROL_ADVICE = "run again with --pymjcf_debug"


def reason_of(err: Exception) -> str:
    """The reason in a few words: a missing asset file by its path; for MuJoCo's compiler (through
    dm_control) its message and the element it names, without dm_control's advice on its own
    ``--pymjcf_debug`` flag and the line numbers of the XML dm_control generated; else the error's
    first line."""
    missing = re.search(r"No such file or directory: '([^']+)'", str(err))
    if missing:
        return f"asset file {missing.group(1)} not found"
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if lines and _DM_CONTROL_ADVICE in lines[0]:
        lines = [line.removeprefix("Error: ") for line in lines[1:]] or ["MuJoCo gave no reason"]
        name = next((m.group(1) for line in lines if (m := re.match(r"Element name '([^']*)'", line))), "")
        _, prefix, own = name.rpartition("/")  # an attached model's names carry its prefix; its frame is ''
        element = repr(own) if own else "the vehicle's free body" if prefix else ""
        return (lines[0] + (f" ({element})" if element else ""))[:200]
    return (lines[0] if lines else type(err).__name__)[:200]
