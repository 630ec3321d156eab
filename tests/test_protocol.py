"""Fly your own controller: the protocol, the example in scenarios/, and its place in run, bench and sweep."""

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import vtol_mj
from vtol_mj.control.protocol import Controller
from vtol_mj.control.registry import resolve
from vtol_mj.sim.scenario import ScenarioError, from_dict, load_scenario
from vtol_mj.studies import bench

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "scenarios" / "paper-waypoint.toml"


def _cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "vtol_mj.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=900
    )


def test_the_example_flies_the_paper_task_through_the_cli(tmp_path):
    r = _cli("run", str(EXAMPLE), "--json", "--no-rrd", "--out", "out", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["solver"] == "waypoint_lqr:WaypointLqr" and s["outcome"] == "reached"
    assert s["contacts"] == 0 and s["min_geometric_clearance"] > 0.1
    assert s["max_prediction_error"] < 1e-3  # the DFL turned the controller's v into the chain's motion
    assert (tmp_path / "out" / "run.mcap").stat().st_size > 0
    cls = resolve("waypoint_lqr:WaypointLqr", EXAMPLE.parent)
    assert cls.output == "v" and isinstance(cls.__new__(cls), Controller)


def test_a_direct_controller_drives_the_actuators(tmp_path):
    """An ``output = "u"`` controller (hover thrust, a PD on attitude and height) from a module beside the
    scenario: flown by the harness, clipped to the actuator ranges, measured like the others."""
    (tmp_path / "hold.py").write_text(
        textwrap.dedent("""
        import numpy as np

        class Hold:
            output = "u"

            def __init__(self, context):
                self.m, self.to_ctrl = context.vehicle.mass, context.vehicle.to_ctrl
                self.calls = 0

            def __call__(self, obs):
                self.calls += 1
                x = obs.x
                thrust = self.m * (9.81 - 4.0 * (x[2] - 1.0) - 3.0 * x[8])
                return self.to_ctrl(np.array([thrust, *(-(20.0 * x[3:6] + 5.0 * x[9:12]))]))
        """)
    )
    hold = {"name": "hold", "duration": 2.0, "start": {"position": [0, 0, 1]}, "goal": {"position": [0, 0, 1]},
            "obstacles": [{"center": [3, 0, 1], "radius": 1}], "controller": {"solver": "hold:Hold"}}  # fmt: skip
    sc = from_dict(hold, source_dir=str(tmp_path))
    r = vtol_mj.run(sc, trust_code=True)
    assert r.summary.outcome == "reached" and r.summary.contacts == 0
    assert r.summary.min_center_clearance == pytest.approx(2.0, abs=1e-3)
    assert np.all(np.isnan(r.trace.v)) and r.summary.samples == 40


def test_a_controller_package_beside_the_scenario_flies_with_its_relative_imports(tmp_path):
    """``controller.solver = "mypkg:Lqr"`` names a package (``mypkg/__init__.py``) whose modules import each other
    relatively, and ``"mypkg.law:Lqr"`` a module of it: both fly (a package was refused: no ``mypkg.py``)."""
    pkg = tmp_path / "mypkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .law import Lqr\n")
    (pkg / "law.py").write_text(
        textwrap.dedent("""
        from .gains import ACTIVE

        class Lqr:
            output = "v"

            def __init__(self, context):
                self.problem = context.problem

            def __call__(self, obs):
                return ACTIVE * self.problem.terminal_law(obs.z, obs.z_ref)
        """)
    )
    (pkg / "gains.py").write_text("ACTIVE = 1.0\n")
    data = {"name": "pkg", "duration": 0.5, "start": {"position": [0, 0, 0]}, "goal": {"position": [0.2, 0, 0]}}
    for solver in ("mypkg:Lqr", "mypkg.law:Lqr", "mypkg.law:Lqr"):  # the last from the modules already loaded
        sc = from_dict(data | {"controller": {"solver": solver}}, source_dir=str(tmp_path))
        r = vtol_mj.run(sc, trust_code=True)
        assert r.summary.controller_errors == 0 and r.summary.samples == 10, (solver, r.summary.reason)
    (tmp_path / "s.toml").write_text(
        'name = "pkg"\nduration = 0.5\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [0.2, 0, 0]\n'
        '[controller]\nsolver = "mypkg.law:Lqr"\n'
    )
    r = _cli("run", "s.toml", "--trust-code", "--json", "--no-rrd", "--out", "o", cwd=tmp_path)
    assert json.loads(r.stdout)["controller_errors"] == 0, r.stderr
    with pytest.raises(ScenarioError, match=rf"no nopkg.py or nopkg/__init__.py in {tmp_path}"):
        from_dict(data | {"controller": {"solver": "nopkg:Lqr"}}, source_dir=str(tmp_path))


