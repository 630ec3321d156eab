"""Logs someone sends a user: `vtol-mj replay` on damaged, cut, spliced and crafted MCAP files, and on
files that are no logs at all. Whatever the file, `read_log` raises only `LogError` (one line naming the
file) or returns a `RunLog`, `summary_from_log` raises only `LogError` / `ScenarioError` or returns, and
the CLI exits 0 or 2 with one line on stderr; and `replay -o` never writes over what it must not."""

import io
import json
import math
import os
import re
import socket
import stat
import struct
import subprocess
import sys
from pathlib import Path

import orjson
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.writer import CompressionType, Writer

import vtol_mj
from vtol_mj.cli import main
from vtol_mj.io import reader
from vtol_mj.io.channels import CONTROL, RUN
from vtol_mj.io.reader import LogError, read_log, summary_from_log
from vtol_mj.io.rerun import write_rrd
from vtol_mj.io.writer import McapRecorder
from vtol_mj.sim.scenario import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
#: Every fuzz test: a fixed seed, no example database, no per-example deadline (the CLI's is its timeout).
FUZZ = {"derandomize": True, "deadline": None, "database": None, "suppress_health_check": [HealthCheck.too_slow]}


class Blob(bytes):
    """A log's bytes, shown by their size (Hypothesis prints a failing example's arguments)."""

    def __repr__(self) -> str:
        return f"<{len(self)} bytes>"


@pytest.fixture(scope="session")
def log_bytes(tmp_path_factory) -> Blob:
    """A real log: the paper's task flown for 0.5 s (10 samples, 250 physics steps) by the run's writer."""
    out = tmp_path_factory.mktemp("log")
    vtol_mj.run(vtol_mj.load_scenario(PAPER), duration=0.5, recorder=McapRecorder(out, rrd=False))
    return Blob((out / "run.mcap").read_bytes())


def _rewrite(src: bytes, *, chunk_size: int = 256 * 1024, metadata=None, message=None) -> bytes:
    """The log ``src`` written again with the mcap library's Writer (zstd chunks of ``chunk_size``
    bytes): each metadata record through ``metadata(name, dict)``, each message through
    ``message(topic, i, data)`` (i: its index on its topic); a None from either drops the record."""
    source = make_reader(io.BytesIO(src))
    summary = source.get_summary()
    assert summary is not None
    out = io.BytesIO()
    w = Writer(out, compression=CompressionType.ZSTD, chunk_size=chunk_size)
    w.start(profile="", library="vtol-mj tests")
    schemas = {i: w.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
    channels = {i: w.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], metadata=c.metadata)
                for i, c in summary.channels.items()}  # fmt: skip
    for record in source.iter_metadata():
        data = dict(record.metadata) if metadata is None else metadata(record.name, dict(record.metadata))
        if data is not None:
            w.add_metadata(record.name, data)
    seen: dict[str, int] = {}
    for _, channel, m in source.iter_messages(log_time_order=False):
        i = seen[channel.topic] = seen.get(channel.topic, -1) + 1
        data = m.data if message is None else message(channel.topic, i, m.data)
        if data is not None:
            w.add_message(channels[channel.id], log_time=m.log_time, data=data, publish_time=m.publish_time)
    w.finish()
    return out.getvalue()


