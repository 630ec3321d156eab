"""The log writer: :class:`McapRecorder` streams a run to a separate writer process, which writes
``run.mcap`` and, from the same records, ``run.rrd``.

The writer ignores SIGINT/SIGTERM and always finalizes the file when the run ends, however it
ends (or when the run's process dies). The ``.rrd`` is opened when the run begins
(:class:`~vtol_mj.io.rerun.RrdFile`) and finished when it ends — the code ``vtol-mj replay``
runs on a finished MCAP, so an old log gives the same recording.
"""

from __future__ import annotations

import fcntl
import importlib
import json
import os
import pickle
import signal
import subprocess
import sys
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from ..sim.trace import Recorder, Trace
from .channels import (
    CONTROL,
    CONTROL_SCHEMA,
    FIELDS,
    FLOATS,
    FRAME,
    OBSTACLES,
    PLAN,
    POSE,
    POSE_METADATA,
    RUN,
    RUN_SCHEMA,
    git_commit,
    obstacle_motion,
    plain,
    to_ns,
    tolist,
    unpack,
    versions,
)
from .reader import trace_of_records
from .rerun import RrdFile

if TYPE_CHECKING:
    from ..sim.metrics import Summary


#: Uncompressed bytes per MCAP chunk.
CHUNK_BYTES = 256 * 1024
#: Samples are packed and written to the writer's pipe once about this many bytes of them are waiting (about ten
#: samples of the paper's task, half a second of simulation): each write wakes the writer, and a write per sample
#: cost the closed loop more than packing the sample did (measured). A run killed outright loses these besides the
#: last chunk.
BATCH_BYTES = 32 * 1024


