"""The channels of a run's MCAP log, named once: topics, schemas, and how a sample is packed.

Channels of ``DIR/run.mcap`` (log time = simulated time):

=====================  =========================  ==========================================
topic                  schema                     rate and content
=====================  =========================  ==========================================
``/vehicle/pose``      ``foxglove.PoseInFrame``   every physics step: the vehicle body's frame
                                                  (origin and attitude; :data:`POSE_METADATA`)
``/scene/obstacles``   ``foxglove.SceneUpdate``   at t = 0: spheres (real and
                                                  constrained radius), start and goal; with a
                                                  moving obstacle, again at every MPC sample
                                                  (the spheres where they are then)
``/mpc/plan``          ``foxglove.SceneUpdate``   every MPC sample: the predicted path
``/vtol/control``      ``vtol_mj.ControlSample``  every MPC sample: the full controller record
                       (JSON Schema)              and the sample's physics steps (controls,
                                                  contacts)
``/vtol/run``          ``vtol_mj.RunEvent``       ``begin`` at t = 0 (geometry), ``end`` at the
                       (JSON Schema)              last step (timing, reason, summary)
=====================  =========================  ==========================================

Metadata records: ``scenario`` (the file's text), ``config`` (the resolved configuration),
``versions`` (packages), ``run`` (git commit, seed, recording id).

:class:`McapRecorder` streams a run to a writer process (serialization there costs the
closed loop almost nothing); the writer ignores SIGINT/SIGTERM and always finalizes the file
when the run ends, however it ends (or when the run's process dies). The ``.rrd`` is then
made by the writer from the same records: opened when the run begins (:class:`RrdFile`),
finished when it ends — the code ``vtol-mj replay`` runs on a finished MCAP, so an old log
gives the same recording.
"""

from __future__ import annotations

import math
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from ..sim.trace import FALLBACK_KINDS, REJECTIONS


def obstacle_motion(begin: dict[str, Any]):
    """The obstacles' motions of a begin record (:class:`vtol_mj.model.motion.Obstacles`), from its
    ``obstacle_motions`` (one ``{times, points, velocity}`` per obstacle, written only when one moves), or None
    (every obstacle static: a log before moving obstacles, or a static scene)."""
    motions = begin.get("obstacle_motions")
    if not motions:
        return None
    from ..model.motion import Motion, Obstacles

    return Obstacles(
        tuple(Motion(np.asarray(m["times"], float).reshape(-1), np.asarray(m["points"], float).reshape(-1, 3),
                     np.asarray(m["velocity"], float).reshape(3)) for m in motions),
        np.asarray(begin["obstacle_radii"], dtype=float),
    )  # fmt: skip


def obstacle_positions(begin: dict[str, Any], steps: int) -> np.ndarray:
    """Every obstacle's centre after each of the first ``steps`` physics steps (steps, o, 3), from the begin record
    (its motions, or its static centres): what the plant moved them to, the same function of the same times
    (MuJoCo's clock, ``t += timestep`` step by step: the log's nanosecond stamps would round them)."""
    centres = np.asarray(begin["obstacle_centers"], dtype=float).reshape(-1, 3)
    motion = obstacle_motion(begin)
    if motion is None:
        return np.broadcast_to(centres, (steps, *centres.shape)).copy()
    times = np.cumsum(np.full(steps, float(begin["timestep"])))
    return motion.centres(times).reshape(steps, -1, 3)


