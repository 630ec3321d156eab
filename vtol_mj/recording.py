"""Run logs: MCAP is the log of record; the Rerun recording is built from it.

Channels of ``DIR/run.mcap`` (log time = simulated time):

=====================  =========================  ==========================================
topic                  schema                     rate and content
=====================  =========================  ==========================================
``/vehicle/pose``      ``foxglove.PoseInFrame``   every physics step: CoM position, attitude
``/scene/obstacles``   ``foxglove.SceneUpdate``   once at t = 0: spheres (real and
                                                  constrained radius), start and goal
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

import fcntl
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import uuid
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from .trace import FALLBACK_KINDS, Recorder, Trace

POSE, OBSTACLES, PLAN, CONTROL, RUN = "/vehicle/pose", "/scene/obstacles", "/mpc/plan", "/vtol/control", "/vtol/run"
FRAME = "world"
PACKAGES = ("mujoco", "dm-control", "numpy", "scipy", "casadi", "osqp", "mcap", "mcap-protobuf-support",
            "foxglove-schemas-protobuf", "rerun-sdk", "pydantic", "vtol-mj")

#: JSON Schemas of the two typed channels (MCAP ``jsonschema`` encoding).
CONTROL_SCHEMA = {
    "title": "vtol_mj.ControlSample",
    "description": "One MPC sample of the MPC-CBF-DFL cascade and the physics steps it covered.",
    "type": "object",
    "properties": {
        "k": {"type": "integer"}, "t": {"type": "number", "description": "sample time [s]"},
        "xbar": {"type": "array", "items": {"type": "number"}, "description": "true extended state (14)"},
        "z": {"type": "array", "items": {"type": "number"}, "description": "z = Phi(xbar) read by the MPC (14)"},
        "v": {"type": "array", "items": {"type": "number"}, "description": "MPC input, held over the sample (4)"},
        "u": {"type": "array", "items": {"type": "number"}, "description": "thrust [N], u2..u4 [N] (4)"},
        "center_clearance": {"type": "array", "items": {"type": "number"}, "description": "per obstacle [m]"},
        "geometric_clearance": {"type": "array", "items": {"type": "number"}, "description": "per obstacle [m]"},
        "margin": {"type": "array", "items": {"type": "number"}, "description": "first-stage safety margin [m^2]"},
        "slack": {"type": "array", "items": {"type": "number"}, "description": "max slack over the horizon [m]"},
        "violation": {"type": "number"}, "prediction_error": {"type": ["number", "null"]},
        "ok": {"type": "boolean"}, "used_slack": {"type": "boolean"}, "status": {"type": "string"},
        "fallback": {"type": "string", "enum": ["", *FALLBACK_KINDS],
                     "description": "what replaced the solver's plan: nothing, the exact solve, or the fallback chain"},
        "terminal_cbf": {"type": "boolean", "description": "Theorem 1's terminal CBF condition held"},
        "iterations": {"type": "integer"}, "qp_iterations": {"type": "integer"},
        "solve_time": {"type": "number", "description": "[s]"}, "step_time": {"type": "number", "description": "[s]"},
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


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _tolist(x):
    """orjson's fallback: arrays it does not take directly (not C-contiguous) as lists."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def _plain(x):
    """JSON-ready: arrays to lists, non-finite floats to null."""
    if isinstance(x, np.ndarray):
        if x.dtype.kind == "f" and not np.isfinite(x).all():
            return _plain(x.tolist())
        return x.tolist()
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# -- writing ---------------------------------------------------------------------------------------
#: Control-rate float fields of a sample, in packing order, with their width (o: per obstacle).
_FLOATS = (("t", 1), ("xbar", 14), ("z", 14), ("v", 4), ("u", 4), ("center_clearance", "o"),
           ("geometric_clearance", "o"), ("margin", "o"), ("slack", "o"), ("violation", 1),
           ("prediction_error", 1), ("solve_time", 1), ("step_time", 1))


