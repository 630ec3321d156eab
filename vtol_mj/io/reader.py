"""Reading a run back from its MCAP: the scenario, the begin and end records, the trace, and the
summary re-derived from the log alone.

Any file is read the same way, front to back, record by record (:func:`read_log`): a damaged or
crafted one gives a :class:`LogError` (one line), or, when the run's first samples could be read, a
:class:`RunLog` that says what was lost. What is read is bounded (:data:`MAX_RECORD_BYTES`,
:data:`MAX_CHUNK_BYTES`, :data:`MAX_MESSAGE_BYTES`, :data:`MAX_DATA_BYTES`), so no file can exhaust
memory. Messages are decoded by topic with this package's own schemas, never with the schemas the
file carries, and nothing the log names is imported or run here.
"""

from __future__ import annotations

import io
import json
import os
import stat
import struct
import sys
import zlib
from array import array
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from ..control.options import TIME_BUDGET
from ..sim.trace import Trace
from .channels import (
    ADDED_FLOATS,
    CONTROL,
    FIELDS,
    FLOATS,
    OBSTACLES,
    PLAN,
    POSE,
    RUN,
    obstacle_motion,
    obstacle_positions,
)

if TYPE_CHECKING:
    from ..sim.metrics import Summary

#: Largest record read [bytes]. A run's largest records are its chunks (256 KiB of messages, compressed)
#: and its scenario metadata (a scenario file is at most 4 MiB).
MAX_RECORD_BYTES = 32 << 20
#: Largest chunk read, decompressed [bytes]: the writer's hold 256 KiB and at most one message more.
MAX_CHUNK_BYTES = 16 << 20
#: Largest JSON message read [bytes]; the paper's control records take 3.5 kB.
MAX_MESSAGE_BYTES = 8 << 20
#: Most data read from one file [bytes]: the records of its data section, and its chunks decompressed
#: (the paper's scenario logs 142 kB per simulated second: this is two hours of its flight).
MAX_DATA_BYTES = 1 << 30

#: Most physics steps a begin record may plan (samples x substeps): 99 days of flight at 500 Hz.
MAX_STEPS = 1 << 32

MAGIC = b"\x89MCAP0\r\n"
#: The footer's opcode: the last record of an MCAP.
FOOTER = 0x02
#: The records a replay parses (by opcode): the others (schemas, indexes, statistics, attachments) carry
#: nothing it reads, and are only framed.
PARSED = {0x02, 0x04, 0x05, 0x06, 0x0C, 0x0F}  # footer, channel, message, chunk, metadata, data end


@dataclass
class RunLog:
    """A run read back from its MCAP: the scenario, the begin and end records, the trace."""

    scenario: Any  # vtol_mj.sim.scenario.Scenario
    begin: dict[str, Any]
    end: dict[str, Any] | None
    trace: Trace
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int]
    #: What stopped the reading short of the file's end, in one line ("": the file was read whole).
    damage: str = ""
    #: The damage lies in the data: the trace holds the samples read before it. False with a damage:
    #: every sample was read, and the damage lies after them (the index, which replay does not use) or
    #: outside the chunks (the data section's CRC: the metadata may be wrong).
    salvaged: bool = False


class LogError(ValueError):
    """The file is not a readable vtol-mj run log (the message is one line, starting with the file)."""


class _Bad(ValueError):
    """A record that is not what this package writes (the message says which field, and why)."""


class _Stop(Exception):
    """Where the file stops being readable, in words (it was cut short, or its framing is corrupt)."""


def _why(err: BaseException) -> str:
    """One line of an exception: our own words as they are, a library's with its type."""
    text = (str(err).strip().splitlines() or [""])[0][:160]
    return text if isinstance(err, _Bad) else f"{type(err).__name__}: {text}" if text else type(err).__name__