def test_module_dir_names_the_folder_of_the_controller_module(tmp_path):
    """``controller.module_dir`` (relative to the scenario's folder) is where ``module:Class`` is looked for."""
    (tmp_path / "ctrl").mkdir()
    (tmp_path / "runs").mkdir()
    shutil.copy(ROOT / "scenarios" / "waypoint_lqr.py", tmp_path / "ctrl" / "mine_md.py")
    text = ('name = "md"\nduration = 0.5\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [0.2, 0, 0]\n'
            '[controller]\nsolver = "mine_md:WaypointLqr"\n')  # fmt: skip
    (tmp_path / "runs" / "t.toml").write_text(text)  # without it: beside the scenario, where there is none
    with pytest.raises(ScenarioError, match=rf"no mine_md.py or mine_md/__init__.py in {tmp_path}/runs"):
        load_scenario(tmp_path / "runs" / "t.toml")
    (tmp_path / "runs" / "s.toml").write_text(text + 'module_dir = "../ctrl"\n')
    sc = load_scenario(tmp_path / "runs" / "s.toml")
    assert sc.controller_dir == str(tmp_path / "ctrl")
    assert vtol_mj.run(sc, trust_code=True).summary.controller_errors == 0


@pytest.mark.parametrize(
    "name, match",
    [("nope", "neither a built-in"), ("missing_module:X", "cannot import"), ("waypoint_lqr:Missing", "has no class"),
     ("/tmp/evil:X", "not a path"), ("../evil:X", "not a path"), ("json.decoder:X", "has no class")],
)  # fmt: skip
def test_a_bad_controller_name_is_one_line(name, match):
    """Refused with one line: when the scenario is validated (nothing imported: a name and a file beside it, or an
    installed module), or, for what only an import can tell (the class), when the run is built."""
    data = {
        "name": "x",
        "duration": 1.0,
        "start": {"position": [0, 0, 0]},
        "goal": {"position": [1, 0, 0]},
        "controller": {"solver": name},
    }
    with pytest.raises(ScenarioError, match=match) as err:
        vtol_mj.build(from_dict(data, "x.toml", source_dir=str(EXAMPLE.parent)))
    assert "\n" not in str(err.value) and "controller.solver" in str(err.value)


def test_bad_name_on_the_command_line_exits_2(tmp_path):
    r = _cli("run", str(ROOT / "scenarios" / "paper.toml"), "--solver", "nope:Nope", "--out", "o", cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "controller.solver" in r.stderr
    assert not (tmp_path / "o").exists()


def test_the_example_in_a_sweep_and_the_bench_by_name(tmp_path):
    r = _cli(
        "sweep",
        str(EXAMPLE),
        "--grid",
        "solver=rti,waypoint_lqr:WaypointLqr",
        "--grid",
        "duration=1.0",
        "--seeds",
        "0:1",
        "--out",
        "s",
        "--workers",
        "2",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    rows = [json.loads(x) for x in (tmp_path / "s" / "runs.jsonl").read_text().splitlines()]
    assert sorted(row["solver"] for row in rows) == ["rti", "waypoint_lqr:WaypointLqr"]
    assert all(row["outcome"] == "timeout" and row["contacts"] == 0 for row in rows)
    assert bench.Row("waypoint_lqr:WaypointLqr", 20, 1) in bench.rows_to_run(True, ("waypoint_lqr:WaypointLqr",))
    assert load_scenario(EXAMPLE).controller.solver == "waypoint_lqr:WaypointLqr"