def _unpack(packed: tuple, o: int) -> dict[str, Any]:
    """The record of one sample from :meth:`McapRecorder.sample`'s packed form."""
    floats, physics, plan, (k, ok, used_slack, terminal_cbf, status, iterations, qp_iterations, fallback) = packed
    rec: dict[str, Any] = {"k": k}
    at = 0
    for name, width in _FLOATS:
        n = o if width == "o" else width
        rec[name] = floats[at] if width == 1 else floats[at : at + n]
        at += n
    rec.update(ok=ok, used_slack=used_slack, fallback=fallback, terminal_cbf=terminal_cbf, status=status,
               iterations=iterations,
               qp_iterations=qp_iterations, plan=plan, physics_t=physics[:, 0], physics_pose=physics[:, 1:8],
               physics_ctrl=physics[:, 8:12], physics_contacts=physics[:, 12].astype(int))
    return rec


class _McapFile:
    """The MCAP writer proper (runs in the writer process)."""

    def __init__(self, path: Path, begin: dict[str, Any]):
        from mcap.writer import CompressionType, Writer
        from mcap_protobuf.schema import register_schema
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        self._file = open(path, "wb")
        self.w = Writer(self._file, compression=CompressionType.ZSTD)
        self.w.start(profile="", library="vtol-mj")
        self._pose_msg = PoseInFrame(frame_id=FRAME)
        self._SceneUpdate = SceneUpdate
        pose_schema = register_schema(self.w, PoseInFrame)
        scene_schema = register_schema(self.w, SceneUpdate)

        def json_channel(topic, schema):
            sid = self.w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            return self.w.register_channel(topic, "json", sid)

        self.ch = {
            POSE: self.w.register_channel(POSE, "protobuf", pose_schema),
            OBSTACLES: self.w.register_channel(OBSTACLES, "protobuf", scene_schema),
            PLAN: self.w.register_channel(PLAN, "protobuf", scene_schema),
            CONTROL: json_channel(CONTROL, CONTROL_SCHEMA),
            RUN: json_channel(RUN, RUN_SCHEMA),
        }
        meta = {**begin["metadata"], "versions": _versions()}
        meta["run"] = {**meta["run"], "git_commit": _git_commit()}
        for name, data in meta.items():
            self.w.add_metadata(name, data)
        self._json(RUN, 0.0, {"event": "begin", **begin["event"]})
        self._obstacles(begin["event"])

    def _add(self, topic: str, t: float, data: bytes) -> None:
        ns = _ns(t)
        self.w.add_message(self.ch[topic], log_time=ns, data=data, publish_time=ns)

    def _json(self, topic: str, t: float, record: dict) -> dict:
        """Log ``record`` as JSON (orjson: arrays as lists, non-finite numbers as null); returns it."""
        self._add(topic, t, orjson.dumps(record, option=orjson.OPT_SERIALIZE_NUMPY, default=_tolist))
        return record

    def _obstacles(self, ev: dict) -> None:
        msg = self._SceneUpdate()
        ent = msg.entities.add(id="obstacles", frame_id=FRAME)
        for c, r, rc in zip(ev["obstacle_centers"], ev["obstacle_radii"], ev["constrained_radii"]):
            for radius, alpha in ((r, 0.8), (rc, 0.15)):
                s = ent.spheres.add()
                s.pose.position.x, s.pose.position.y, s.pose.position.z = c
                s.pose.orientation.w = 1.0
                s.size.x = s.size.y = s.size.z = 2.0 * radius
                s.color.r, s.color.g, s.color.b, s.color.a = 0.85, 0.3, 0.2, alpha
        for p, (r, g, b) in ((ev["goal"], (0.2, 0.8, 0.3)), (ev["start_pose"][:3], (0.3, 0.5, 0.9))):
            s = ent.spheres.add()
            s.pose.position.x, s.pose.position.y, s.pose.position.z = p
            s.pose.orientation.w = 1.0
            s.size.x = s.size.y = s.size.z = 0.15
            s.color.r, s.color.g, s.color.b, s.color.a = r, g, b, 1.0
        self._add(OBSTACLES, 0.0, msg.SerializeToString())

    def sample(self, rec: dict) -> None:
        m = self._pose_msg
        stamp, position, q, channel = m.timestamp, m.pose.position, m.pose.orientation, self.ch[POSE]
        times = np.round(rec.pop("physics_t") * 1e9).astype(np.int64).tolist()
        for ns, p in zip(times, rec.pop("physics_pose").tolist()):  # plain floats: set fastest
            stamp.seconds, stamp.nanos = divmod(ns, 1_000_000_000)
            position.x, position.y, position.z, q.w, q.x, q.y, q.z = p
            self.w.add_message(channel, log_time=ns, data=m.SerializeToString(), publish_time=ns)
        plan = self._SceneUpdate()
        line = plan.entities.add(id="plan", frame_id=FRAME).lines.add(type=0, thickness=0.03, scale_invariant=False)
        line.pose.orientation.w = 1.0
        line.color.r, line.color.g, line.color.b, line.color.a = 0.2, 0.6, 1.0, 1.0
        for p in rec.pop("plan"):
            line.points.add(x=float(p[0]), y=float(p[1]), z=float(p[2]))
        plan.entities[0].timestamp.seconds, plan.entities[0].timestamp.nanos = divmod(_ns(rec["t"]), 1_000_000_000)
        self._add(PLAN, rec["t"], plan.SerializeToString())
        return self._json(CONTROL, rec["t"], rec)

    def end(self, t: float, record: dict) -> None:
        self._json(RUN, t, {"event": "end", **record})
        self.w.finish()
        self._file.close()