def _frames(f: io.BufferedReader, size: int):
    """The top-level records of an MCAP, front to back, as ``(offset, record bytes)``: each read whole,
    and only when its length is within :data:`MAX_RECORD_BYTES` and the bytes left in the file. Ends
    after the footer; :class:`_Stop` where the file stops being readable."""
    if f.read(8) != MAGIC:
        raise LogError("not an MCAP file (it does not start with the MCAP magic bytes)")
    at = 8
    while True:
        if at == size:
            raise _Stop(f"the file ends at byte {at}, after its last complete record, without its footer")
        frame = f.read(9)
        length = struct.unpack("<BQ", frame)[1] if len(frame) == 9 else size
        if length > MAX_RECORD_BYTES and len(frame) == 9:
            raise _Stop(f"a record at byte {at} claims {length} bytes, more than a run's log holds in one "
                        f"({MAX_RECORD_BYTES >> 20} MiB)")  # fmt: skip
        raw = frame + f.read(length) if length <= size - at - 9 else b""
        if len(raw) != 9 + length:
            raise _Stop(f"the file ends at byte {size} inside the record at byte {at} (cut short, or a "
                        "corrupt length)")  # fmt: skip
        yield at, raw
        at += len(raw)
        if raw[0] == FOOTER:
            if f.read(8) != MAGIC or at + 8 != size:
                raise _Stop(f"the file does not end with the MCAP magic bytes after its footer (at byte {at})")
            return


def _record(raw: bytes):
    """The MCAP record whose bytes are ``raw``, parsed by the mcap library, if it is one a replay reads
    (:data:`PARSED`); else None."""
    from mcap.stream_reader import StreamReader

    return next(StreamReader(io.BytesIO(raw), skip_magic=True, emit_chunks=True).records) if raw[0] in PARSED else None