POSE, OBSTACLES, PLAN, CONTROL, RUN = "/vehicle/pose", "/scene/obstacles", "/mpc/plan", "/vtol/control", "/vtol/run"
FRAME = "world"
#: What ``/vehicle/pose`` holds, in its channel's metadata: the pose of the vehicle body's own frame (the
#: MJCF body that carries the free joint; a model of the vehicle file alone has it as its free joint's
#: ``qpos``), not its centre of mass, which lies at ``com`` (begin record) in that frame.
POSE_METADATA = {"pose_of": "vehicle body frame (the free joint's qpos)", "center_of_mass": "begin record: com"}
#: The packages whose versions a log and a benchmark record (fatrop and IPOPT come with casadi).
PACKAGES = (
    "mujoco",
    "dm-control",
    "numpy",
    "scipy",
    "casadi",
    "osqp",
    "daqp",
    "mcap",
    "mcap-protobuf-support",
    "foxglove-schemas-protobuf",
    "rerun-sdk",
    "pydantic",
    "vtol-mj",
)

#: JSON Schemas of the two typed channels (MCAP ``jsonschema`` encoding).
CONTROL_SCHEMA = {
    "title": "vtol_mj.ControlSample",
    "description": "One MPC sample of the MPC-CBF-DFL cascade and the physics steps it covered.",
    "type": "object",
    "properties": {
        "k": {"type": "integer"},
        "t": {"type": "number", "description": "sample time [s]"},
        "xbar": {"type": "array", "items": {"type": "number"}, "description": "true extended state (14)"},
        "z": {"type": "array", "items": {"type": "number"}, "description": "z = Phi(xbar) read by the MPC (14)"},
        "v": {"type": "array", "items": {"type": "number"}, "description": "MPC input, held over the sample (4)"},
        "u": {
            "type": "array",
            "items": {"type": "number"},
            "description": "wrench about the centre of mass: thrust [N], torque [N m] (4)",
        },
        "center_clearance": {"type": "array", "items": {"type": "number"}, "description": "per obstacle [m]"},
        "geometric_clearance": {"type": "array", "items": {"type": "number"}, "description": "per obstacle [m]"},
        "margin": {"type": "array", "items": {"type": "number"}, "description": "first-stage safety margin [m^2]"},
        "slack": {"type": "array", "items": {"type": "number"}, "description": "max slack over the horizon [m]"},
        "constrained_radius": {
            "type": "array",
            "items": {"type": "number"},
            "description": "per obstacle, the radius constrained at the sample's stage 0 (inflation, chance) [m]",
        },
        "violation": {"type": "number"},
        "prediction_error": {"type": ["number", "null"]},
        "ok": {"type": "boolean"},
        "used_slack": {"type": "boolean"},
        "budget_cut": {"type": "boolean", "description": "the solver stopped iterating at its wall-time budget"},
        "status": {"type": "string"},
        "fallback": {
            "type": "string",
            "enum": ["", *FALLBACK_KINDS],
            "description": "what replaced the solver's plan: nothing, the exact solve, or the fallback chain",
        },
        "rejected": {
            "type": "string",
            "enum": ["", *REJECTIONS],
            "description": "why the fallback chain replaced the solver's plan",
        },
        "error": {"type": "string", "description": "what a user's controller raised or returned instead of its output"},
        "traceback": {"type": "string", "description": "that error's traceback, where it is first seen"},
        "terminal_cbf": {"type": "boolean", "description": "Theorem 1's terminal CBF condition held"},
        "iterations": {"type": "integer"},
        "qp_iterations": {"type": "integer"},
        "solve_time": {"type": "number", "description": "[s]"},
        "qp_time": {
            "type": ["number", "null"],
            "description": "[s] of solve_time in QP solves (the fast path's; null where not measured)",
        },
        "step_time": {"type": "number", "description": "[s]"},
        "physics_time": {
            "type": ["number", "null"],
            "description": "[s] of the sample's physics steps, the DFL law excluded (null: a log before it)",
        },
        "physics_ctrl": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "physics_contacts": {"type": "array", "items": {"type": "integer"}},
    },
}
RUN_SCHEMA = {
    "title": "vtol_mj.RunEvent",
    "description": "Begin and end of a run.",
    "type": "object",
    "properties": {"event": {"type": "string", "enum": ["begin", "end"]}},
}


def to_ns(t: float) -> int:
    return int(round(t * 1e9))