def _writer_main(mcap_path: str, rrd_path: str | None) -> None:
    """Writer process: the MCAP from the stream on stdin, and the .rrd from the same records.

    Messages are pickled ``(kind, payload)`` pairs: ``begin``, ``sample`` ..., ``end``. The
    recording is opened at ``begin`` (Rerun's import and first calls run while the run does)
    and finished from the collected samples at the end. The outcome (an error string or None)
    is pickled to stdout when both files are done.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run decides when to stop; we always finalize
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    stream = sys.stdin.buffer
    f, rrd, begin, end, records, t_phys, poses, plans = None, None, None, None, [], [], [], []
    error = rrd_error = None
    try:
        while True:
            try:
                kind, payload = pickle.load(stream)
            except EOFError:
                break
            if kind == "begin":
                begin = payload
                f = _McapFile(Path(mcap_path), payload)
                if rrd_path is not None:
                    try:
                        rrd = RrdFile(begin["event"], rrd_path)
                    except Exception as err:  # noqa: BLE001 - the MCAP goes on without it
                        rrd_error = f"rerun recording: {type(err).__name__}: {err}"
            elif kind == "sample":
                payload = _unpack(payload, len(begin["event"]["obstacle_radii"]))
                t_phys.append(payload["physics_t"])
                poses.append(payload["physics_pose"])
                plans.append(payload["plan"])
                records.append(f.sample(payload))
            elif kind == "end":
                end = payload
                break
    except Exception as err:  # noqa: BLE001 - keep what was written, finalize, report
        error = f"log writer: {type(err).__name__}: {err}"
    finally:
        if f is not None:
            f.end(float(t_phys[-1][-1]) if t_phys and len(t_phys[-1]) else 0.0,
                  end or {"reason": "the run's process ended without an end record"})
    if rrd is not None:
        try:
            if error is not None:
                raise RuntimeError("the log is incomplete")
            rrd.finish(_trace(begin["event"], records, np.concatenate(t_phys) if t_phys else np.zeros(0),
                              np.concatenate(poses) if poses else np.zeros((0, 7)), np.array(plans)))
        except Exception as err:  # noqa: BLE001
            rrd_error = f"rerun recording: {type(err).__name__}: {err}"
            rrd.discard()
    error = error or rrd_error
    pickle.dump(error, sys.stdout.buffer)
    sys.stdout.buffer.flush()
    # Both files are closed: skip the interpreter's teardown (Rerun's runtime and atexit hooks
    # cost the run's tail tens of milliseconds, measured).
    os._exit(0)


class McapRecorder(Recorder):
    """Records a run to ``directory/run.mcap`` (and ``run.rrd`` unless ``rrd=False``).

    The files are written by a separate Python process (``python -m vtol_mj.recording``) fed
    through a pipe, so serialization runs on another core. The run never waits for the writer
    (e.g. while it is still importing): the pipe is non-blocking and what it cannot take yet is
    kept and sent at the next sample (a feeder thread instead cost the loop 15 %, measured: its
    wake-ups hand the GIL back and forth every sample). A failing writer never stops the run:
    the error is kept in :attr:`error`.
    """

    def __init__(self, directory: str | Path, *, rrd: bool = True):
        self.directory = Path(directory)
        self.mcap_path = self.directory / "run.mcap"
        self.rrd_path = self.directory / "run.rrd" if rrd else None
        self.recording_id = str(uuid.uuid4())
        self.error: str | None = None
        cmd = [sys.executable, "-m", "vtol_mj.recording", str(self.mcap_path)]
        if rrd:
            cmd.append(str(self.rrd_path))
        # One BLAS thread: the writer does no linear algebra, and NumPy's thread pool start-up is CPU
        # taken from the run.
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True,
                                      env=env)
        self._fd = self._proc.stdin.fileno()
        if hasattr(fcntl, "F_SETPIPE_SZ"):  # Linux: a larger pipe (1 MiB: about 300 samples) is written less often
            try:
                fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, 1 << 20)
            except OSError:
                pass
        os.set_blocking(self._fd, False)
        self._backlog = bytearray()

    def _push(self) -> None:
        """Write as much of the backlog as the pipe takes now."""
        try:
            while self._backlog:
                del self._backlog[: os.write(self._fd, self._backlog)]
        except BlockingIOError:
            pass
        except OSError as err:
            self.error = self.error or f"the log writer stopped ({err})"
            self._backlog.clear()

    def _send(self, kind: str, payload) -> None:
        if self.error is None:
            self._backlog += pickle.dumps((kind, payload), protocol=pickle.HIGHEST_PROTOCOL)
            self._push()

    def begin(self, info: dict[str, Any]) -> None:
        sc = info["scenario"]
        vehicle = info["vehicle"]
        event = {
            "recording_id": self.recording_id,
            "obstacle_centers": sc.spheres.centers, "obstacle_radii": sc.spheres.radii,
            "constrained_radii": info["constrained"].radii, "inflation": info["inflation"],
            "bounding_radius": info["scene"].bounding_radius, "goal": list(sc.goal.position),
            "start_pose": info["start_pose"], "ctrl_range": info["ctrl_range"],
            "arm_length": vehicle.arm_length, "rotor_radius": vehicle.rotor_radius,
            "samples": info["samples"], "substeps": info["substeps"], "timestep": sc.physics.timestep,
        }
        meta = {  # the writer adds "versions" and the git commit (same environment, off the run's core)
            "scenario": {"name": sc.name, "text": sc.source_text},
            "config": {"json": json.dumps(sc.config())},
            "run": {"seed": str(sc.noise.seed), "recording_id": self.recording_id,
                    "threads": json.dumps(info.get("threads", []))},
        }
        self._send("begin", {"metadata": meta, "event": _plain(event)})

    def sample(self, trace: Trace, k: int, steps: slice) -> None:
        # Packed into three arrays and a tuple: pickling a few arrays costs far less than twenty.
        floats = np.concatenate([np.atleast_1d(getattr(trace, name)[k]) for name, _ in _FLOATS])
        physics = np.column_stack([trace.t_physics[steps], trace.pose[steps], trace.ctrl[steps], trace.contacts[steps]])
        flags = (k, bool(trace.ok[k]), bool(trace.used_slack[k]), bool(trace.terminal_cbf[k]), trace.status[k],
                 int(trace.iterations[k]), int(trace.qp_iterations[k]), str(trace.fallback[k]))
        self._send("sample", (floats, physics, trace.plan_position[k], flags))

    def end(self, summary: dict[str, Any]) -> None:
        self._send("end", {"reason": summary["reason"], "setup_time_s": summary["setup_time_s"],
                           "wall_time_s": summary["wall_time_s"], "summary": summary})
        self.close()

    def close(self) -> None:
        """Send what is left, then wait for the writer to finish both files (once)."""
        if self._proc.returncode is not None:
            return
        try:
            os.set_blocking(self._fd, True)
            self._push()
            out, _ = self._proc.communicate(timeout=600)
            error = pickle.loads(out) if out else "the log writer ended without a report"
        except (subprocess.TimeoutExpired, pickle.UnpicklingError, EOFError) as err:
            self._proc.kill()
            error = f"the log writer did not finish ({type(err).__name__})"
        except OSError as err:  # the pipe is already closed (close() called twice) or broken
            error = f"the log writer stopped ({err})"
        self.error = self.error or error


# -- reading ---------------------------------------------------------------------------------------
@dataclass
class RunLog:
    """A run read back from its MCAP: the scenario, the begin and end records, the trace."""

    scenario: Any  # vtol_mj.scenario.Scenario
    begin: dict[str, Any]
    end: dict[str, Any] | None
    trace: Trace
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int]


class LogError(ValueError):
    """The file is not a readable vtol-mj run log."""


def read_log(path: str | Path) -> RunLog:
    """Decode every channel of a run's MCAP into a :class:`RunLog`."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = Path(path)
    begin, end, records, t_phys, poses, plans = None, None, [], [], [], []
    counts: dict[str, int] = {}
    meta: dict[str, dict[str, str]] = {}
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for record in reader.iter_metadata():
                meta[record.name] = dict(record.metadata)
            f.seek(0)
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
                if channel.topic == POSE:
                    pose = _decode_pose(message.data)
                    t_phys.append(message.log_time / 1e9)
                    poses.append(pose)
                elif channel.topic == CONTROL:
                    records.append(json.loads(message.data))
                elif channel.topic == PLAN:
                    plans.append(_decode_plan(message.data))
                elif channel.topic == RUN:
                    ev = json.loads(message.data)
                    if ev["event"] == "begin":
                        begin = ev
                    else:
                        end = ev
    except (OSError, McapError, ValueError, KeyError) as err:
        raise LogError(f"{path}: not a readable run log ({type(err).__name__}: {err})") from None
    if begin is None or "config" not in meta or "scenario" not in meta:
        raise LogError(f"{path}: not a vtol-mj run log (no begin record or configuration)")
    from .scenario import from_dict

    sc = from_dict(json.loads(meta["config"]["json"]), f"{path}: config", meta["scenario"].get("text", ""))
    try:
        trace = _trace(begin, records, np.array(t_phys), np.array(poses).reshape(-1, 7), np.array(plans))
    except (KeyError, TypeError, ValueError) as err:
        raise LogError(f"{path}: a control record lacks a field this version reads ({err})") from None
    return RunLog(sc, begin, end, trace, meta, counts)