def _decompressed(chunk) -> bytes:
    """A chunk's records, decompressed into at most its stated size (never trusting the size a zstd
    or lz4 frame claims) and checked against its CRC."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise _Bad(
            f"it states {size} bytes decompressed, more than a run's log holds in one ({MAX_CHUNK_BYTES >> 20} MiB)"
        )
    if chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data)).read(size + 1)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise _Bad(f"compressed with {chunk.compression[:40]!r}, which MCAP does not define")
    if len(data) != size:
        raise _Bad(f"it decompresses to {len(data)}{'+' if len(data) > size else ''} bytes, not its {size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Bad("its CRC does not match")
    return data


def _floats(value: Any, name: str, shape: tuple[int | None, ...], finite: bool = False) -> np.ndarray:
    """``value`` (JSON numbers, null as NaN unless ``finite``) as a float array of ``shape`` (None: any
    length)."""
    if value is None and (shape or finite):
        raise _Bad(f"{name}: missing (or null)")
    try:
        a = np.asarray(value)
        if a.dtype == object and all(x is None or type(x) in (int, float) for x in a.flat):
            a = a.astype(float)  # nulls (NaN), or integers beyond int64
        if a.size == 0 and a.ndim == 1 and len(shape) > 1:
            a = a.reshape(0, *shape[1:])
        if a.dtype.kind not in "iuf" or a.ndim != len(shape) or any(n not in (None, k) for n, k in zip(shape, a.shape)):
            raise ValueError
        a = a.astype(float)
    except (ValueError, TypeError, OverflowError):
        want = " x ".join("n" if n is None else str(n) for n in shape) if shape else "a"
        raise _Bad(f"{name}: not {want} number{'s' if shape else ''}") from None
    if finite and not np.isfinite(a).all():
        raise _Bad(f"{name}: not finite")
    return a


def _typed(rec: dict, name: str, kind: type, default: Any = None) -> Any:
    """``rec[name]`` if it is a ``kind`` (a bool is no int here), else ``default`` when given and the
    field is missing."""
    value = rec.get(name, default)
    if value is None or type(value) is not kind:
        if name not in rec and default is not None:
            return default
        raise _Bad(f"{name}: not {'a' if kind is not int else 'an'} {kind.__name__}")
    return value


def _object(data: bytes, what: str) -> dict:
    if len(data) > MAX_MESSAGE_BYTES:
        raise _Bad(f"a {what} of {len(data)} bytes, more than a run's log holds ({MAX_MESSAGE_BYTES >> 20} MiB)")
    value = orjson.loads(data)
    if not isinstance(value, dict):
        raise _Bad(f"a {what} that is not a JSON object")
    return value


#: Control-record fields added after the first logs, and what a record without them reads as.
ADDED = {"used_slack": False, "terminal_cbf": True, "fallback": "", "rejected": "", "error": "", "traceback": ""}


def _missing(record: dict, name: str) -> Any:
    """What a record written before field ``name`` existed reads as: :data:`ADDED`, or for ``budget_cut`` the mark
    the fast path put in its status (:data:`~vtol_mj.control.options.TIME_BUDGET`)."""
    if name == "budget_cut":
        return TIME_BUDGET in str(record.get("status", ""))
    return ADDED.get(name)


def _control(data: bytes, o: int, nu: int) -> dict[str, Any]:
    """A control record, each field checked and as an array: :data:`FLOATS` numbers (null: NaN; a
    missing one-number field reads as NaN) of their width (o: per obstacle), :data:`FIELDS` of their
    type, ``nu`` controls and one contact count per physics step."""
    rec = _object(data, "control record")
    out: dict[str, Any] = {}
    for name, width in FLOATS:
        n = o if width == "o" else int(width)
        if name in ADDED_FLOATS and rec.get(name) is None:  # an older log: Columns reads the begin record's
            out[name] = None
            continue
        out[name] = _floats(rec.get(name), name, ()) if width == 1 else _floats(rec.get(name), name, (n,))
    for name, kind in FIELDS:
        if name == "fallback" and isinstance(rec.get(name), bool):  # logs before the fallback chain
            out[name] = rec[name]
        else:
            out[name] = _typed(rec, name, kind, _missing(rec, name))
    out["physics_ctrl"] = _floats(rec.get("physics_ctrl"), "physics_ctrl", (None, nu))
    contacts = _floats(rec.get("physics_contacts"), "physics_contacts", (len(out["physics_ctrl"]),))
    if not (contacts == np.round(contacts)).all():
        raise _Bad("physics_contacts: not integers")
    out["physics_contacts"] = contacts.astype(int)
    return out


#: The begin record's numbers: name -> shape (o: obstacles, nu: actuators), and whether it may be missing.
BEGIN_NUMBERS: dict[str, tuple[tuple[int | str, ...], bool]] = {
    "obstacle_centers": (("o", 3), False),
    "constrained_radii": (("o",), False),
    "inflation": ((), False),
    "bounding_radius": ((), False),
    "goal": ((3,), False),
    "start": ((3,), True),
    "start_pose": ((7,), False),
    "ctrl_range": (("nu", 2), False),
    "allocation": ((4, "nu"), False),
    "com": ((3,), True),
    "timestep": ((), False),
}
#: A vehicle shape's numbers (``vehicle_shapes``: its collision geoms, for drawing).
SHAPE_NUMBERS = {"size": (3,), "pos": (3,), "quat": (4,), "aabb": (6,)}


def _begin(ev: dict) -> dict[str, Any]:
    """The begin record, checked: every number finite and of its shape, the counts and names typed."""
    o = len(_floats(ev.get("obstacle_radii"), "obstacle_radii", (None,), finite=True))
    nu = len(_floats(ev.get("ctrl_range"), "ctrl_range", (None, 2), finite=True))
    sizes = {"o": o, "nu": nu}
    for name, (shape, optional) in BEGIN_NUMBERS.items():
        if not (optional and name not in ev):
            _floats(ev.get(name), name, tuple(sizes[n] if isinstance(n, str) else n for n in shape), finite=True)
    if "obstacle_motions" in ev:  # moving obstacles (logs before them have none)
        motions = ev["obstacle_motions"]
        if not isinstance(motions, list) or len(motions) != o:
            raise _Bad(f"obstacle_motions: not a list of {o} motions")
        for i, m in enumerate(motions):
            if not isinstance(m, dict):
                raise _Bad(f"obstacle_motions.{i}: not an object")
            times = _floats(m.get("times"), f"obstacle_motions.{i}.times", (None,), finite=True)
            _floats(m.get("points"), f"obstacle_motions.{i}.points", (len(times), 3), finite=True)
            _floats(m.get("velocity"), f"obstacle_motions.{i}.velocity", (3,), finite=True)
            if len(times) == 0 or np.any(np.diff(times) <= 0):
                raise _Bad(f"obstacle_motions.{i}.times: not strictly increasing")
        obstacle_motion(ev)
    samples, substeps = _typed(ev, "samples", int), _typed(ev, "substeps", int)
    if samples < 0 or substeps < 1 or samples * substeps >= MAX_STEPS:
        raise _Bad(f"samples x substeps: not a count of physics steps (at most {MAX_STEPS - 1})")
    if not float(ev["timestep"]) > 0:
        raise _Bad("timestep: not positive")
    _typed(ev, "recording_id", str)
    names = ev.get("actuators", [""] * nu)
    if not (isinstance(names, list) and len(names) == nu and all(isinstance(a, str) for a in names)):
        raise _Bad(f"actuators: not {nu} names")
    shapes = ev.get("vehicle_shapes", [])
    if not isinstance(shapes, list) or not all(isinstance(s, dict) for s in shapes):
        raise _Bad("vehicle_shapes: not a list of shapes")
    for s in shapes:
        _typed(s, "type", str)
        for name, shape in SHAPE_NUMBERS.items():
            _floats(s.get(name), f"vehicle_shapes: {name}", shape, finite=True)
        if abs(np.linalg.norm(s["quat"]) - 1.0) > 1e-6:
            raise _Bad("vehicle_shapes: quat: not a unit quaternion")
    return ev


def _end(ev: dict) -> dict[str, Any]:
    """The end record, checked: the reason a string or null, the times numbers."""
    if not isinstance(ev.get("reason"), (str, type(None))):
        raise _Bad("end record: reason: not a string")
    for name in ("setup_time_s", "wall_time_s"):
        if name in ev:
            _floats(ev[name], f"end record: {name}", (), finite=True)
    return ev


class _Reading:
    """What one pass over a file has read so far: metadata, channels, and the decoded messages."""

    def __init__(self) -> None:
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        self.PoseInFrame, self.SceneUpdate = PoseInFrame, SceneUpdate
        self.meta: dict[str, dict[str, str]] = {}
        self.topics: dict[int, str] = {}
        self.counts: dict[str, int] = {}
        self.t_phys, self.poses, self.plans = array("d"), array("d"), array("d")
        self.plan_points, self.n_plans = 0, 0
        self.columns: Columns | None = None
        self.begin: dict | None = None
        self.end: dict | None = None
        self.budget = MAX_DATA_BYTES
        #: Before the DataEnd record (after it: the summary section, an index replay does not use).
        self.in_data = True
        #: What is being decoded, and the offset of its record, for the message of an error.
        self.what, self.at = "record", 0

    def spend(self, n: int) -> None:
        """Count ``n`` bytes against :data:`MAX_DATA_BYTES`."""
        self.budget -= n
        if self.budget < 0:
            raise LogError(f"holds more than {MAX_DATA_BYTES >> 20} MiB of data, more than replay reads "
                           "(two hours of the paper's flight)")  # fmt: skip

    def scan(self, f: io.BufferedReader, size: int) -> str:
        """Read the file front to back into this reading. Returns "" when it was read whole, else the
        reason it stopped, in one line: where, and what was wrong. This is the one place where every
        error of a decoder (the mcap library's, zstd's, protobuf's, JSON's, or this module's checks)
        becomes that line; what was read before the damage is kept."""
        from mcap.records import Chunk, DataEnd, Footer, Metadata

        data_crc, index_crc = zlib.crc32(MAGIC), 0
        try:
            for self.at, raw in _frames(f, size):
                self.what = "record"
                record = _record(raw)
                if isinstance(record, DataEnd):
                    self.in_data = False  # every sample is read (and each chunk's CRC checked)
                    if record.data_section_crc not in (0, data_crc):
                        raise _Stop("the data section's CRC does not match: a corrupt byte outside its chunks (the "
                                    "metadata, the configuration among them, may be wrong)")  # fmt: skip
                elif not self.in_data:
                    if isinstance(record, Footer) and record.summary_start and record.summary_crc:
                        if zlib.crc32(raw[:-4], index_crc) != record.summary_crc:
                            raise _Bad("its CRC does not match")
                    index_crc = zlib.crc32(raw, index_crc)
                    continue
                data_crc = zlib.crc32(raw, data_crc)
                self.spend(len(raw))
                if isinstance(record, Metadata):
                    self.spend(100 * len(record.metadata))  # what a dictionary entry costs beyond its bytes
                    self.meta[record.name] = dict(record.metadata)
                elif isinstance(record, Chunk):
                    self.what = "chunk"
                    self.spend(record.uncompressed_size)
                    self.chunk(record)
                else:
                    self.take(record)
        except LogError:
            raise
        except _Stop as err:
            return str(err)
        except Exception as err:
            where = f"a corrupt {self.what}" if self.in_data else "its summary section (the index after the data)"
            return f"{where} at byte {self.at}: {_why(err)}"
        return ""

    def chunk(self, chunk) -> None:
        """The records of a chunk, decompressed within bounds."""
        from mcap.stream_reader import breakup_chunk

        for record in breakup_chunk(replace(chunk, compression="", data=_decompressed(chunk))):
            self.take(record)

    def take(self, record) -> None:
        """A channel, or a message decoded by its channel's topic (the other records of the data section
        carry nothing a replay reads)."""
        from mcap.records import Channel, Message

        if isinstance(record, Channel):
            self.topics[record.id] = record.topic if record.topic in (POSE, OBSTACLES, PLAN, CONTROL, RUN) else "other"
        elif isinstance(record, Message):
            topic = self.topics.get(record.channel_id)
            if topic is None:
                raise _Bad(f"a message on channel {record.channel_id}, which no channel record defines")
            self.what = f"{topic} message"
            self.message(topic, record)
            self.counts[topic] = self.counts.get(topic, 0) + 1

    def message(self, topic: str, message) -> None:
        """Decode one message of a run's channels (:mod:`vtol_mj.io.channels`) into this reading."""
        if topic == POSE:
            m = self.PoseInFrame.FromString(message.data)
            p, q = m.pose.position, m.pose.orientation
            self.poses.extend((p.x, p.y, p.z, q.w, q.x, q.y, q.z))
            self.t_phys.append(message.log_time / 1e9)
        elif topic == PLAN:
            update = self.SceneUpdate.FromString(message.data)
            if not update.entities or not update.entities[0].lines:
                raise _Bad("a plan without its line")
            points = update.entities[0].lines[0].points
            if self.n_plans and len(points) != self.plan_points:
                raise _Bad(f"a plan of {len(points)} points, not {self.plan_points} as the first")
            self.plan_points, self.n_plans = len(points), self.n_plans + 1
            self.plans.extend(v for p in points for v in (p.x, p.y, p.z))
        elif topic == CONTROL:
            if self.columns is None:
                raise _Bad("a control record before the begin record")
            self.columns.add(_control(message.data, self.columns.o, self.columns.nu))
        elif topic == RUN:
            ev = _object(message.data, "run event")
            if ev.get("event") == "begin" and self.begin is None:
                try:
                    self.begin = _begin(ev)
                except _Bad as err:
                    raise _Bad(f"begin record: {err}") from None
                self.columns = Columns(len(ev["obstacle_radii"]), len(ev["ctrl_range"]), self.begin)
            elif ev.get("event") == "end" and self.begin is not None and self.end is None:
                self.end = _end(ev)
            else:
                raise _Bad(f"a run event {str(ev.get('event'))[:20]!r} out of place (one begin, then one end)")

    def run_log(self, damage: str) -> RunLog:
        """The :class:`RunLog` of what was read; :class:`LogError` (after the damage, if any) if the run
        cannot be rebuilt from it."""
        from ..sim.scenario import ScenarioError, from_dict

        def refused(why: str) -> LogError:
            return LogError(f"{damage}: {why}" if damage else why)

        begin, columns, meta = self.begin, self.columns, self.meta
        if begin is None or columns is None or "config" not in meta or "scenario" not in meta:
            missing = "no begin record" if begin is None else "no configuration"
            raise LogError(f"{damage}: {missing} could be read" if damage else f"not a vtol-mj run log ({missing})")
        try:  # written by json.dumps: a time budget of inf is Infinity
            config = json.loads(meta["config"].get("json", ""))
        except (ValueError, RecursionError) as err:
            raise refused(f"config: not JSON ({_why(err)})") from None
        if not isinstance(config, dict):
            raise refused("config: not a JSON object")
        try:
            sc = from_dict(config, "config", meta["scenario"].get("text", ""), meta["scenario"].get("dir", ""))
        except ScenarioError as err:
            raise refused(str(err)) from None
        planned = {
            "obstacles": (columns.o, sc.spheres.count),
            "samples": (begin["samples"], sc.samples),
            "substeps": (begin["substeps"], sc.substeps),
            "timestep": (float(begin["timestep"]), sc.physics.timestep),
        }
        for name, (logged, configured) in planned.items():
            if logged != configured:
                raise refused(f"the begin record plans {name} {logged}, its config {configured}")
        n, m = columns.n, len(columns.contacts)
        if damage and not n:
            raise refused("no sample could be read")
        poses = np.frombuffer(self.poses, dtype=float).reshape(-1, 7)
        if len(poses) < m or 0 < self.n_plans < n:
            got = f"{len(poses)} poses for {m} physics steps" if len(poses) < m else f"{self.n_plans} plans"
            raise refused(f"{got} of {n} control records: the log's channels disagree")
        plans = np.frombuffer(self.plans, dtype=float).reshape(self.n_plans, self.plan_points, 3)
        t_phys = np.frombuffer(self.t_phys, dtype=float)
        trace = columns.trace(t_phys, poses, plans, begin["start_pose"], begin.get("com", (0.0, 0.0, 0.0)),
                              obstacle_positions(begin, m))  # fmt: skip
        return RunLog(sc, begin, self.end, trace, meta, self.counts, damage, bool(damage) and self.in_data)