class _McapFile:
    """The MCAP writer proper (runs in the writer process)."""

    def __init__(self, path: Path, begin: dict[str, Any]):
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
        from mcap.writer import CompressionType, Writer
        from mcap_protobuf.schema import register_schema

        self._file = open(path, "wb")
        # 256 KiB chunks (not the library's 1 MiB): a log cut short (a full disk, a killed writer) loses at
        # most its last chunk, about a second of simulation, in salvage mode (vtol_mj.io.reader). The data
        # section's CRC covers what the chunks' CRCs do not: the metadata (the configuration) and the headers.
        self.w = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES, enable_data_crcs=True)
        self.w.start(profile="", library="vtol-mj")
        self._pose_msg = PoseInFrame(frame_id=FRAME)
        self._SceneUpdate = SceneUpdate
        pose_schema = register_schema(self.w, PoseInFrame)
        scene_schema = register_schema(self.w, SceneUpdate)

        def json_channel(topic, schema):
            sid = self.w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            return self.w.register_channel(topic, "json", sid)

        self.ch = {
            POSE: self.w.register_channel(POSE, "protobuf", pose_schema, metadata=POSE_METADATA),
            OBSTACLES: self.w.register_channel(OBSTACLES, "protobuf", scene_schema),
            PLAN: self.w.register_channel(PLAN, "protobuf", scene_schema),
            CONTROL: json_channel(CONTROL, CONTROL_SCHEMA),
            RUN: json_channel(RUN, RUN_SCHEMA),
        }
        meta = {**begin["metadata"], "versions": versions()}
        meta["run"] = {**meta["run"], "git_commit": git_commit()}
        for name, data in meta.items():
            self.w.add_metadata(name, data)
        self._json(RUN, 0.0, {"event": "begin", **begin["event"]})
        self._motion = obstacle_motion(begin["event"])
        self._begin = begin["event"]
        self._centres = np.asarray(begin["event"]["obstacle_centers"], dtype=float).reshape(-1, 3)
        self._drawn = np.asarray(begin["event"]["constrained_radii"], dtype=float)  # the constrained radii drawn last
        self._obstacles(begin["event"], self._centres, 0.0, self._drawn)

    def _add(self, topic: str, t: float, data: bytes) -> None:
        ns = to_ns(t)
        self.w.add_message(self.ch[topic], log_time=ns, data=data, publish_time=ns)

    def _json(self, topic: str, t: float, record: dict) -> dict:
        """Log ``record`` as JSON (orjson: arrays as lists, non-finite numbers as null); returns it."""
        self._add(topic, t, orjson.dumps(record, option=orjson.OPT_SERIALIZE_NUMPY, default=tolist))
        return record

    def _obstacles(self, ev: dict, centres: np.ndarray, t: float, constrained: np.ndarray) -> None:
        """The scene at ``t``: the spheres at ``centres`` (o, 3), their ``constrained`` radii (o,), the start and the
        goal (the same entity id: a later update replaces it)."""
        msg = self._SceneUpdate()
        ent = msg.entities.add(id="obstacles", frame_id=FRAME)
        if t > 0:  # (the first, at t = 0, as before moving obstacles)
            ent.timestamp.seconds, ent.timestamp.nanos = divmod(to_ns(t), 1_000_000_000)
        for c, r, rc in zip(centres.tolist(), ev["obstacle_radii"], constrained.tolist()):
            for radius, alpha in ((r, 0.8), (rc, 0.15)):
                s = ent.spheres.add()
                s.pose.position.x, s.pose.position.y, s.pose.position.z = c
                s.pose.orientation.w = 1.0
                s.size.x = s.size.y = s.size.z = 2.0 * radius
                s.color.r, s.color.g, s.color.b, s.color.a = 0.85, 0.3, 0.2, alpha
        for p, (r, g, b) in ((ev["goal"], (0.2, 0.8, 0.3)), (ev["start"], (0.3, 0.5, 0.9))):
            s = ent.spheres.add()
            s.pose.position.x, s.pose.position.y, s.pose.position.z = p
            s.pose.orientation.w = 1.0
            s.size.x = s.size.y = s.size.z = 0.15
            s.color.r, s.color.g, s.color.b, s.color.a = r, g, b, 1.0
        self._add(OBSTACLES, t, msg.SerializeToString())

    def sample(self, rec: dict) -> dict:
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
        plan.entities[0].timestamp.seconds, plan.entities[0].timestamp.nanos = divmod(to_ns(rec["t"]), 1_000_000_000)
        self._add(PLAN, rec["t"], plan.SerializeToString())
        # The scene again where it changed: the spheres where they are at the sample (t = 0: logged), the constrained
        # radii where the covariance tightening moved them.
        t, radii = float(rec["t"]), rec["constrained_radius"]
        moved = self._motion is not None and t > 0
        if moved or not np.array_equal(radii, self._drawn, equal_nan=True):
            self._drawn = radii
            self._obstacles(self._begin, self._centres if self._motion is None else self._motion.centres(t), t, radii)
        return self._json(CONTROL, rec["t"], rec)

    def end(self, t: float, record: dict) -> None:
        self._json(RUN, t, {"event": "end", **record})
        self.w.finish()
        self._file.close()


def _preload(rrd: bool) -> None:
    """Import what the writer needs before the run's first record comes, so that its imports overlap the run
    process's own (MuJoCo, CasADi) instead of the closed loop: the MCAP and Foxglove modules, and for the ``.rrd``
    Rerun (about a second of CPU). An import that fails is left to fail where the module is used (and reported
    there)."""
    modules = ["foxglove_schemas_protobuf.PoseInFrame_pb2", "foxglove_schemas_protobuf.SceneUpdate_pb2", "mcap.writer",
               "mcap_protobuf.schema", *(["rerun"] if rrd else [])]  # fmt: skip
    for name in modules:
        try:
            importlib.import_module(name)
        except Exception:
            pass


