"""``vtol-mj sweep`` against what breaks a campaign: edited inputs under ``--resume``, grid values with
commas, the help's grid keys, and worker processes that die."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

from vtol_mj.cli import main
from vtol_mj.sim.scenario import OVERRIDES, ScenarioError, load_scenario
from vtol_mj.studies import executor, sweep

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
MODEL = ROOT / "models" / "quadrotor.xml"


def _cli(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vtol_mj.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


# -- the sweep's identity: what its scenario reads ------------------------------------------------


def _vehicle_scenario(folder: Path, extra: str = "") -> Path:
    """A copy of the paper's scenario flying ``drone.xml`` (a copy of the preset's MJCF) from ``folder``."""
    (folder / "drone.xml").write_text(MODEL.read_text())
    path = folder / "s.toml"
    path.write_text(PAPER.read_text().replace('preset = "paper"', 'mjcf = "drone.xml"') + extra)
    return path


def test_resume_after_the_vehicle_file_changed_is_refused_naming_it(tmp_path):
    scenario = _vehicle_scenario(tmp_path)
    args = ("sweep", str(scenario), "--grid", "duration=0.5", "--seeds", "0:1", "--workers", "1", "--out", "S")
    assert _cli(*args, cwd=tmp_path).returncode == 0
    assert _cli(*args, "--resume", cwd=tmp_path).returncode == 0  # nothing changed: resumed (nothing to run)
    drone = tmp_path / "drone.xml"
    drone.write_text(drone.read_text().replace("<mujoco", "<!-- lighter -->\n<mujoco", 1))
    r = _cli(*args, "--resume", cwd=tmp_path)
    assert r.returncode == 2 and "vehicle file drone.xml changed since the sweep began" in _one_line(r.stderr)
    assert len(sweep.Journal.read(tmp_path / "S" / "runs.jsonl")) == 1


_MJCF = """<mujoco model="m">
  <compiler meshdir="meshes" assetdir="assets"/>
  <include file="parts/arm.xml"/>
  <asset>
    <mesh name="body" file="body.stl"/>
    <texture name="sky" type="skybox" fileright="r.png" fileleft="l.png" fileup="u.png" filedown="d.png"
             filefront="f.png" fileback="b.png"/>
    <texture name="grid" type="2d" file="/ABS/grid.png"/>
    <hfield name="ground" file="ground.png" size="1 1 1 1"/>
  </asset>
  <worldbody><body name="b"><freejoint/><geom type="mesh" mesh="body"/></body></worldbody>
</mujoco>
"""
_ARM = """<mujoco model="arm">
  <asset><mesh name="arm" file="arm.stl"/></asset>