def _decode_pose(data: bytes) -> np.ndarray:
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    m = PoseInFrame.FromString(data)
    p, q = m.pose.position, m.pose.orientation
    return np.array([p.x, p.y, p.z, q.w, q.x, q.y, q.z])


def _decode_plan(data: bytes) -> np.ndarray:
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    line = SceneUpdate.FromString(data).entities[0].lines[0]
    return np.array([[p.x, p.y, p.z] for p in line.points])


def _fallback(record: dict) -> str:
    """A record's ``fallback``; logs before the fallback chain held a boolean (True: the exact solve)."""
    value = record.get("fallback", "")
    return ("exact" if value else "") if isinstance(value, bool) else value


def _trace(begin: dict, records: list[dict], t_phys: np.ndarray, poses: np.ndarray, plans: np.ndarray) -> Trace:
    """A :class:`Trace` from the logged records, poses and planned paths."""
    def col(name, shape=None, dtype=float, default=None):
        vals = [np.nan if r.get(name, default) is None else r.get(name, default) for r in records]
        a = np.array(vals, dtype=dtype)
        return a.reshape((len(records),) + shape) if shape is not None else a

    o = len(begin["obstacle_radii"])
    ctrl = [row for r in records for row in r["physics_ctrl"]]
    contacts = [c for r in records for c in r["physics_contacts"]]
    m = len(ctrl)
    plan_position = plans[: len(records)] if plans.ndim == 3 else np.zeros((len(records), 1, 3))
    return Trace(
        t=col("t"), xbar=col("xbar", (14,)), z=col("z", (14,)), v=col("v", (4,)), u=col("u", (4,)),
        center_clearance=col("center_clearance", (o,)), geometric_clearance=col("geometric_clearance", (o,)),
        margin=col("margin", (o,)), slack=col("slack", (o,)), violation=col("violation"),
        prediction_error=col("prediction_error"), ok=col("ok", dtype=bool), used_slack=col("used_slack", dtype=bool, default=False),
        fallback=np.array([_fallback(r) for r in records], dtype="<U8"),
        terminal_cbf=col("terminal_cbf", dtype=bool, default=True), status=[r["status"] for r in records],
        iterations=col("iterations", dtype=int), qp_iterations=col("qp_iterations", dtype=int),
        solve_time=col("solve_time"), step_time=col("step_time"), plan_position=plan_position,
        t_physics=t_phys[:m], pose=poses[:m], ctrl=np.array(ctrl, dtype=float).reshape(m, 4),
        contacts=np.array(contacts, dtype=int), start_pose=np.array(begin["start_pose"], dtype=float),
    )