def _spans(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, length, opcode) of each top-level record of a well-formed MCAP, up to its footer."""
    spans, at = [], 8
    while True:
        opcode, length = struct.unpack_from("<BQ", data, at)
        spans.append((at, 9 + length, opcode))
        at += 9 + length
        if opcode == 0x02:
            return spans


def _checked(path: Path):
    """``read_log`` and ``summary_from_log`` on ``path``: the RunLog, or None if refused with one line."""
    try:
        log = read_log(path)
    except LogError as err:
        assert str(err).startswith(f"{path}: ") and "\n" not in str(err), str(err)
        return None
    assert log.damage or not log.salvaged
    assert len(log.trace.t) > 0 or not log.damage  # nothing read of a damaged file is an error, never a log
    try:
        summary_from_log(log)
    except (LogError, ScenarioError) as err:
        assert "\n" not in str(err), str(err)
    write_rrd(log.begin, log.trace, path.with_suffix(".rrd"))  # what `replay -o` writes
    return log


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


# -- fuzzing: flipped bytes, cuts, spliced chunks, crafted records -------------------------------


@pytest.fixture(scope="session")
def rechunked(log_bytes) -> tuple[Blob, list[tuple[int, int]], int, int]:
    """The log in 8 KiB chunks; its chunks (each with its message indexes) as (offset, length), and where
    the data section's chunks begin and end."""
    data = Blob(_rewrite(log_bytes, chunk_size=8 * 1024))
    spans = _spans(data)
    groups: list[tuple[int, int]] = []
    for at, length, opcode in spans:
        if opcode == 0x06:
            groups.append((at, length))
        elif opcode == 0x07 and groups:
            groups[-1] = (groups[-1][0], at + length - groups[-1][0])
    assert len(groups) >= 4
    return data, groups, groups[0][0], groups[-1][0] + groups[-1][1]


@settings(max_examples=150, **FUZZ)
@given(rng=st.randoms(use_true_random=True), small_chunks=st.booleans())
def test_flipped_bytes(log_bytes, rechunked, tmp_path_factory, rng, small_chunks):
    """1 to 6 bytes flipped anywhere (uniformly), in the writer's log (one chunk) or the same log in
    8 KiB chunks."""
    flipped = bytearray(rechunked[0] if small_chunks else log_bytes)
    for _ in range(rng.randint(1, 6)):
        flipped[rng.randrange(len(flipped))] ^= rng.randint(1, 255)
    path = tmp_path_factory.getbasetemp() / "flipped.mcap"
    path.write_bytes(flipped)
    _checked(path)


@settings(max_examples=40, **FUZZ)
@given(rng=st.randoms(use_true_random=True))
def test_a_log_cut_anywhere(rechunked, tmp_path_factory, rng):
    log_bytes = rechunked[0]
    path = tmp_path_factory.getbasetemp() / "cut.mcap"
    path.write_bytes(log_bytes[: rng.randrange(len(log_bytes))])
    log = _checked(path)
    assert log is None or log.damage  # a cut file is never read as whole


@settings(max_examples=60, **FUZZ)
@given(order=st.lists(st.integers(0, 20), max_size=24))
def test_spliced_chunks(rechunked, tmp_path_factory, order):
    """Chunks dropped, doubled, swapped: the data section rebuilt from them in any order."""
    data, groups, start, end = rechunked
    picked = [groups[i % len(groups)] for i in order]
    body = b"".join(data[at : at + length] for at, length in picked)
    path = tmp_path_factory.getbasetemp() / "spliced.mcap"
    path.write_bytes(data[:start] + body + data[end:])
    _checked(path)


#: JSON values of every kind, huge and non-finite numbers among them (no ":" in strings: no
#: controller.solver names a module — importing what a log names is the scenario's validation's matter).
TEXT = st.text(st.characters(exclude_characters=":"), max_size=12)
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | TEXT,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(TEXT, inner, max_size=4),
    max_leaves=10,
)


def _paths(value, prefix=()):
    """Every path (keys and indices) into a JSON value."""
    yield prefix
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, inner in items:
        yield from _paths(inner, (*prefix, key))