</mujoco>
"""
#: The files of _MJCF beside the scenario: includes beside the including file, meshes under meshdir,
#: textures under assetdir (texturedir unset), an absolute path as it is.
_READ = ["drone.xml", "parts/arm.xml", "parts/arm.stl", "meshes/body.stl", "meshes/ground.png",
         *(f"assets/{side}.png" for side in "rludfb")]  # fmt: skip


def _mjcf_tree(folder: Path, absolute: Path) -> None:
    (folder / "drone.xml").write_text(_MJCF.replace("/ABS", str(absolute)))
    for name in ("parts/arm.stl", "meshes/body.stl", "meshes/ground.png", *(f"assets/{s}.png" for s in "rludfb")):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(name.encode())
    (folder / "parts" / "arm.xml").write_text(_ARM)
    (absolute / "grid.png").write_bytes(b"grid")


def test_the_files_a_scenario_reads_are_those_dm_control_reads(tmp_path):
    from dm_control import mjcf

    folder, elsewhere = tmp_path / "sc", tmp_path / "elsewhere"
    folder.mkdir()
    elsewhere.mkdir()
    _mjcf_tree(folder, elsewhere)
    path = folder / "s.toml"
    path.write_text(PAPER.read_text().replace('preset = "paper"', 'mjcf = "drone.xml"'))
    files = sweep.files_read(load_scenario(path))
    expected = [*(folder / f for f in _READ), elsewhere / "grid.png"]
    assert sorted(p.resolve() for p in files.values()) == sorted(p.resolve() for p in expected)
    assert files["vehicle file parts/arm.stl"].resolve() == (folder / "parts" / "arm.stl").resolve()
    mjcf.from_path(str(folder / "drone.xml"))  # all there: dm_control reads the model
    for f in files.values():  # and it needs each one (the run's reader, not a guess of ours)
        f.rename(f.with_name(f.name + ".away"))
        with pytest.raises(Exception, match=f.name):
            mjcf.from_path(str(folder / "drone.xml"))
        f.with_name(f.name + ".away").rename(f)


def test_the_identity_names_the_file_that_changed(tmp_path):
    _mjcf_tree(tmp_path, tmp_path)
    (tmp_path / "ctl.py").write_text("import numpy\nfrom gains import K\n\nclass C:\n    output = 'v'\n")
    (tmp_path / "gains.py").write_text("import math\nimport tune.steps\nK = 1.0\n")  # beside it: part of the identity
    (tmp_path / "tune").mkdir()
    (tmp_path / "tune" / "__init__.py").write_text("raise SystemExit('never run')\n")
    (tmp_path / "tune" / "steps.py").write_text("")
    path = tmp_path / "s.toml"
    path.write_text(PAPER.read_text().replace('preset = "paper"', 'mjcf = "drone.xml"'))
    base = load_scenario(path)
    grid = sweep.parse_grid(["solver=rti,ctl:C"])  # a controller module named by a grid value
    configs = sweep.configurations(base, grid)

    def identity():
        return sweep.identity(load_scenario(path), configs, grid, range(0, 2), "s.toml")

    before = identity()
    assert sweep.difference(before, identity()) is None
    assert {"controller module ctl.py", "controller module gains.py", "controller module tune/steps.py"} <= set(
        before["inputs"]
    )
    assert not any("numpy" in label or "math" in label for label in before["inputs"])  # installed: the version's
    for name, what in [("parts/arm.stl", "vehicle file parts/arm.stl"), ("ctl.py", "controller module ctl.py"),
                       ("gains.py", "controller module gains.py"), ("tune/steps.py", "controller module tune/steps.py"),
                       ("s.toml", "scenario file s.toml"), ("assets/u.png", "vehicle file assets/u.png")]:  # fmt: skip
        (tmp_path / name).write_text((tmp_path / name).read_text() + "\n# edited\n")
        assert sweep.difference(before, identity()) == f"{what} changed since the sweep began"
        before = identity()
    (tmp_path / "meshes" / "body.stl").unlink()
    assert sweep.difference(before, identity()) == "vehicle file meshes/body.stl changed since the sweep began"
    other = sweep.identity(base, configs, grid, range(0, 3), "s.toml")
    assert sweep.difference(before, other) == "a different sweep (the seeds differ)"
    old = {k: v for k, v in before.items() if k != "inputs"} | {"scenario": path.read_text()}  # an older sweep.json
    assert "did not record the files" in sweep.difference(old, before)
    assert json.loads(json.dumps(before)) == before  # plain JSON (sweep.json)


def test_a_preset_s_packaged_mjcf_is_part_of_the_identity():
    files = sweep.files_read(load_scenario(PAPER))
    assert [p.name for p in files.values()] == ["quadrotor.xml"]


def test_a_non_regular_file_is_not_read(tmp_path):
    """A mesh named ``/dev/zero`` must not hang the sweep: only regular files are hashed."""
    (tmp_path / "drone.xml").write_text(_MJCF.replace("body.stl", "/dev/zero"))
    path = tmp_path / "s.toml"
    path.write_text(PAPER.read_text().replace('preset = "paper"', 'mjcf = "drone.xml"'))
    inputs = sweep.identity(load_scenario(path), [{}], {}, range(0, 1), "s.toml")["inputs"]
    assert inputs["vehicle file /dev/zero"] == "not a regular file"
    assert inputs["vehicle file parts/arm.xml"] == "missing"


# -- grid values ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "spec, values",
    [
        ("obstacles.0.center=[7,6,0]", [[7, 6, 0]]),
        ("obstacles.0.center=[7,6,0],[1,2,3]", [[7, 6, 0], [1, 2, 3]]),
        ("obstacles.0.center=[7, 6, 0] , [1.5,2,3]", [[7, 6, 0], [1.5, 2, 3]]),
        ('name="a,b",c', ["a,b", "c"]),
        ('name="say \\"x,y\\"",[","]', ['say "x,y"', [","]]),
        ('x=[[1,2],[3]],{"a": [1, 2]}', [[[1, 2], [3]], {"a": [1, 2]}]),
        ("gamma=0.05,0.1", [0.05, 0.1]),
        ("safety=cbf,ed", ["cbf", "ed"]),
        ('name=""', [""]),
    ],
)
def test_grid_values_group_brackets_and_quotes(spec, values):
    (got,) = sweep.parse_grid([spec]).values()
    assert got == values


@pytest.mark.parametrize(
    "spec, message",
    [
        ("obstacles.0.center=[7,6,0", "unclosed"),
        ('name="a,b', "unclosed"),
        ("x=1,]", "unbalanced"),
        ("x=1,,2", "empty value"),
        ("x=[1],", "empty value"),
    ],
)
def test_bad_grid_values_are_named(spec, message):
    with pytest.raises(ScenarioError, match=message) as info:
        sweep.parse_grid([spec])
    assert "\n" not in str(info.value) and spec.partition("=")[0] in str(info.value)


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=10,
)


@settings(max_examples=300, deadline=None)
@given(st.lists(_JSON, min_size=1, max_size=5))
def test_grid_values_rendered_back_parse_to_the_same_values(values):
    (got,) = sweep.parse_grid(["x=" + ",".join(json.dumps(v) for v in values)]).values()
    assert got == values


def test_a_grid_over_a_list_field_flies_each_list(tmp_path):
    grid = sweep.parse_grid(["obstacles.0.center=[3.5,3.6,0],[3.4,3.5,0]"])
    configs = sweep.configurations(load_scenario(PAPER), grid)
    centers = [sweep.scenario_for(load_scenario(PAPER), c, 0).obstacles[0].center for c in configs]
    assert centers == [(3.5, 3.6, 0.0), (3.4, 3.5, 0.0)]


def test_the_help_lists_only_the_grid_keys_a_grid_accepts(capsys):
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    listed = text.split("--grid KEY=V1,V2 ")[1].split(", or a dotted")[0].split(", ")
    assert listed == sweep.grid_keys() and set(listed) == set(OVERRIDES) - {"seed"}
    for key in listed:
        sweep.parse_grid([f"{key}=1"])  # accepted (its value is checked against the scenario later)


# -- workers that die ---------------------------------------------------------------------------


def _dies(i: int) -> int:
    """A task: task 2 kills its own process, task 4 ends it with exit code 3; the others return i."""
    if i == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    if i == 4:
        os._exit(3)
    return i


def test_a_dead_worker_costs_only_its_own_task():
    results, lost = {}, {}
    done = executor.execute(_dies, [(i,) for i in range(8)], workers=2, on_result=results.__setitem__,
                            on_lost=lost.__setitem__)  # fmt: skip
    assert done and results == {i: i for i in (0, 1, 3, 5, 6, 7)}
    assert lost == {2: "worker process died (signal SIGKILL)", 4: "worker process died (exit code 3)"}
    with pytest.raises(executor.WorkerDied, match="exit code 3"):  # a study that cannot record it stops
        executor.execute(_dies, [(4,)], workers=1, on_result=results.__setitem__)


def _slow(i: int, started: str) -> int:
    """A task that notes its start in the folder ``started`` and takes 1 s."""
    (Path(started) / str(i)).touch()
    time.sleep(1.0)
    return i


def test_a_task_sent_ahead_does_not_run_after_the_stop(tmp_path):
    # each worker holds its running task and the next; once stop() is true no worker begins another
    # (stop() turns true while the first two run, polled within 0.2 s: before either ends)
    results: dict[int, int] = {}
    done = executor.execute(_slow, [(i, str(tmp_path)) for i in range(8)], workers=2, on_result=results.__setitem__,
                            stop=lambda: any(tmp_path.iterdir()))  # fmt: skip
    started = {int(p.name) for p in tmp_path.iterdir()}
    assert not done and started == set(results) == {0, 1}


def test_a_worker_that_dies_holding_a_task_sent_ahead_hands_it_on():
    # one worker: task 2 runs while task 3 waits in its pipe; task 3 goes to the next worker and runs
    results, lost = {}, {}
    done = executor.execute(_dies, [(i,) for i in range(6)], workers=1, on_result=results.__setitem__,
                            on_lost=lost.__setitem__)  # fmt: skip
    assert done and results == {0: 0, 1: 1, 3: 3, 5: 5} and set(lost) == {2, 4}


def test_a_lost_run_counts_as_failed_and_never_as_collision_free():
    config = {"controller.gamma": 0.1}
    ran = {"config": sweep.config_id(config), "outcome": "reached", "contacts": 0, "min_center_clearance": 0.5}
    rows = [ran, ran, sweep.lost_row(config, 2, "worker process died (exit code 3)")]
    (agg,) = sweep.aggregate(rows, [config])
    assert agg["runs"] == 3 and agg["lost"] == 1 and agg["aborted"] == 1 and agg["failed"] == 1
    assert agg["failure_rate_upper95"] == pytest.approx(binomtest(1, 3).proportion_ci(method="exact").high)
    # the collision rate is over the two runs whose contacts were measured
    assert agg["collided"] == 0 and agg["collision_rate_upper95"] == pytest.approx(1 - 0.025 ** (1 / 2))
    (none,) = sweep.aggregate(rows[2:], [config])
    assert none["collision_rate"] is None and none["collision_rate_upper95"] is None and none["failure_rate"] == 1


_DYING = '''
import os
import sys

import numpy as np


def _seed():
    """The seed of the run building this controller (the protocol does not pass it: read off the stack)."""
    frame = sys._getframe()
    while frame is not None:
        sc = frame.f_locals.get("sc")
        if hasattr(sc, "noise"):
            return sc.noise.seed
        frame = frame.f_back
    raise RuntimeError("no scenario on the stack")


class Dies:
    output = "v"

    def __init__(self, context):
        self.seed = _seed()

    def __call__(self, obs):
        if self.seed == 1 and obs.t > 0.2:
            os._exit(3)
        return np.zeros(4)
'''


@pytest.mark.parametrize("dask", [None, pytest.param("local", marks=pytest.mark.slow)])
def test_a_controller_that_kills_its_worker_is_an_aborted_row(tmp_path, dask):
    (tmp_path / "dying.py").write_text(textwrap.dedent(_DYING))
    scenario = tmp_path / "paper.toml"
    scenario.write_text(PAPER.read_text().replace('solver = "rti"', 'solver = "dying:Dies"'))
    args = ["sweep", str(scenario), "--seeds", "0:3", "--grid", "duration=0.5", "--workers", "2", "--out", "S",
            "--trust-code"]  # fmt: skip
    r = _cli(*args, *(["--dask", dask] if dask else []), cwd=tmp_path)
    assert r.returncode == 1 and "1 task lost its worker process" in _one_line(r.stderr)
    rows = {row["seed"]: row for row in sweep.Journal.read(tmp_path / "S" / "runs.jsonl")}
    assert sorted(rows) == [0, 1, 2]
    assert rows[1]["outcome"] == "aborted" and rows[1]["reason"].startswith("worker process died")
    if dask is None:
        assert rows[1]["reason"] == "worker process died (exit code 3)"
    assert rows[0]["outcome"] == rows[2]["outcome"] == "timeout" and rows[0]["samples"] == 10
    (agg,) = json.loads((tmp_path / "S" / "aggregate.json").read_text())
    assert agg["runs"] == 3 and agg["lost"] == 1 and agg["failed"] == 1