def summary_from_log(log: RunLog) -> dict[str, Any]:
    """Re-derive the run's summary from its log alone (the scene is rebuilt from the config)."""
    from .plant import Plant
    from .runner import scene_for, summarize

    end = log.end or {"reason": "the log ends without an end record", "setup_time_s": 0.0, "wall_time_s": 0.0}
    return summarize(log.scenario, Plant(scene_for(log.scenario)), log.trace, reason=end["reason"],
                     inflation=log.begin["inflation"], setup_time=end["setup_time_s"], wall_time=end["wall_time_s"])


# -- Rerun -----------------------------------------------------------------------------------------
def blueprint():
    """3D view beside time series of clearance, controls, safety margin and solver time."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="3D"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/clearance", name="clearance [m]"),
                rrb.TimeSeriesView(origin="/controls", name="controls"),
                rrb.TimeSeriesView(origin="/safety", name="safety margin and slack"),
                rrb.TimeSeriesView(origin="/timing", name="solve and step time [ms]"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RrdFile:
    """A run's Rerun recording (timeline ``sim_time``), headless, in two halves: the constructor
    logs the blueprint and the static scene from the begin record, :meth:`finish` the trace, then
    renames the file into place (an unfinished recording leaves no ``.rrd``). The writer process
    opens it when the run begins, so only :meth:`finish` is left when the run ends."""

    def __init__(self, begin: dict[str, Any], path: str | Path):
        import rerun as rr

        self.begin, self.path = begin, Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp")
        b = begin
        self.rec = rec = rr.RecordingStream("vtol-mj", recording_id=b["recording_id"])
        rec.save(self.tmp, default_blueprint=blueprint())
        self.centers, self.radii, inflated = (
            np.array(b[k], dtype=float).reshape(-1, *s)
            for k, s in (("obstacle_centers", (3,)), ("obstacle_radii", ()), ("constrained_radii", ())))
        if len(self.radii):
            rec.log("world/obstacles", rr.Ellipsoids3D(centers=self.centers, radii=self.radii,
                                                      colors=[217, 77, 51, 220], fill_mode="solid"), static=True)
            rec.log("world/obstacles_constrained", rr.Ellipsoids3D(centers=self.centers, radii=inflated,
                                                                  colors=[217, 77, 51, 90]), static=True)
        rec.log("world/goal", rr.Points3D([b["goal"]], radii=0.08, colors=[51, 204, 77], labels=["goal"]), static=True)
        rec.log("world/start", rr.Points3D([b["start_pose"][:3]], radii=0.06, colors=[77, 128, 230],
                                           labels=["start"]), static=True)
        d, rr_ = b["arm_length"], b["rotor_radius"]
        tips = d / math.sqrt(2.0) * np.array([[1, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]])
        rec.log("world/vehicle/arms", rr.LineStrips3D([[t, -t] for t in tips[:2]], radii=0.012, colors=[40, 40, 40]),
                static=True)
        rec.log("world/vehicle/rotors", rr.Ellipsoids3D(centers=tips + [0, 0, 0.02],
                                                       half_sizes=[[rr_, rr_, 0.005]] * 4,
                                                       colors=[150, 150, 165, 160], fill_mode="solid"), static=True)
        rec.log("world/vehicle/hull", rr.Boxes3D(half_sizes=[0.08, 0.06, 0.035], colors=[64, 77, 89],
                                                 fill_mode="solid"), static=True)

    def finish(self, trace: Trace) -> None:
        """Log the trace as columns, close the recording and move it into place."""
        import rerun as rr

        rec, tr, d = self.rec, trace, self.begin["arm_length"]
        poses = np.vstack([tr.start_pose, tr.pose])
        t_phys = np.concatenate([[0.0], tr.t_physics])
        rec.send_columns("world/vehicle", indexes=[rr.TimeColumn("sim_time", duration=t_phys)],
                         columns=rr.Transform3D.columns(translation=poses[:, :3], quaternion=poses[:, [4, 5, 6, 3]]))
        n = len(tr.t)
        if n:
            samples = [rr.TimeColumn("sim_time", duration=tr.t)]
            rec.send_columns("world/plan", indexes=samples,
                             columns=rr.LineStrips3D.columns(strips=list(tr.plan_position), colors=[[51, 153, 255]] * n,
                                                              radii=[0.02] * n).partition([1] * n))
            trail = tr.xbar[:, :3]
            rec.send_columns("world/trail", indexes=samples,
                             columns=rr.LineStrips3D.columns(strips=[trail[: k + 1] for k in range(n)],
                                                              colors=[[230, 180, 40]] * n).partition([1] * n))

            def scalars(entity, values, index=samples):
                rec.send_columns(entity, indexes=index, columns=rr.Scalars.columns(scalars=np.asarray(values, float)))

            phys_steps = [rr.TimeColumn("sim_time", duration=tr.t_physics)]
            for j in range(len(self.radii)):
                scalars(f"clearance/center/obstacle_{j}",
                        np.linalg.norm(tr.pose[:, :3] - self.centers[j], axis=1) - self.radii[j], phys_steps)
                scalars(f"clearance/geometric/obstacle_{j}", tr.geometric_clearance[:, j])
                scalars(f"safety/margin/obstacle_{j}", tr.margin[:, j])
                scalars(f"safety/slack/obstacle_{j}", tr.slack[:, j])
            scalars("timing/solve_ms", 1e3 * tr.solve_time)
            scalars("timing/step_ms", 1e3 * tr.step_time)
            scalars("controls/thrust_N", tr.ctrl[:, 0], phys_steps)
            for a, axis in enumerate("xyz"):
                scalars(f"controls/torque_{axis}_Nm", d * tr.ctrl[:, 1 + a], phys_steps)
        rec.flush()
        rec.disconnect()
        os.replace(self.tmp, self.path)

    def discard(self) -> None:
        """Close without a recording (the run's log could not be completed)."""
        self.rec.disconnect()
        self.tmp.unlink(missing_ok=True)


def write_rrd(begin: dict[str, Any], trace: Trace, path: str | Path) -> None:
    """Build a run's Rerun recording from its begin record and trace (what ``vtol-mj replay``
    runs; the writer process does the same in two halves, :class:`RrdFile`)."""
    RrdFile(begin, path).finish(trace)


if __name__ == "__main__":  # the log writer process of McapRecorder
    _writer_main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None)