def _nulls(value):
    """``value`` with its non-finite numbers as None (the run's writer logs them as null)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _nulls(v) for k, v in value.items()}
    return [_nulls(v) for v in value] if isinstance(value, list) else value


def _craft(value, path, new, delete: bool):
    """``value`` with the item at ``path`` replaced by ``new`` (or deleted)."""
    if not path:
        return new
    *head, last = path
    node = value
    for key in head:
        node = node[key]
    if delete:
        del node[last]
    else:
        node[last] = new
    return value


@settings(max_examples=120, **FUZZ)
@given(
    which=st.sampled_from(["config", "scenario", "begin", "end", "control"]),
    rng=st.randoms(use_true_random=True),
    new=JSON,
    delete=st.booleans(),
    nulls=st.booleans(),
    top=st.booleans(),
)
def test_crafted_records(log_bytes, tmp_path_factory, which, rng, new, delete, nulls, top):
    """A field of the config, the scenario metadata, the begin or end record or a control record
    (a top-level one, or anything inside) replaced by any JSON value or deleted, written with the mcap
    Writer; non-finite numbers as json.dumps writes them (NaN, Infinity) or as the run's writer does
    (null)."""

    def edit(doc):
        paths = [p for p in _paths(doc) if len(p) == 1 or not top]
        path = rng.choice(paths)
        doc = _craft(doc, path, new, delete and bool(path))
        return json.dumps(_nulls(doc) if nulls else doc)

    def metadata(name, data):
        if which == "config" and name == "config":
            return {"json": edit(json.loads(data["json"]))}
        if which == "scenario" and name == "scenario":
            return None if delete else {**data, "text" if nulls else "dir": str(new)}
        return data

    def message(topic, i, data):
        if (which in ("begin", "end") and topic == RUN and i == (which == "end")) or (
            which == "control" and topic == CONTROL and i == 3
        ):
            return edit(orjson.loads(data)).encode()
        return data

    path = tmp_path_factory.getbasetemp() / "crafted.mcap"
    path.write_bytes(_rewrite(log_bytes, metadata=metadata, message=message))
    _checked(path)


@settings(max_examples=8, **FUZZ)
@given(
    kind=st.sampled_from(["flip", "cut", "begin", "config"]),
    rng=st.randoms(use_true_random=True),
    new=JSON,
    summary=st.booleans(),
)
def test_the_cli_on_any_file(log_bytes, rechunked, tmp_path_factory, kind, rng, new, summary):
    """`vtol-mj replay F --summary` or `-o X`: exit 0 or 2, one line on stderr when 2, never a traceback,
    in a process of its own that must end (a hang fails the example)."""
    data = bytearray(rechunked[0])
    if kind == "flip":
        data[rng.randrange(len(data))] ^= rng.randint(1, 255)
    elif kind == "cut":
        data = data[: rng.randrange(len(data))]
    else:
        data = bytearray(_rewrite(log_bytes,
            metadata=lambda name, d: {"json": json.dumps(new)} if kind == "config" and name == "config" else d,
            message=lambda topic, i, d: json.dumps({**orjson.loads(d), "inflation": new}).encode()
            if kind == "begin" and topic == RUN and i == 0 else d))  # fmt: skip
    base = tmp_path_factory.getbasetemp()
    path, out = base / "cli.mcap", base / "cli.rrd"
    path.write_bytes(data)
    out.unlink(missing_ok=True)
    args = ["--summary"] if summary else ["-o", str(out)]
    r = subprocess.run([sys.executable, "-m", "vtol_mj.cli", "replay", str(path), *args], capture_output=True,
                       text=True, timeout=120)  # fmt: skip
    assert r.returncode in (0, 2) and "Traceback" not in r.stderr, r.stderr
    if r.returncode == 2:
        assert _one_line(r.stderr).startswith("vtol-mj: ") and not out.exists()
    else:
        assert len(r.stderr.strip().splitlines()) <= 1  # the warning of a salvage, if any
        assert json.loads(r.stdout) if summary else out.exists()


# -- the defects the probe found, one by one -----------------------------------------------------


def _write(tmp_path: Path, data: bytes, name: str = "r.mcap") -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _begin_without(log_bytes, key):
    return _rewrite(log_bytes, message=lambda topic, i, d: orjson.dumps(
        {k: v for k, v in orjson.loads(d).items() if k != key}) if topic == RUN and i == 0 else d)  # fmt: skip


def test_a_begin_record_without_its_inflation_is_refused(log_bytes, tmp_path):
    path = _write(tmp_path, _begin_without(log_bytes, "inflation"))
    with pytest.raises(LogError, match=r"/vtol/run message .*begin record: inflation: missing.*no begin record"):
        read_log(path)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("timestep", 1e300, "plans timestep 1e+300, its config 0.002"),
        ("samples", 2**40, "samples x substeps: not a count of physics steps"),
        ("vehicle_shapes", [{"type": "box", "size": [1] * 3, "pos": [0] * 3, "quat": [0] * 4, "aabb": [0] * 6}],
         "quat: not a unit quaternion"),
    ],
)  # fmt: skip
def test_begin_values_no_run_writes_are_refused(log_bytes, tmp_path, key, value, message):
    """Values the recording (`replay -o`) cannot draw (an overflowing time axis, a zero quaternion)."""
    crafted = _rewrite(log_bytes, message=lambda topic, i, d: orjson.dumps({**orjson.loads(d), key: value})
                       if topic == RUN and i == 0 else d)  # fmt: skip
    with pytest.raises(LogError, match=re.escape(message)):
        read_log(_write(tmp_path, crafted))


def test_a_config_that_is_no_object_is_refused(log_bytes, tmp_path):
    path = _write(tmp_path, _rewrite(log_bytes, metadata=lambda n, d: {"json": "[1, 2]"} if n == "config" else d))
    with pytest.raises(LogError, match="config: not a JSON object"):
        read_log(path)


def test_a_vehicle_file_that_is_gone_is_one_line(log_bytes, tmp_path, capsys):
    def metadata(name, data):
        if name == "config":
            config = json.loads(data["json"])
            config["vehicle"] = {"preset": None, "mjcf": "gone.xml", "body": None}
            return {"json": json.dumps(config)}
        return data

    path = _write(tmp_path, _rewrite(log_bytes, metadata=metadata))
    assert main(["replay", str(path), "--summary"]) == 2
    assert _one_line(capsys.readouterr().err).startswith(f"vtol-mj: {path}: ")


def test_a_corrupt_control_record_is_named_and_what_was_read_counted(log_bytes, tmp_path, capsys):
    """A corrupt record in a file that has its footer: the warning says so and counts the samples read
    before it (the replay is theirs); a corrupt first record leaves nothing to read: an error."""
    for bad, code in ((3, 0), (0, 2)):
        path = _write(tmp_path, _rewrite(log_bytes, message=lambda t, i, d: b"{" if t == CONTROL and i == bad else d))  # noqa: B023
        assert main(["replay", str(path), "--summary"]) == code
        captured = capsys.readouterr()
        line = _one_line(captured.err)
        assert "corrupt /vtol/control message" in line and "footer" not in line, line
        if code == 0:
            assert "salvaged the 3 samples before it" in line and json.loads(captured.out)["samples"] == 3
        else:
            assert line.endswith("no sample could be read") and captured.out == ""


def test_a_corrupt_byte_outside_the_chunks_is_told(log_bytes, tmp_path, capsys):
    """The configuration's gamma 0.1 made 0.9 by one flipped byte: the data section's CRC says so."""
    at = log_bytes.index(b'"gamma": 0.1') + len(b'"gamma": 0.')
    path = _write(tmp_path, log_bytes[:at] + b"9" + log_bytes[at + 1 :])
    assert main(["replay", str(path), "--summary"]) == 0
    captured = capsys.readouterr()
    assert "the data section's CRC does not match" in _one_line(captured.err)
    assert json.loads(captured.out)["gamma"] == 0.9


def test_a_cut_log_says_where_it_ends(rechunked, tmp_path):
    log = read_log(_write(tmp_path, rechunked[0][: len(rechunked[0]) * 3 // 4]))
    assert log.salvaged and ("without its footer" in log.damage or "cut short" in log.damage), log.damage


@pytest.mark.parametrize("kind", ["fifo", "directory", "socket", "/dev/zero"])
def test_a_file_that_is_no_regular_file_is_refused_at_once(tmp_path, kind):
    """A FIFO used to hang (waiting for a writer); the others gave tracebacks or read forever."""
    path = tmp_path / "x.mcap"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "directory":
        path.mkdir()
    elif kind == "socket":
        with socket.socket(socket.AF_UNIX) as server:
            server.bind(str(path))  # the socket file stays when it is closed
    else:
        path = Path(kind)
    r = subprocess.run([sys.executable, "-m", "vtol_mj.cli", "replay", str(path), "--summary"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2 and "not a regular file" in _one_line(r.stderr)


# -- limits: what a crafted file can make the reader hold ----------------------------------------


@pytest.mark.parametrize(
    "limit, value, message",
    [
        ("MAX_RECORD_BYTES", 4096, "claims"),
        ("MAX_CHUNK_BYTES", 4096, "more than a run's log holds"),
        ("MAX_MESSAGE_BYTES", 512, "more than a run's log holds"),
        ("MAX_DATA_BYTES", 20_000, "more than replay reads"),
    ],
)
def test_each_limit_refuses_what_exceeds_it(log_bytes, tmp_path, monkeypatch, limit, value, message):
    """Every limit is far above a real log (the real log reads under the defaults); lowered below its
    records, each refuses them in one line."""
    path = _write(tmp_path, log_bytes)
    assert not read_log(path).damage
    monkeypatch.setattr(reader, limit, value)
    with pytest.raises(LogError, match=message):
        read_log(path)


def _record(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def test_a_chunk_is_never_decompressed_past_its_stated_size(log_bytes, tmp_path):
    """A zstd frame that claims (and holds) 64 MiB in a chunk that states 1000 bytes: refused after
    1001 bytes of output, as the last chunk of the data (what came before is read)."""
    bomb = zstandard.ZstdCompressor().compress(bytes(64 << 20))
    chunk = _record(Chunk(compression="zstd", data=bomb, message_end_time=0, message_start_time=0,
                          uncompressed_crc=0, uncompressed_size=1000))  # fmt: skip
    end = next(at for at, _, opcode in _spans(log_bytes) if opcode == 0x0F)  # DataEnd
    log = read_log(_write(tmp_path, log_bytes[:end] + chunk + log_bytes[end:]))
    assert log.salvaged and "decompresses to 1001+ bytes, not its 1000" in log.damage
    assert len(log.trace.t) == 10


def test_a_record_length_beyond_the_file_is_no_allocation(log_bytes, tmp_path):
    data = bytearray(log_bytes)
    at = next(at for at, _, opcode in _spans(log_bytes) if opcode == 0x06)  # the first chunk
    data[at + 1 : at + 9] = struct.pack("<Q", 1 << 62)
    with pytest.raises(LogError, match="claims 4611686018427387904 bytes"):
        read_log(_write(tmp_path, bytes(data)))


# -- replay -o: what it must not write over ------------------------------------------------------


@pytest.mark.parametrize("how", ["itself", "symlink", "hard link"])
def test_replay_never_writes_over_its_log(log_bytes, tmp_path, capsys, how):
    path = _write(tmp_path, log_bytes)
    target = tmp_path / "other.mcap"
    if how == "itself":
        target = path
    elif how == "symlink":
        target.symlink_to(path)
    else:
        os.link(path, target)
    assert main(["replay", str(path), "-o", str(target), "--force"]) == 2
    assert "is the log itself" in _one_line(capsys.readouterr().err)
    assert path.read_bytes() == log_bytes


@pytest.mark.parametrize("kind", ["fifo", "directory"])
def test_replay_never_replaces_what_is_no_regular_file(log_bytes, tmp_path, capsys, kind):
    """A FIFO stands in for a device (`-o /dev/null --force` as root): the target stays what it was."""
    path, target = _write(tmp_path, log_bytes), tmp_path / "target"
    os.mkfifo(target) if kind == "fifo" else target.mkdir()
    mode = target.stat().st_mode
    assert main(["replay", str(path), "-o", str(target), "--force"]) == 2
    assert "is not a regular file" in _one_line(capsys.readouterr().err)
    assert stat.S_IFMT(target.lstat().st_mode) == stat.S_IFMT(mode)


def test_replay_without_o_names_the_file_it_would_write(log_bytes, tmp_path, capsys):
    path = _write(tmp_path, log_bytes, "RUN.mcap")
    (tmp_path / "RUN.rrd").write_bytes(b"an older recording")
    assert main(["replay", str(path)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(tmp_path / "RUN.rrd") in line and "--force" in line and "-o FILE" in line, line
    assert (tmp_path / "RUN.rrd").read_bytes() == b"an older recording"