#: The folder that holds this ``vtol_mj`` package: the writer process imports the same code as the run
#: (``python -m vtol_mj.io.writer`` searched the working folder first, where a user's project or another
#: checkout may hold another ``vtol_mj``; ``-P`` keeps it off the path).
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])
#: The writer process's program: the package from :data:`_PACKAGE_ROOT`, then :func:`_writer_main`.
_WRITER = (
    "import sys; sys.path.insert(0, sys.argv.pop(1)); from vtol_mj.io.writer import _writer_main; "
    "_writer_main(sys.argv[1] == 'rrd')"
)


def _writer_main(rrd_wanted: bool) -> None:
    """Writer process: the MCAP from the stream on stdin, and (``rrd_wanted``) the .rrd from the same records.

    Messages are pickled ``(kind, payload)`` pairs: ``begin`` (which names the files: ``paths``), ``sample`` ...,
    ``end``. Nothing is written before ``begin``: a writer started early and ended without it leaves no file. The
    recording is opened at ``begin`` (its modules imported at the writer's start, :func:`_preload`) and finished
    from the collected samples at the end. The outcome (an error string or None) is pickled to stdout when both
    files are done.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run decides when to stop; we always finalize
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    _preload(rrd_wanted)
    stream = sys.stdin.buffer
    f: _McapFile | None = None
    rrd: RrdFile | None = None
    begin: dict[str, Any] = {}
    end: dict[str, Any] | None = None
    records: list[dict] = []
    t_phys: list[np.ndarray] = []
    poses: list[np.ndarray] = []
    plans: list[np.ndarray] = []
    error = rrd_error = None
    try:
        while True:
            try:
                kind, payload = pickle.load(stream)
            except EOFError:
                break
            if kind == "begin":
                begin = payload
                mcap_path, rrd_path = payload["paths"]
                f = _McapFile(Path(mcap_path), payload)
                if rrd_path is not None:
                    try:
                        rrd = RrdFile(begin["event"], rrd_path)
                    except Exception as err:
                        rrd_error = f"rerun recording: {type(err).__name__}: {err}"
            elif kind == "sample":
                assert f is not None, "a sample before the begin record"
                for record in unpack(payload, len(begin["event"]["obstacle_radii"]), len(begin["event"]["ctrl_range"])):
                    t_phys.append(record["physics_t"])
                    poses.append(record["physics_pose"])
                    plans.append(record["plan"])
                    records.append(f.sample(record))
            elif kind == "end":
                end = payload
                break
    except Exception as err:
        error = f"log writer: {type(err).__name__}: {err}"
        stream.close()  # the run's next write fails at once (a broken pipe): it stops instead of flying on
    finally:
        if f is not None:
            try:
                f.end(
                    float(t_phys[-1][-1]) if t_phys and len(t_phys[-1]) else 0.0,
                    end or {"reason": "the run's process ended without an end record"},
                )
            except Exception as err:  # a full disk: the MCAP stays without its footer (salvage reads it)
                error = error or f"log writer: {type(err).__name__}: {err}"
    if rrd is not None:
        try:
            if error is not None:
                raise RuntimeError("the log is incomplete")
            rrd.finish(
                trace_of_records(
                    begin["event"],
                    records,
                    np.concatenate(t_phys) if t_phys else np.zeros(0),
                    np.concatenate(poses) if poses else np.zeros((0, 7)),
                    np.array(plans),
                )
            )
        except Exception as err:
            rrd_error = f"rerun recording: {type(err).__name__}: {err}"
            rrd.discard()
    error = error or rrd_error
    try:
        pickle.dump(error, sys.stdout.buffer)
        sys.stdout.buffer.flush()
    except BrokenPipeError:  # the run's process is gone (it died): nobody is left to read the result
        pass
    # Both files are closed: skip the interpreter's teardown (Rerun's runtime and atexit hooks
    # cost the run's tail tens of milliseconds, measured).
    os._exit(0)


class McapRecorder(Recorder):
    """Records a run to ``directory/run.mcap`` (and ``run.rrd`` unless ``rrd=False``).

    The files are written by a separate Python process (:func:`_writer_main`, this package) fed
    through a pipe, so serialization runs on another core. The run never waits for the writer
    (e.g. while it is still importing): the pipe is non-blocking and what it cannot take yet is
    kept and sent at the next sample (a feeder thread instead cost the loop 15 %, measured: its
    wake-ups hand the GIL back and forth every sample). A failing writer never stops the run:
    the error is kept in :attr:`error`.

    ``directory`` None starts the writer before the run's folder is known (the CLI starts it first thing, so that its
    imports overlap the run's own: the writer then keeps up with the run instead of catching up after it); name the
    folder with :meth:`open` before the run begins. A writer closed before the run began writes nothing.
    """

    directory: Path | None
    mcap_path: Path | None
    rrd_path: Path | None

    def __init__(self, directory: str | Path | None, *, rrd: bool = True):
        self.rrd = rrd
        self.directory = self.mcap_path = self.rrd_path = None
        if directory is not None:
            self.open(directory)
        self.recording_id = str(uuid.uuid4())
        self.error: str | None = None
        self._begun = False
        cmd = [sys.executable, "-P", "-c", _WRITER, _PACKAGE_ROOT, "rrd" if rrd else "mcap"]
        # One BLAS thread: the writer does no linear algebra, and NumPy's thread pool start-up is CPU
        # taken from the run.
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        self._proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True, env=env
        )
        assert self._proc.stdin is not None
        self._fd = self._proc.stdin.fileno()
        if hasattr(fcntl, "F_SETPIPE_SZ"):  # Linux: a larger pipe (1 MiB: about 300 samples) is written less often
            try:
                fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, 1 << 20)
            except OSError:
                pass
        os.set_blocking(self._fd, False)
        self._backlog = bytearray()
        self._packing: tuple | None = None
        #: Samples given but not packed yet: (trace, first index, first physics step, each one's step count).
        self._pending: tuple[Trace, int, int, list[int]] | None = None

    def open(self, directory: str | Path) -> None:
        """The folder the files go into (``run.mcap``, ``run.rrd``), before the run begins."""
        self.directory = Path(directory)
        self.mcap_path = self.directory / "run.mcap"
        self.rrd_path = self.directory / "run.rrd" if self.rrd else None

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
        """Queue a message (samples come a batch of about :data:`BATCH_BYTES` at a time, :meth:`sample`) and write
        as much of the backlog as the pipe takes."""
        if self.error is None:
            self._backlog += pickle.dumps((kind, payload), protocol=pickle.HIGHEST_PROTOCOL)
            self._push()

    def begin(self, info: dict[str, Any]) -> None:
        sc = info["scenario"]
        vehicle = info["vehicle"]
        event = {
            "recording_id": self.recording_id,
            "obstacle_centers": sc.spheres.centers,
            "obstacle_radii": sc.spheres.radii,
            "constrained_radii": info["constrained"].radii,
            "inflation": info["inflation"],
            "bounding_radius": info["scene"].bounding_radius,
            "goal": list(sc.goal.position),
            "start": list(sc.start.position),
            "start_pose": info["start_pose"],
            "ctrl_range": info["ctrl_range"],
            "actuators": list(vehicle.actuators),
            "allocation": vehicle.B,
            "com": list(vehicle.com),
            "vehicle_shapes": info["scene"].shapes,
            "samples": info["samples"],
            "substeps": info["substeps"],
            "timestep": sc.physics.timestep,
        }
        if sc.moving:  # the obstacles' motions: each step's centre is this function of its time (io.channels)
            event["obstacle_motions"] = [
                {"times": m.times, "points": m.points, "velocity": m.velocity} for m in sc.motion.motions
            ]
        meta = {  # the writer adds "versions" and the git commit (same environment, off the run's core)
            "scenario": {"name": sc.name, "text": sc.source_text, "dir": sc.source_dir},
            "config": {"json": json.dumps(sc.config())},
            "run": {
                "seed": str(sc.noise.seed),
                "recording_id": self.recording_id,
                "threads": json.dumps(info.get("threads", [])),
            },
        }
        if self.mcap_path is None:
            raise ValueError("McapRecorder: no folder to record into (open(directory) before the run begins)")
        paths = [str(self.mcap_path), None if self.rrd_path is None else str(self.rrd_path)]
        self._begun = True
        self._send("begin", {"metadata": meta, "event": plain(event), "paths": paths})

    def _layout(self, trace: Trace) -> tuple:
        """The trace's arrays in packing order (:data:`~vtol_mj.io.channels.FLOATS`, the physics columns,
        :data:`~vtol_mj.io.channels.FIELDS`) and how many samples make a batch of about :data:`BATCH_BYTES` (set
        up once per trace)."""
        if self._packing is None or self._packing[0] is not trace:
            floats = [getattr(trace, name) for name, _ in FLOATS]
            physics = [trace.t_physics[:, None], trace.pose, trace.ctrl, trace.contacts[:, None]]
            fields = [(getattr(trace, name), kind) for name, kind in FIELDS]
            steps = len(trace.t_physics) / max(len(trace.t), 1)  # physics steps a sample
            numbers = (
                sum(a[0].size for a in floats) + steps * sum(a.shape[1] for a in physics) + trace.plan_position[0].size
            )
            per_sample = 8 * numbers
            self._packing = (trace, floats, physics, fields, max(1, int(BATCH_BYTES // per_sample)))
        return self._packing

    def sample(self, trace: Trace, k: int, steps: slice) -> None:
        # Samples are packed a batch at a time, when about BATCH_BYTES of them are waiting (the trace keeps them:
        # a sample's row is complete when it is given here): the pipe takes them that many at a time anyway, and
        # packing ten samples costs the closed loop what packing one did (measured: 39 us a sample, one at a time).
        if self._pending is None or self._pending[0] is not trace:
            self._pack()
            self._pending = (trace, k, steps.start, [])
        first, counts = self._pending[1], self._pending[3]
        assert k == first + len(counts), "samples are recorded in order"
        counts.append(steps.stop - steps.start)
        if len(counts) >= self._layout(trace)[4]:
            self._pack()

    def _pack(self) -> None:
        """Send the waiting samples as one batch: three blocks of float64 bytes (the samples' :data:`FLOATS` rows,
        their physics steps' rows, their plans) and a tuple (the step counts, then each sample's index and
        :data:`FIELDS`), :func:`~vtol_mj.io.channels.unpack`: pickling bytes costs a fraction of pickling arrays."""
        if self._pending is None or not self._pending[3]:
            return
        trace, first, step0, counts = self._pending
        _, floats, physics, fields, _ = self._layout(trace)
        n = len(counts)
        rows, steps = slice(first, first + n), slice(step0, step0 + sum(counts))
        block = np.concatenate([a[rows].reshape(n, -1) for a in floats], axis=1, dtype=float)
        columns = np.concatenate([a[steps] for a in physics], axis=1, dtype=float)
        flags = tuple((k, *(kind(a[k]) for a, kind in fields)) for k in range(first, first + n))
        self._pending = (trace, first + n, steps.stop, [])
        plans = trace.plan_position[rows].tobytes()
        self._send("sample", (block.tobytes(), columns.tobytes(), plans, tuple(counts), flags))

    def end(self, summary: Summary) -> None:
        self._pack()
        self._send(
            "end",
            {
                "reason": summary.stop_reason,  # why the run stopped early (what replay's summary starts from)
                "setup_time_s": summary.setup_time_s,
                "wall_time_s": summary.wall_time_s,
                "summary": summary.as_dict(),
            },
        )
        self.close()

    def close(self) -> None:
        """Send what is left, then wait for the writer to finish both files (once)."""
        if self._proc.returncode is not None:
            return
        self._pack()
        if not self._begun:  # nothing to finalize: no file was opened (the writer may still be importing)
            self._proc.kill()
            self._proc.communicate()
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
        self.error = error or self.error  # the writer's own report says more than a broken pipe