#: What a file that is not a regular one is, by its mode's type bits.
KINDS = {stat.S_IFDIR: "a directory", stat.S_IFIFO: "a FIFO", stat.S_IFSOCK: "a socket", stat.S_IFCHR: "a device",
         stat.S_IFBLK: "a device"}  # fmt: skip


def _open_regular(path: Path) -> tuple[io.BufferedReader, int]:
    """``path`` opened for reading, and its size; :class:`LogError` unless it is a regular file (a FIFO
    is opened without waiting for a writer, and refused)."""

    def refuse(mode: int) -> LogError:
        return LogError(f"{path}: not a regular file ({KINDS.get(stat.S_IFMT(mode), 'a special file')}), not a run log")

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        try:  # a socket cannot be opened at all
            mode = os.stat(path).st_mode
        except OSError:
            mode = stat.S_IFREG
        raise (refuse(mode) if not stat.S_ISREG(mode) else LogError(f"{path}: cannot read: {err.strerror}")) from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise refuse(st.st_mode)
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb"), st.st_size


def read_log(path: str | Path) -> RunLog:
    """Decode every channel of a run's MCAP into a :class:`RunLog`, front to back. A file cut short (a
    run killed, or a full disk) or damaged is read up to the damage (:attr:`RunLog.damage`) if its run's
    first samples lie before it; :class:`LogError` (one line) otherwise, or if it is no run log."""
    path = Path(path)
    f, size = _open_regular(path)
    reading = _Reading()
    try:
        with f:
            damage = reading.scan(f, size)
        return reading.run_log(damage)
    except LogError as err:
        raise LogError(f"{path}: {err}") from None
    except OSError as err:
        raise LogError(f"{path}: cannot read: {err.strerror or err}") from None


