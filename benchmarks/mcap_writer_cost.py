"""What writing a run's MCAP costs the log writer's CPU: the pure-Python ``mcap`` Writer (as
:class:`vtol_mj.io.writer._McapFile` uses it) against the Rust-backed Foxglove SDK (``foxglove-sdk``,
``foxglove.open_mcap``), which this project does not depend on (``pip install foxglove-sdk`` to run this).

Two measurements, each ``--repeat`` times after a round not counted, the writers interleaved, CPU by
``time.process_time()`` (every thread of this process; the SDK is asked for no compression threads):

* ``pose``: the run's ``/vehicle/pose`` messages (10 000 for the paper's 20 s) built from the poses the way
  ``_McapFile.sample`` builds them (one ``PoseInFrame`` reused, fields set, ``SerializeToString``) and written;
  ``serialize only`` is the same loop without a writer, the part both writers share;
* ``whole log``: every message of a real log (``--log``; default: a synthetic log of poses only) written again
  from its stored bytes, with its schemas, channels and metadata: the writer library's own cost.

Then both files are read back with the ``mcap`` reader (CRCs validated, the data section's CRC recomputed) and
compared: header, schemas, channels, metadata records, and every message (topic, log and publish time, bytes)
in file order; a re-written real log is also read with :func:`vtol_mj.io.reader.read_log` and its trace compared
with the original's.

``--faults`` runs each writer in a child process against a full disk (``/dev/full``) and a file-size limit
(``RLIMIT_FSIZE``) and says where, if anywhere, the caller sees the error.

Run: python benchmarks/mcap_writer_cost.py [--log RUN.mcap] [--repeat 5] [--faults]
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

from vtol_mj.io.channels import FRAME, POSE, POSE_METADATA
from vtol_mj.io.writer import CHUNK_BYTES

#: The paper's run: 20 s at a physics step of 2 ms.
STEPS, DT = 10_000, 0.002


def synthetic_poses(n: int = STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Plausible poses: a climbing helix, yawing along it (times [s], (n, 7) position and w, x, y, z)."""
    t = np.arange(1, n + 1) * DT
    yaw = 0.3 * t
    pose = np.column_stack([np.cos(yaw), np.sin(yaw), 0.1 * t, np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)])
    return t, pose


def _pose_schema():
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from mcap_protobuf.schema import build_file_descriptor_set

    return PoseInFrame, PoseInFrame.DESCRIPTOR.full_name, build_file_descriptor_set(PoseInFrame).SerializeToString()


def _pose_loop(t: np.ndarray, pose: np.ndarray, write) -> None:
    """``_McapFile.sample``'s loop: one message reused, its fields set from plain floats, serialized, written."""
    PoseInFrame, _, _ = _pose_schema()
    m = PoseInFrame(frame_id=FRAME)
    stamp, position, q = m.timestamp, m.pose.position, m.pose.orientation
    for ns, p in zip(np.round(t * 1e9).astype(np.int64).tolist(), pose.tolist()):
        stamp.seconds, stamp.nanos = divmod(ns, 1_000_000_000)
        position.x, position.y, position.z, q.w, q.x, q.y, q.z = p
        write(ns, m.SerializeToString())


def _mcap_writer(path: Path):
    """The mcap Writer as ``_McapFile`` opens it (zstd chunks of CHUNK_BYTES, chunk and data CRCs)."""
    from mcap.writer import CompressionType, Writer

    f = open(path, "wb")
    w = Writer(f, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES, enable_data_crcs=True)
    w.start(profile="", library="vtol-mj")
    return f, w