def tolist(x):
    """orjson's fallback: arrays it does not take directly (not C-contiguous) as lists."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def plain(x):
    """JSON-ready: arrays to lists, non-finite floats to null."""
    if isinstance(x, np.ndarray):
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            return plain(x.tolist())
        return x.tolist()
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def strict_json(data: Any, **options: Any) -> str:
    """``data`` as strict JSON text: a non-finite float is null (never ``NaN`` or ``Infinity``, which JSON has
    not), arrays are lists (:func:`plain`); ``options`` as ``json.dumps`` takes them."""
    import json

    return json.dumps(plain(data), allow_nan=False, **options)


def write_json(path: Path, data: Any) -> None:
    """``data`` as indented strict JSON (:func:`strict_json`) in ``path``, atomically: written to a temporary beside
    it (``tempfile.mkstemp``, ``.NAME.XXXXXXXX``) and renamed, so never a half-written file and no temporary left
    on failure (a full disk); mode 0644, like the logs."""
    import os
    import tempfile

    text = strict_json(data, indent=2) + "\n"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def versions() -> dict[str, str]:
    """Python's version and each of :data:`PACKAGES`' ("not installed" if it is not)."""
    out = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


#: Control-rate float fields of a sample, in packing order, with their width (o: per obstacle).
FLOATS = (
    ("t", 1),
    ("xbar", 14),
    ("z", 14),
    ("v", 4),
    ("u", 4),
    ("center_clearance", "o"),
    ("geometric_clearance", "o"),
    ("margin", "o"),
    ("slack", "o"),
    ("violation", 1),
    ("prediction_error", 1),
    ("solve_time", 1),
    ("qp_time", 1),
    ("step_time", 1),
    ("physics_time", 1),
    ("constrained_radius", "o"),
)
#: Per-obstacle :data:`FLOATS` added since logs were first written, read from an older log as the begin record's
#: field named here (``constrained_radius``: the static ``constrained_radii``).
ADDED_FLOATS = {"constrained_radius": "constrained_radii"}


#: Control-rate fields that are not floats, in packing order, with the type each is logged as.
FIELDS = (("ok", bool), ("used_slack", bool), ("terminal_cbf", bool), ("status", str), ("iterations", int),
          ("qp_iterations", int), ("fallback", str), ("rejected", str), ("error", str), ("traceback", str),
          ("budget_cut", bool))  # fmt: skip


def unpack(packed: tuple, o: int, nu: int) -> list[dict[str, Any]]:
    """The records of a batch of samples from :meth:`McapRecorder.sample`'s packed form (``o`` obstacles, ``nu``
    actuators): the float64 bytes of the samples' :data:`FLOATS` rows, of their physics steps' rows (time, pose,
    controls, contacts) and of their plans' positions, each sample's number of physics steps, then each sample's
    index and :data:`FIELDS`."""
    floats, physics, plans = (np.frombuffer(b, dtype=np.float64) for b in packed[:3])
    counts, flags = packed[3], packed[4]
    floats, physics = floats.reshape(len(counts), -1), physics.reshape(-1, 1 + 7 + nu + 1)
    plans = plans.reshape(len(counts), -1, 3)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    out = []
    for row, plan, (k, *fields), a, b in zip(floats, plans, flags, bounds[:-1], bounds[1:]):
        rec: dict[str, Any] = {"k": k}
        at = 0
        for name, width in FLOATS:
            n = o if width == "o" else int(width)
            rec[name] = row[at] if width == 1 else row[at : at + n]
            at += n
        rec.update(zip((name for name, _ in FIELDS), fields))
        steps = physics[a:b]
        rec.update(plan=plan, physics_t=steps[:, 0], physics_pose=steps[:, 1:8], physics_ctrl=steps[:, 8:-1],
                   physics_contacts=steps[:, -1].astype(int))  # fmt: skip
        out.append(rec)
    return out