def _fallback(record: dict) -> str:
    """A record's ``fallback``; logs before the fallback chain held a boolean (True: the exact solve)."""
    value = record.get("fallback", "")
    return ("exact" if value else "") if isinstance(value, bool) else value


class Columns:
    """A trace's control-rate columns and physics-rate controls and contacts, filled one control record
    at a time (a record as the writer logs it: :func:`vtol_mj.io.channels.unpack`), 8 bytes a number."""

    def __init__(self, o: int, nu: int, begin: dict | None = None):
        self.o, self.nu, self.n = o, nu, 0
        #: What a record without an :data:`ADDED_FLOATS` field reads as: the begin record's field.
        self.added = {name: np.asarray((begin or {}).get(field, np.full(o, np.nan)), dtype=float)
                      for name, field in ADDED_FLOATS.items()}  # fmt: skip
        self.floats = {name: array("d") for name, _ in FLOATS}
        self.flags: dict[str, list] = {name: [] for name, _ in FIELDS if name not in ("iterations", "qp_iterations")}
        self.counts = {name: array("q") for name in ("iterations", "qp_iterations")}
        self.ctrl, self.contacts = array("d"), array("q")

    def add(self, record: dict) -> None:
        """Append one record (a missing or null one-number field reads as NaN, a missing flag as
        :data:`ADDED` says)."""
        for name, _ in FLOATS:
            value = record.get(name)
            if value is None and name in self.added:
                value = self.added[name]
            self.floats[name].frombytes(np.asarray(np.nan if value is None else value, dtype=float).tobytes())
        for name in self.flags:
            value = _fallback(record) if name == "fallback" else record.get(name, _missing(record, name))
            self.flags[name].append(sys.intern(value) if isinstance(value, str) else bool(value))
        for name, column in self.counts.items():
            column.append(int(record[name]))
        self.ctrl.frombytes(np.asarray(record["physics_ctrl"], dtype=float).tobytes())
        self.contacts.frombytes(np.asarray(record["physics_contacts"], dtype=np.int64).tobytes())
        self.n += 1

    def trace(
        self, t_phys: np.ndarray, poses: np.ndarray, plans: np.ndarray, start_pose, com, obstacles: np.ndarray
    ) -> Trace:
        """The :class:`Trace` of the records added, with the physics steps' times and poses (as many as
        the records' controls, or more: the rest is dropped), the planned paths (n, N+1, 3; none: a
        one-point path at the origin) and the obstacles' centres at the steps (m, o, 3)."""
        n, m = self.n, len(self.contacts)

        def column(name: str, width) -> np.ndarray:
            a = np.array(self.floats[name])
            return a if width == 1 else a.reshape(n, self.o if width == "o" else width)

        return Trace(
            **{name: column(name, width) for name, width in FLOATS},
            ok=np.array(self.flags["ok"], dtype=bool),
            used_slack=np.array(self.flags["used_slack"], dtype=bool),
            budget_cut=np.array(self.flags["budget_cut"], dtype=bool),
            terminal_cbf=np.array(self.flags["terminal_cbf"], dtype=bool),
            fallback=np.array(self.flags["fallback"], dtype="<U8"),
            rejected=np.array(self.flags["rejected"], dtype="<U16"),
            error=self.flags["error"],
            traceback=self.flags["traceback"],
            status=self.flags["status"],
            iterations=np.array(self.counts["iterations"], dtype=int),
            qp_iterations=np.array(self.counts["qp_iterations"], dtype=int),
            plan_position=plans[:n] if plans.ndim == 3 else np.zeros((n, 1, 3)),
            t_physics=np.array(t_phys[:m], dtype=float),
            pose=np.array(poses[:m], dtype=float).reshape(m, 7),
            ctrl=np.array(self.ctrl).reshape(m, self.nu),
            contacts=np.array(self.contacts, dtype=int),
            obstacle_position=np.asarray(obstacles, dtype=float)[:m].reshape(m, self.o, 3),
            start_pose=np.array(start_pose, dtype=float),
            com=np.array(com, dtype=float),
        )


