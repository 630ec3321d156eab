"""Run logs: MCAP channels decode with standard readers, the .rrd reads back, replay agrees,
interrupted runs leave finalized logs."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import vtol_mj
from vtol_mj.io.channels import CONTROL, OBSTACLES, PLAN, POSE, RUN
from vtol_mj.io.reader import read_log
from vtol_mj.io.writer import McapRecorder

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"
RERUN = Path(sys.executable).with_name("rerun")


def _cli(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "vtol_mj.cli", *args], capture_output=True, text=True, timeout=600, **kw
    )


class JsonDecoderFactory(McapDecoderFactory):
    """The mcap package decodes protobuf through mcap-protobuf-support; JSON needs only json.loads."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    r = _cli("run", str(PAPER), "--duration", "5", "--out", str(out))
    assert r.returncode == 1, r.stderr  # 5 s: past the obstacle, not yet at the goal
    return out


@pytest.fixture(scope="module")
def summary(run_dir):
    return json.loads((run_dir / "summary.json").read_text())


def test_run_writes_the_three_files(run_dir, summary):
    assert {p.name for p in run_dir.iterdir()} == {"run.mcap", "run.rrd", "summary.json"}
    assert summary["outcome"] == "timeout" and summary["samples"] == 100


def test_every_channel_decodes_with_the_standard_reader(run_dir, summary):
    counts, schemas, poses, obstacles = {}, {}, [], None
    with open(run_dir / "run.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()])
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = (schema.name, schema.encoding, channel.message_encoding)
            if channel.topic == POSE:
                poses.append([decoded.pose.position.x, decoded.pose.position.y, decoded.pose.position.z])
                assert decoded.frame_id == "world"
            elif channel.topic == OBSTACLES:
                obstacles = decoded
            elif channel.message_encoding == "json":
                assert isinstance(decoded, dict)
    assert schemas == {
        POSE: ("foxglove.PoseInFrame", "protobuf", "protobuf"),
        OBSTACLES: ("foxglove.SceneUpdate", "protobuf", "protobuf"),
        PLAN: ("foxglove.SceneUpdate", "protobuf", "protobuf"),
        CONTROL: ("vtol_mj.ControlSample", "jsonschema", "json"),
        RUN: ("vtol_mj.RunEvent", "jsonschema", "json"),
    }
    assert counts == {
        POSE: summary["physics_steps"],
        CONTROL: summary["samples"],
        PLAN: summary["samples"],
        OBSTACLES: 1,
        RUN: 2,
    }
    # The minimum centre clearance from the logged poses and the logged sphere equals the summary's.
    sphere = obstacles.entities[0].spheres[0]
    c = np.array([sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z])
    r = sphere.size.x / 2
    start = np.array([7.0, 7.0, 0.0])
    recomputed = min(np.linalg.norm(np.array(poses) - c, axis=1).min(), np.linalg.norm(start - c)) - r
    assert recomputed == pytest.approx(summary["min_center_clearance"], abs=1e-12)


def test_pose_channel_decodes_with_the_foxglove_schema_package(run_dir):
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    with open(run_dir / "run.mcap", "rb") as f:
        for _, _channel, message in make_reader(f).iter_messages(topics=[POSE]):
            pose = PoseInFrame.FromString(message.data)
            q = pose.pose.orientation
            assert abs(q.w**2 + q.x**2 + q.y**2 + q.z**2 - 1) < 1e-9
            assert pose.timestamp.seconds * 10**9 + pose.timestamp.nanos == message.log_time


def test_metadata(run_dir):
    log = read_log(run_dir / "run.mcap")
    assert log.metadata["scenario"]["text"] == PAPER.read_text()
    assert json.loads(log.metadata["config"]["json"])["controller"]["gamma"] == 0.1
    assert log.metadata["versions"]["mujoco"] and log.metadata["run"]["seed"] == "0"
    assert "git_commit" in log.metadata["run"] and log.metadata["run"]["recording_id"] == log.begin["recording_id"]


def test_replay_summary_equals_the_runs(run_dir, summary):
    r = _cli("replay", str(run_dir / "run.mcap"), "--summary")
    assert r.returncode == 0, r.stderr
    replayed = json.loads(r.stdout)
    assert replayed.keys() == summary.keys()

    def close(a, b):
        if isinstance(a, dict):
            return all(close(a[k], b[k]) for k in a)
        if isinstance(a, float) and isinstance(b, float):
            return abs(a - b) <= 1e-9
        return a == b

    assert close(summary, replayed)


def _rrd_rows(path):
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(path).store().stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


@pytest.mark.parametrize("which", ["run", "replay"])
def test_rrd_reads_back_and_verifies(run_dir, summary, tmp_path, which):
    path = run_dir / "run.rrd"
    if which == "replay":
        path = tmp_path / "E.rrd"
        r = _cli("replay", str(run_dir / "run.mcap"), "-o", str(path))
        assert r.returncode == 0, r.stderr
    rows = _rrd_rows(path)
    n, m = summary["samples"], summary["physics_steps"]
    assert rows["/world/vehicle"] == m + 1  # the start pose and every physics step
    assert rows["/world/plan"] == rows["/world/trail"] == n
    # A time series also holds its static style (name, colour): one row more.
    assert rows["/timing/solve_ms"] == rows["/clearance/geometric/obstacle_0"] == n + 1
    assert rows["/clearance/center/obstacle_0"] == m + 1
    for static in (
        "/world/obstacles",
        "/world/goal",
        *(f"/world/vehicle/body/{k}" for k in ("boxes", "ellipsoids", "capsules")),
    ):
        assert rows[static] == 1
    assert rows["/controls/thrust/total"] == rows["/controls/torque/x"] == rows["/actuators/thrust"] == m + 1
    assert rows["/timing/sample_period_ms"] == n + 1  # drawn at every sample
    v = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stderr


def test_a_run_without_obstacles_has_its_recording(tmp_path):
    """No clearance or safety views then (they would have no curve), but every other one."""
    free = tmp_path / "free.toml"
    free.write_text("name = 'free'\nduration = 0.3\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [2, 0, 0]\n")
    r = _cli("run", str(free), "--out", str(tmp_path / "D"))
    assert r.returncode == 1 and "warning" not in r.stderr, r.stderr  # not reached in 0.3 s
    rows = _rrd_rows(tmp_path / "D" / "run.rrd")
    assert "/controls/torque/x" in rows and "/timing/solve_ms" in rows
    assert not any(k.startswith(("/clearance", "/safety")) for k in rows)


def test_the_writer_runs_this_package_from_a_folder_holding_another(tmp_path):
    """The log writer is a process of its own: started in a user's folder that holds another ``vtol_mj``
    (their project, an older checkout), it still imports the run's package (``python -m`` imported the
    folder's: the log was lost, "the log writer ended without a report")."""
    shadow = tmp_path / "vtol_mj" / "io"
    shadow.mkdir(parents=True)
    for init in (tmp_path / "vtol_mj" / "__init__.py", shadow / "__init__.py"):
        init.write_text("")
    (shadow / "writer.py").write_text("raise SystemExit(3)\n")
    (tmp_path / "D").mkdir()
    cwd = Path.cwd()
    try:
        os.chdir(tmp_path)  # the writer process starts here
        recorder = McapRecorder(tmp_path / "D", rrd=False)
        result = vtol_mj.run(vtol_mj.load_scenario(PAPER), duration=0.2, recorder=recorder)
    finally:
        os.chdir(cwd)
    recorder.close()
    assert recorder.error is None, recorder.error
    assert len(read_log(tmp_path / "D" / "run.mcap").trace.t) == result.summary.samples == 4


def test_a_writer_started_before_its_folder_writes_only_once_the_run_begins(tmp_path):
    """``vtol-mj run`` starts the writer before it knows the run's folder (so that Rerun's import overlaps the
    run's own): closed before the run began it leaves no file and no process; named a folder with ``open`` it
    records the run there; a run that begins with no folder named is refused."""
    idle = McapRecorder(None)
    idle.close()
    assert idle._proc.returncode is not None and idle.error is None and not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="open"):
        vtol_mj.run(vtol_mj.load_scenario(PAPER), duration=0.1, recorder=(unnamed := McapRecorder(None, rrd=False)))
    unnamed.close()
    recorder = McapRecorder(None, rrd=False)
    recorder.open(tmp_path / "D")
    (tmp_path / "D").mkdir()
    result = vtol_mj.run(vtol_mj.load_scenario(PAPER), duration=0.2, recorder=recorder)
    assert recorder.error is None, recorder.error
    assert len(read_log(tmp_path / "D" / "run.mcap").trace.t) == result.summary.samples == 4