def _sdk_writer(path: Path):
    """The SDK's writer with the same options, on a context of its own (no global state: a channel logs to the
    sinks of its context only)."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ctx = foxglove.Context()
    options = MCAPWriteOptions(
        compression=MCAPCompression.Zstd,
        chunk_size=CHUNK_BYTES,
        profile="",  # (the header's library is the SDK's own: it cannot be set from Python)
        calculate_chunk_crcs=True,
        calculate_data_section_crc=True,
        compression_threads=0,  # default None: one zstd thread per physical CPU
    )
    return ctx, foxglove.open_mcap(path, context=ctx, writer_options=options)


def _sdk_channel(ctx, topic: str, encoding: str, name: str, schema_encoding: str, data: bytes, metadata: dict):
    import foxglove

    schema = foxglove.Schema(name=name, encoding=schema_encoding, data=data)
    # BaseChannel.log(bytes, log_time): Channel.log is a Python wrapper around it (an isinstance test or two)
    return foxglove.Channel(topic, schema=schema, message_encoding=encoding, context=ctx, metadata=metadata).base


def pose_with_mcap(path: Path, t: np.ndarray, pose: np.ndarray) -> None:
    _, name, fds = _pose_schema()
    f, w = _mcap_writer(path)
    channel = w.register_channel(POSE, "protobuf", w.register_schema(name, "protobuf", fds), metadata=POSE_METADATA)
    _pose_loop(t, pose, lambda ns, data: w.add_message(channel, log_time=ns, data=data, publish_time=ns))
    w.finish()
    f.close()


def pose_with_sdk(path: Path, t: np.ndarray, pose: np.ndarray) -> None:
    _, name, fds = _pose_schema()
    ctx, w = _sdk_writer(path)
    log = _sdk_channel(ctx, POSE, "protobuf", name, "protobuf", fds, POSE_METADATA).log
    _pose_loop(t, pose, lambda ns, data: log(data, ns))  # publish time: the SDK writes the log time
    w.close()


def pose_serialize_only(path: Path, t: np.ndarray, pose: np.ndarray) -> None:
    _pose_loop(t, pose, lambda ns, data: None)


def read_records(path: Path) -> dict:
    """Everything a file holds that a reader sees, in file order (mcap's reader, CRCs validated)."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, DataEnd, Footer
    from mcap.stream_reader import StreamReader

    raw = path.read_bytes()
    r = make_reader(io.BytesIO(raw), validate_crcs=True)
    summary = r.get_summary()
    assert summary is not None
    schemas = {i: (s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
    channels = {
        i: (c.topic, c.message_encoding, schemas[c.schema_id][:2] if c.schema_id else None, c.metadata)
        for i, c in summary.channels.items()
    }
    messages = [(c.topic, m.log_time, m.publish_time, m.data) for _, c, m in r.iter_messages(log_time_order=False)]
    sequences = sorted({m.sequence for _, _, m in r.iter_messages(log_time_order=False)})
    chunks, data_crc, footer = [], None, None
    for rec in StreamReader(io.BytesIO(raw), skip_magic=False, emit_chunks=True).records:
        if isinstance(rec, Chunk):
            chunks.append((rec.compression, rec.uncompressed_size, rec.uncompressed_crc != 0))
        elif isinstance(rec, DataEnd):
            data_crc = rec.data_section_crc
        elif isinstance(rec, Footer):
            footer = rec
    assert footer is not None
    data_end = footer.summary_start - 13  # the DataEnd record: opcode, u64 length, u32 CRC
    return {
        "header": r.get_header(),
        "schemas": sorted(schemas.values()),
        "channels": sorted(channels.values(), key=lambda c: c[0]),
        "metadata": [(m.name, m.metadata) for m in r.iter_metadata()],
        "messages": messages,
        "sequences": (sequences[0], sequences[-1]) if sequences else None,
        "chunks": chunks,
        "data_crc_ok": data_crc != 0 and data_crc == zlib.crc32(raw[:data_end]),
        "size": len(raw),
    }


def compare(a: dict, b: dict) -> list[str]:
    """What differs between two files' contents (header, chunking and sequence numbers said apart)."""
    said = [
        f"header library {a['header'].library!r} vs {b['header'].library!r}, profile "
        f"{a['header'].profile!r} vs {b['header'].profile!r}",
        f"size {a['size']} vs {b['size']} bytes, chunks {len(a['chunks'])} vs {len(b['chunks'])} "
        f"({sorted({c[0] for c in a['chunks']})} vs {sorted({c[0] for c in b['chunks']})}), chunk CRCs "
        f"{all(c[2] for c in a['chunks'])} vs {all(c[2] for c in b['chunks'])}, data section CRC right "
        f"{a['data_crc_ok']} vs {b['data_crc_ok']}",
        f"message sequence numbers {a['sequences']} vs {b['sequences']}",
    ]
    for key in ("schemas", "channels", "metadata"):
        said.append(f"{key}: {'same' if a[key] == b[key] else f'DIFFER: {a[key]!r:.300} vs {b[key]!r:.300}'}")
    ma, mb = a["messages"], b["messages"]
    if ma == mb:
        said.append(f"messages: same ({len(ma)}: topic, log time, publish time and bytes of each, in file order)")
    else:
        ia = sorted(ma, key=lambda m: (m[0], m[1]))
        ib = sorted(mb, key=lambda m: (m[0], m[1]))
        first = next((i for i, (x, y) in enumerate(zip(ma, mb)) if x != y), min(len(ma), len(mb)))
        said.append(
            f"messages: DIFFER in file order ({len(ma)} vs {len(mb)}, first at {first}); "
            f"per topic and time: {'same' if ia == ib else 'DIFFER'}"
        )
    return said


def whole_log_messages(path: Path) -> dict:
    """A log's schemas, channels, metadata and messages (file order), to be written again."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        assert summary is not None
        channels = {i: (c, summary.schemas[c.schema_id]) for i, c in summary.channels.items()}
        metadata = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
        messages = [
            (m.channel_id, m.log_time, m.publish_time, m.data) for _, _, m in r.iter_messages(log_time_order=False)
        ]
    return {"channels": channels, "metadata": metadata, "messages": messages}


def synthetic_log(t: np.ndarray, pose: np.ndarray) -> Path:
    path = Path(tempfile.mkdtemp(prefix="mcap-cost-")) / "poses.mcap"
    pose_with_mcap(path, t, pose)
    return path


def rewrite_with_mcap(path: Path, log: dict) -> None:
    f, w = _mcap_writer(path)
    ids, schema_ids = {}, {}
    for i, (c, s) in log["channels"].items():
        if s.id not in schema_ids:
            schema_ids[s.id] = w.register_schema(s.name, s.encoding, s.data)
        ids[i] = w.register_channel(c.topic, c.message_encoding, schema_ids[s.id], metadata=dict(c.metadata))
    for name, data in log["metadata"]:
        w.add_metadata(name, data)
    add = w.add_message
    for i, log_time, publish_time, data in log["messages"]:
        add(ids[i], log_time=log_time, data=data, publish_time=publish_time)
    w.finish()
    f.close()


def rewrite_with_sdk(path: Path, log: dict) -> None:
    ctx, w = _sdk_writer(path)
    logs = {
        i: _sdk_channel(ctx, c.topic, c.message_encoding, s.name, s.encoding, s.data, dict(c.metadata)).log
        for i, (c, s) in log["channels"].items()
    }
    for name, data in log["metadata"]:
        w.write_metadata(name, data)
    for i, log_time, _, data in log["messages"]:
        logs[i](data, log_time)
    w.close()


def timed(fn, path: Path, *args) -> float:
    path.unlink(missing_ok=True)
    t0 = time.process_time()
    fn(path, *args)
    return time.process_time() - t0


def measure(cases: dict, repeat: int, folder: Path) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {name: [] for name in cases}
    for fn, args in cases.values():  # a round not counted: first-use costs (imports, the SDK's set-up)
        timed(fn, folder / "warm-up.mcap", *args)
    for _ in range(repeat):  # interleaved: drift affects each alike
        for name, (fn, args) in cases.items():
            times[name].append(timed(fn, folder / f"{name.replace(' ', '-')}.mcap", *args))
    return times


def show(title: str, times: dict[str, list[float]], per: int) -> None:
    print(f"\n{title}")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(
            f"  {name:<16} median {1e3 * med:7.1f} ms CPU  (min {1e3 * min(ts):6.1f}, max {1e3 * max(ts):6.1f}; "
            f"{1e6 * med / per:5.2f} us a message)"
        )


def same_trace(a, b) -> list[str]:
    """The trace fields of two run logs that differ (arrays compared exactly, NaN equal to NaN)."""
    import dataclasses

    out = []
    for f in dataclasses.fields(a.trace):
        x, y = getattr(a.trace, f.name), getattr(b.trace, f.name)
        if isinstance(x, np.ndarray):
            equal = x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
        else:
            equal = x == y
        if not equal:
            out.append(f.name)
    return out


# ---------------------------------------------------------------------------------------------- faults


def fault_child(writer: str, target: str) -> None:
    """In a child process: write 20 000 poses with ``writer`` to ``target`` ("full": /dev/full; "fsize": a
    file under a 200 kB RLIMIT_FSIZE) and print, as JSON, where the error showed."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing us
    warnings: list[str] = []

    class Count(logging.Handler):
        def emit(self, record):
            warnings.append(record.getMessage())

    logging.getLogger().addHandler(Count())
    logging.getLogger().setLevel(logging.WARNING)
    folder = Path(tempfile.mkdtemp(prefix="mcap-fault-"))
    path = Path("/dev/full") if target == "full" else folder / "x.mcap"
    if target == "fsize":
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
    t, pose = synthetic_poses(2 * STEPS)
    _, name, fds = _pose_schema()
    seen: dict = {"writer": writer, "target": target}
    stage = "open"
    try:
        if writer == "mcap":
            f, w = _mcap_writer(path)
            channel = w.register_channel(POSE, "protobuf", w.register_schema(name, "protobuf", fds))
            stage = "messages"
            _pose_loop(t, pose, lambda ns, data: w.add_message(channel, log_time=ns, data=data, publish_time=ns))
            stage = "metadata"
            w.add_metadata("m", {"a": "b"})
            stage = "finish"
            w.finish()
            f.close()
        else:
            import foxglove

            ctx, w = _sdk_writer(path) if target == "fsize" else _sdk_full(foxglove)
            log = _sdk_channel(ctx, POSE, "protobuf", name, "protobuf", fds, {}).log
            stage = "messages"
            _pose_loop(t, pose, lambda ns, data: log(data, ns))
            stage = "metadata"
            w.write_metadata("m", {"a": "b"})
            stage = "close"
            w.close()
        seen["raised"] = None
    except Exception as err:
        seen["raised"] = f"at {stage}: {type(err).__name__}: {err}"
        if writer == "sdk" and stage != "close":
            try:
                w.close()
                seen["close after"] = "returned"
            except Exception as err2:
                seen["close after"] = f"{type(err2).__name__}: {err2}"
    seen["warnings logged"] = len(warnings)
    seen["first warning"] = warnings[0] if warnings else None
    if target == "fsize":
        seen["file bytes"] = (folder / "x.mcap").stat().st_size
    print(json.dumps(seen))
    sys.stdout.flush()
    os._exit(0)  # as the project's writer process does (no interpreter teardown)


def _sdk_full(foxglove):
    """The SDK writing to /dev/full (through a Python file object: open_mcap(path) wants to create the file)."""
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ctx = foxglove.Context()
    options = MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=CHUNK_BYTES, compression_threads=0)
    return ctx, foxglove.open_mcap(open("/dev/full", "wb"), context=ctx, writer_options=options)


def faults() -> None:
    print("\nwrite errors (a child process each; 20 000 poses):")
    for target in ("full", "fsize"):
        for writer in ("mcap", "sdk"):
            r = subprocess.run(
                [sys.executable, __file__, "--fault-child", writer, target], capture_output=True, text=True, timeout=120
            )
            out = r.stdout.strip().splitlines()
            print(f"  {json.loads(out[-1]) if out else {'exit': r.returncode, 'stderr': r.stderr[-300:]}}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", type=Path, help="a run.mcap to take the poses and the whole log from")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--faults", action="store_true", help="also run the write-error probes")
    ap.add_argument("--fault-child", nargs=2, metavar=("WRITER", "TARGET"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.fault_child:
        fault_child(*args.fault_child)
    import foxglove  # noqa: F401  (fails here, with its name, if the SDK is not installed)
    import mcap

    if args.log:
        from vtol_mj.io.reader import read_log

        original = read_log(args.log)
        t, pose = original.trace.t_physics, original.trace.pose
    else:
        t, pose = synthetic_poses()
    lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    cpu = next((line.split(":", 1)[1].strip() for line in lscpu.splitlines() if line.startswith("Model name")), "?")
    print(f"CPU {cpu}; {os.cpu_count()} CPUs; python {sys.version.split()[0]}; mcap {mcap.__version__}; "
          f"foxglove-sdk {_version('foxglove-sdk')}; protobuf {_version('protobuf')}")  # fmt: skip
    print(f"poses: {len(t)} from {args.log or 'a synthetic helix'}; {args.repeat} interleaved repetitions")
    folder = Path(tempfile.mkdtemp(prefix="mcap-cost-"))
    pose_cases = {
        "serialize only": (pose_serialize_only, (t, pose)),
        "mcap Writer": (pose_with_mcap, (t, pose)),
        "foxglove SDK": (pose_with_sdk, (t, pose)),
    }
    show("pose channel (PoseInFrame built, serialized, written)", measure(pose_cases, args.repeat, folder), len(t))
    a, b = read_records(folder / "mcap-Writer.mcap"), read_records(folder / "foxglove-SDK.mcap")
    print("  read back (mcap reader, CRCs validated): " + "\n    ".join(["", *compare(a, b)]))

    source = args.log or synthetic_log(t, pose)
    log = whole_log_messages(source)
    cases = {"mcap Writer": (rewrite_with_mcap, (log,)), "foxglove SDK": (rewrite_with_sdk, (log,))}
    n = len(log["messages"])
    show(f"whole log ({n} stored messages of {source}, written again)", measure(cases, args.repeat, folder), n)
    ref = read_records(Path(source))
    for name in cases:
        path = folder / f"{name.replace(' ', '-')}.mcap"
        print(f"  {name} against the original:" + "\n    ".join(["", *compare(ref, read_records(path))]))
        if args.log:
            from vtol_mj.io.reader import LogError, read_log

            try:
                again = read_log(path)
                differ = same_trace(original, again)
                print(
                    f"    read_log: counts {again.counts == original.counts}, damage {again.damage!r}, trace fields "
                    f"that differ: {differ or 'none'}, metadata same {again.metadata == original.metadata}"
                )
            except LogError as err:
                print(f"    read_log: LogError: {err}")
    if args.faults:
        faults()


def _version(dist: str) -> str:
    from importlib.metadata import version

    return version(dist)


if __name__ == "__main__":
    main()