def trace_of_records(
    begin: dict, records: list[dict], t_phys: np.ndarray, poses: np.ndarray, plans: np.ndarray
) -> Trace:
    """A :class:`Trace` from the logged records, poses and planned paths."""
    columns = Columns(len(begin["obstacle_radii"]), len(begin["ctrl_range"]), begin)
    for record in records:
        columns.add(record)
    m = len(columns.contacts)
    return columns.trace(t_phys, poses, plans, begin["start_pose"], begin.get("com", (0.0, 0.0, 0.0)),
                         obstacle_positions(begin, m))  # fmt: skip


def summary_from_log(log: RunLog) -> Summary:
    """Re-derive the run's summary from its log alone (the scene is rebuilt from the config);
    :class:`~vtol_mj.sim.scenario.ScenarioError` if it cannot be (its vehicle file is gone), or
    :class:`LogError` if the log's controls do not fit that vehicle."""
    from ..sim.build import scene_for
    from ..sim.metrics import summarize
    from ..sim.plant import Plant

    plant = Plant(scene_for(log.scenario), log.scenario.motion)
    if plant.m.nu != log.trace.ctrl.shape[1]:
        raise LogError(f"the log has {log.trace.ctrl.shape[1]} controls per physics step, its vehicle {plant.m.nu}")
    end = log.end or {}  # a killed run's writer ends the log with a reason only
    return summarize(
        log.scenario,
        plant,
        log.trace,
        reason=end.get("reason") or (None if end else "the log ends without an end record"),
        inflation=float(log.begin["inflation"]),
        setup_time=float(end.get("setup_time_s", 0.0)),
        wall_time=float(end.get("wall_time_s", 0.0)),
    )