def test_replay_of_a_bad_file_is_one_line(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap")
    r = _cli("replay", str(bad), "--summary")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_an_exception_mid_run_leaves_a_finalized_log(tmp_path):
    def progress(k, n):
        if k == 30:
            raise RuntimeError("boom")

    recorder = McapRecorder(tmp_path, rrd=False)
    result = vtol_mj.run(vtol_mj.load_scenario(PAPER), progress=progress, recorder=recorder)
    assert result.summary.outcome == "aborted" and "RuntimeError: boom" in result.summary.reason
    assert recorder.error is None
    log = read_log(tmp_path / "run.mcap")
    assert len(log.trace.t) == 30 and log.end["reason"] == result.summary.reason


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_run_cleanly(tmp_path, sig):
    out = tmp_path / "D"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vtol_mj.cli", "run", str(PAPER), "--duration", "300", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    staging = tmp_path / f"D.partial-{proc.pid}"  # where the run writes until it ends (vtol_mj.io.outdir)
    deadline = time.time() + 120
    while time.time() < deadline and not (staging / "run.mcap").exists():
        time.sleep(0.1)
    time.sleep(2.0)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, (proc.returncode, err)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "aborted"
    assert summary["reason"] == f"interrupted ({sig.name})"
    log = read_log(out / "run.mcap")
    assert log.end is not None and 0 < len(log.trace.t) == summary["samples"]
    assert (out / "run.rrd").exists() and not staging.exists()


def test_a_writer_that_falls_behind_loses_nothing(tmp_path):
    """The run never blocks on the pipe: with the writer stopped for the whole closed loop and the
    pipe at one page, the loop still finishes, every sample waits in the recorder's backlog, and all
    of it reaches the MCAP once the writer resumes (no wall-time threshold: a loop that waited on the
    writer could only return after the safety timer resumed it)."""
    import fcntl
    import os
    import threading

    recorder = McapRecorder(tmp_path, rrd=False)
    fcntl.fcntl(recorder._fd, fcntl.F_SETPIPE_SZ, 4096)
    pid = recorder._proc.pid
    os.kill(pid, signal.SIGSTOP)
    safety = threading.Timer(120.0, os.kill, (pid, signal.SIGCONT))  # never hang the suite
    safety.start()
    seen = {}

    def progress(k: int, n: int) -> None:
        if k == n:  # the loop's last sample: resume the writer only now
            seen["loop_done_while_stopped"] = safety.is_alive()
            os.kill(pid, signal.SIGCONT)

    result = vtol_mj.run(vtol_mj.load_scenario(PAPER), duration=2.0, recorder=recorder, progress=progress)
    safety.cancel()
    assert seen["loop_done_while_stopped"]  # the loop did not wait for the stopped writer
    assert recorder.error is None
    log = read_log(tmp_path / "run.mcap")
    assert log.counts[POSE] == result.summary.physics_steps and len(log.trace.t) == result.summary.samples
    np.testing.assert_array_equal(log.trace.pose, result.trace.pose)


def _layout_panels(node):
    """The panels of a Foxglove layout tree (splits, tabs, stacks)."""
    if node.get("type") == "panel":
        yield node
    for item in node.get("items", []):
        yield from _layout_panels(item["content"])


def test_the_foxglove_layout_names_what_the_log_holds(run_dir):
    """docs/foxglove-layout.json: its 3D topics are channels of a run's MCAP, and every plotted path is a
    field of the control channel's schema (its index within the field's width)."""
    from vtol_mj.io.channels import CONTROL_SCHEMA

    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json").read_text())
    panels = list(_layout_panels(layout["content"]))
    with open(run_dir / "run.mcap", "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    three_d = [p for p in panels if p["panelType"] == "ThreeDee"]
    assert len(three_d) == 1 and set(three_d[0]["config"]["topics"]) == {POSE, OBSTACLES, PLAN} <= topics
    plotted = [s["value"] for p in panels if p["panelType"] == "Plot" for s in p["config"]["paths"]]
    assert len(plotted) >= 6
    for value in plotted:
        topic, _, path = value.partition(".")
        assert topic == CONTROL and path.split("[")[0] in CONTROL_SCHEMA["properties"], value


def test_the_vehicle_shapes_rotation_is_scipys_without_importing_scipy():
    """The log writer turns a capsule or mesh by the quaternion without SciPy (0.4 s of the writer's CPU to
    import): the same matrix as SciPy's to rounding, for any quaternion, and SciPy never loaded."""
    from scipy.spatial.transform import Rotation

    from vtol_mj.io.rerun import rotation_matrix

    rng = np.random.default_rng(3)
    for q in rng.normal(size=(200, 4)) * rng.uniform(0.1, 10.0, (200, 1)):
        expected = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        np.testing.assert_allclose(rotation_matrix(q), expected, rtol=0, atol=1e-12)
    code = "import sys; from vtol_mj.io import rerun; rerun.rotation_matrix([0.5] * 4); print('scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
