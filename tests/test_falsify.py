"""vtol-mj falsify: the search space, the STL requirement and its robustness, the optimizers, the journal and
resume, best.toml and the counterexamples, bad input. Short runs (1-3 s of the paper's task), budgets of 4-6."""

import json
import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vtol_mj.cli import main
from vtol_mj.sim.plant import Plant
from vtol_mj.sim.runner import run
from vtol_mj.sim.scenario import ScenarioError, load_scenario
from vtol_mj.sim.trace import Recorder
from vtol_mj.studies import falsify, optimizers, sweep
from vtol_mj.studies.space import parse_space
from vtol_mj.studies.spec import parse_spec, signals

ROOT = Path(__file__).resolve().parent.parent
ROBUST = (ROOT / "scenarios" / "paper-robust.toml").read_text()


def _scenario(tmp_path: Path, duration: float = 1.0, spec: str = "always (clearance > 0)", space: str = "") -> Path:
    """paper-robust (noisy, filtered) for ``duration`` s, with a [falsify] table."""
    space = space or 'seed = [0, 999]\n"obstacles.0.center" = [[3.0, 3.0, 0.0], [4.0, 4.0, 0.0]]'
    text = ROBUST.replace("duration = 20.0", f"duration = {duration}")
    text += f'\n[falsify]\nspec = "{spec}"\n\n[falsify.space]\n{space}\n'
    path = tmp_path / "case.toml"
    path.write_text(text)
    return path


def _go(problem, out, **kw):
    args = dict(budget=4, optimizer="cma", seed=3, batch=2, resume=False, workers=1, dask=None,
                stop=lambda: False, progress=lambda *a: None)  # fmt: skip
    args.update(kw)
    return falsify.run_falsify(problem, out=out, **args)


def _journal(out: Path) -> list[dict]:
    rows = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    return sorted(rows, key=lambda r: r["index"])


# -- the space -------------------------------------------------------------------------------------


def test_space_maps_the_unit_cube_to_fields():
    base = load_scenario("paper")
    space = parse_space({"seed": [0, 3], "obstacles.0.center": [[3, 3.5, 0], [4, 3.5, 0]],
                         "safety": {"choices": ["cbf", "ed"]}, "gamma": [0.05, 0.2]}, base)  # fmt: skip
    assert [d.name for d in space.dims] == ["noise.seed", "obstacles.0.center.0", "controller.safety",
                                            "controller.gamma"]  # fmt: skip
    assert space.values([0, 0, 0, 0]) == {"noise.seed": 0, "obstacles.0.center": [3.0, 3.5, 0.0],
                                          "controller.safety": "cbf", "controller.gamma": 0.05}  # fmt: skip
    top = space.values([1, 1, 1, 1])
    assert top["noise.seed"] == 3 and top["obstacles.0.center"] == [4.0, 3.5, 0.0] and top["controller.safety"] == "ed"
    assert top["controller.gamma"] == pytest.approx(0.2)
    seeds = {space.values([u, 0, 0, 0])["noise.seed"] for u in np.linspace(0, 1, 101)}
    assert seeds == {0, 1, 2, 3}  # an integer dimension: both bounds included


@pytest.mark.parametrize(
    "table, message",
    [
        ({"nope": [0, 1]}, "falsify.space.nope: no such scenario field"),
        ({"gamma": [0.3, 0.1]}, "falsify.space.gamma: reversed bounds"),
        ({"gamma": [0.0, 0.5]}, "controller.gamma: bound 0.0 out of range"),
        ({"obstacles.0.radius": [0.5, 1e9]}, "obstacles.0.radius: bound 1000000000.0 out of range"),
        ({"seed": [0.5, 3]}, "falsify.space.seed: an integer field"),
        ({"obstacles.0.center": [[3, 3, 0], [4, 4]]}, "falsify.space.obstacles.0.center: expected"),
        ({"gamma": [0.1, "x"]}, "falsify.space.gamma: bounds must be finite numbers"),
        ({"controller": [0, 1]}, "falsify.space.controller: is a section"),
        ({"obstacles.0.center": [[3, 3, 0], [3, 3, 0]]}, "every bound is fixed"),
    ],
)
def test_bad_spaces_name_the_field(table, message):
    with pytest.raises(ScenarioError, match=message.replace(".", r"\.")):
        parse_space(table, load_scenario("paper"))


# -- the requirement -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, message",
    [
        ("always (clearance >", "falsify.spec: does not parse"),
        ("always (speed > 0)", "falsify.spec: unknown signal 'speed'"),
        ("", "falsify.spec: expected a formula"),
        ("always (1 > 0)", "falsify.spec: names no signal"),
    ],
)
def test_bad_specs_are_refused_in_one_line(text, message):
    with pytest.raises(ScenarioError, match=message) as err:
        parse_spec(text)
    assert "\n" not in str(err.value)


def test_bounds_are_seconds():
    t = np.arange(0.0, 20.0 + 1e-9, 0.002)
    g = np.where(t < 16.0, 1.0, 0.1)
    assert parse_spec("eventually[0:15] (goal_error < 0.5)").robustness(t, {"goal_error": g}, 0.002) == -0.5
    assert parse_spec("eventually[0:17] (goal_error < 0.5)").robustness(t, {"goal_error": g}, 0.002) == 0.4


class _Scene(Recorder):
    def begin(self, info):
        self.scene = info["scene"]


def test_robustness_of_always_clearance_is_the_summarys_min_geometric_clearance():
    """Tolerance 0: the signal is Plant.geometric_clearance on the poses the summary takes its minimum over, and
    rtamt's robustness of ``clearance > 0`` is ``clearance - 0``."""
    sc = load_scenario("paper-robust").model_copy(update={"duration": 3.0})
    grab = _Scene()
    result = run(sc, recorder=grab)
    times, sig = signals(Plant(grab.scene), result.trace, np.array(sc.goal.position))
    assert len(times) == result.summary.physics_steps + 1 and times[-1] == pytest.approx(3.0)
    rho = parse_spec("always (clearance > 0)").robustness(times, sig, sc.physics.timestep)
    assert rho == result.summary.min_geometric_clearance
    assert parse_spec("always (center_clearance > 0)").robustness(times, sig, 0.002) == pytest.approx(
        result.summary.min_center_clearance, abs=1e-12
    )
    assert sig["goal_error"][-1] == pytest.approx(result.summary.final_position_error, abs=1e-12)
    assert np.all(sig["tilt"] >= 0) and np.all(sig["tilt"] < np.pi / 2) and np.isfinite(sig["thrust_margin"]).all()


# -- the optimizers --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", optimizers.OPTIMIZERS)
def test_an_optimizer_asks_the_same_points_for_the_same_seed_and_values(name):
    def points(seed):
        opt = optimizers.make(name, 3, seed, batch=4)
        out = []
        for _ in range(3):
            x = opt.ask(4)
            assert x.shape == (4, 3) and np.all((x >= 0) & (x <= 1))
            out.append(x)
            opt.tell([float(np.sum((p - 0.2) ** 2)) if i != 1 else None for i, p in enumerate(x)])
        return np.vstack(out)

    assert np.array_equal(points(1), points(1))
    assert not np.array_equal(points(1), points(2))


# -- the search ------------------------------------------------------------------------------------


def test_pool_of_two_gives_the_journal_of_one_and_best_toml_reflies_bit_for_bit(tmp_path):
    problem = falsify.load_problem(_scenario(tmp_path, duration=1.5))
    one = _go(problem, tmp_path / "one", workers=1)
    two = _go(problem, tmp_path / "two", workers=2)
    assert one.complete and two.complete and len(one.rows) == 4
    assert _journal(tmp_path / "one") == _journal(tmp_path / "two")
    for r in one.rows:
        assert r["robustness"] == r["min_geometric_clearance"]  # always (clearance > 0)
    best = one.best
    assert best is not None and best["robustness"] == min(r["robustness"] for r in one.rows)
    again = load_scenario(tmp_path / "one" / "best.toml")
    assert again.config() == falsify.scenario_at(problem.base, falsify.point_values(best)).config()
    assert falsify.robustness_of(again, problem.spec).robustness == best["robustness"]  # bit for bit
    res = json.loads((tmp_path / "one" / "result.json").read_text())
    assert res["best_robustness"] == best["robustness"] and res["falsified"] is False
    assert (tmp_path / "one" / "convergence.png").stat().st_size > 1000
    assert one.line().startswith("not falsified; best robustness")


def test_best_toml_of_a_users_controller_flies_from_anywhere(tmp_path, monkeypatch):
    # the controller module sits beside the searched scenario, not beside best.toml: best.toml names its folder
    project = tmp_path / "project"
    project.mkdir()
    shutil.copy(ROOT / "scenarios" / "waypoint_lqr.py", project / "mine_best.py")
    text = _scenario(tmp_path, duration=0.5).read_text().replace('solver = "rti"', 'solver = "mine_best:WaypointLqr"')
    assert 'solver = "mine_best:WaypointLqr"' in text
    (project / "case.toml").write_text(text)
    monkeypatch.setenv("VTOL_MJ_TRUST_CODE", "1")
    one = _go(falsify.load_problem(project / "case.toml"), tmp_path / "out", optimizer="random", budget=1)
    assert one.complete and one.rows[0]["outcome"] != "invalid", one.rows
    moved = tmp_path / "elsewhere" / "best.toml"
    moved.parent.mkdir()
    shutil.copy(tmp_path / "out" / "best.toml", moved)
    again = load_scenario(moved)
    assert Path(again.controller_dir) == project.resolve()
    assert falsify.robustness_of(again, parse_spec("always (clearance > 0)")).robustness == one.rows[0]["robustness"]


def test_counterexamples_are_scenario_files_smallest_robustness_first(tmp_path):
    problem = falsify.load_problem(_scenario(tmp_path, spec="always (goal_error < 9.0)"))  # 9.9 m at the start
    result = _go(problem, tmp_path / "f", optimizer="random", budget=3, batch=3, workers=2)
    assert result.first_falsified == 1
    files = sorted((tmp_path / "f" / "counterexamples").iterdir())
    assert len(files) == 3
    rho = [float(f.read_text().split("# robustness ")[1].split()[0]) for f in files]
    assert rho == sorted(rho) and rho[0] == result.best["robustness"] < 0
    sc = load_scenario(files[0])  # a standalone scenario file
    assert falsify.robustness_of(sc, problem.spec).robustness == rho[0]


def test_invalid_points_are_recorded_as_invalid_not_as_robustness(tmp_path):
    # an obstacle at x in [3.5, 7.5], y = 7 (the start's): at x > 6 it covers the start (the scenario refuses
    # it); between about 5.6 and 6 the airframe starts inside it (refused once the scene is built)
    space = '"obstacles.0.center" = [[3.5, 7.0, 0.0], [7.5, 7.0, 0.0]]'
    problem = falsify.load_problem(_scenario(tmp_path, duration=0.5, space=space))
    result = _go(problem, tmp_path / "f", optimizer="random", budget=6, batch=6, workers=2, seed=0)
    invalid = [r for r in result.rows if r["outcome"] == "invalid"]
    assert invalid and len(invalid) < 6
    for r in invalid:
        assert r["robustness"] is None and "obstacles.0" in r["reason"]
        assert r["point.obstacles.0.center"][0] > 5.5
    assert all(r["robustness"] is not None for r in result.rows if r["outcome"] != "invalid")
    assert "invalid" in result.line()


def test_resume_after_a_stop_gives_the_uninterrupted_journal(tmp_path):
    problem = falsify.load_problem(_scenario(tmp_path))
    whole = _go(problem, tmp_path / "whole", optimizer="tpe", budget=6)
    seen = []
    cut = _go(problem, tmp_path / "cut", optimizer="tpe", budget=6,
              progress=lambda done, total, best: seen.append(done), stop=lambda: len(seen) > 3)  # fmt: skip
    assert whole.complete and not cut.complete and 1 <= len(cut.rows) < 6
    with pytest.raises(falsify.FalsifyRefused, match="use --resume"):
        _go(problem, tmp_path / "cut", optimizer="tpe", budget=6)
    with pytest.raises(falsify.FalsifyRefused, match="the seed differs"):
        _go(problem, tmp_path / "cut", optimizer="tpe", budget=6, seed=4, resume=True)
    resumed = _go(problem, tmp_path / "cut", optimizer="tpe", budget=6, resume=True)
    assert resumed.complete and len(resumed.rows) == 6
    assert _journal(tmp_path / "cut") == _journal(tmp_path / "whole")  # each point once, the same values


def test_an_infinite_robustness_survives_the_journal(tmp_path):
    # strict JSON has no infinity: written as null it came back on --resume as a lost run
    row = {"task": "p0", "index": 0, "robustness": math.inf, "outcome": "reached"}
    journal = sweep.Journal(tmp_path / "runs.jsonl")
    journal.append(falsify.journaled(row))
    journal.close()
    (back,) = [falsify.unjournaled(r) for r in sweep.Journal.read(tmp_path / "runs.jsonl")]
    assert back == row
    result = falsify.FalsifyResult(tmp_path, [back], 1, True)
    assert result.best == row and "lost" not in result.line() and "best robustness inf" in result.line()


def test_dask_gives_the_journal_of_the_pool(tmp_path):
    problem = falsify.load_problem(_scenario(tmp_path))
    pool = _go(problem, tmp_path / "pool", optimizer="tpe", budget=4, workers=2)
    dask = _go(problem, tmp_path / "dask", optimizer="tpe", budget=4, workers=2, dask="local")
    assert pool.complete and dask.complete
    assert _journal(tmp_path / "pool") == _journal(tmp_path / "dask")


# -- the command -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "space, extra, message",
    [
        ('spec = "always (clearance > 0)"\n[space]\nnope = [0, 1]', [], "space.nope: no such scenario field"),
        ('spec = "always (clearance > 0)"\n[space]\ngamma = [0.5, 0.1]', [], "space.gamma: reversed bounds"),
        ('spec = "always (clearance >"\n[space]\nseed = [0, 9]', [], "sp.toml.spec: does not parse"),
        ('spec = "always (foo > 0)"\n[space]\nseed = [0, 9]', [], "sp.toml.spec: unknown signal 'foo'"),
        ('spec = "always (clearance > 0)"\nbudget = 3\n[space]\nseed = [0, 9]', [], "sp.toml.budget: unknown key"),
        ('spec = "always (clearance > 0)"\n[space]\nseed = [0, 9]', ["--budget", "0"], "--budget: must be >= 1"),
        ('spec = "always (clearance > 0)"\n[space]\nseed = [0, 9]', ["--optimizer", "ga"], "--optimizer: 'ga'"),
        ('spec = "always (clearance > 0)"\n[space]\nseed = [0, 9]', ["--resume"], "--resume: needs --out"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, monkeypatch, capsys, space, extra, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sp.toml").write_text(space + "\n")
    out = [] if "--resume" in extra else ["--out", "o"]
    budget = [] if "--budget" in extra else ["--budget", "2"]
    assert main(["falsify", "paper", "--space", "sp.toml", *budget, *out, *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vtol-mj: ") and message in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sp.toml"]


def test_a_scenario_without_a_falsify_table_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["falsify", "paper", "--budget", "2", "--out", "o"]) == 2
    assert "no [falsify] table" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_sigint_stops_cleanly_and_resume_goes_on(tmp_path):
    case = _scenario(tmp_path, duration=2.0)
    args = [sys.executable, "-m", "vtol_mj.cli", "falsify", str(case), "--budget", "8", "--batch", "2",
            "--workers", "1", "--optimizer", "cma", "--out", "f"]  # fmt: skip
    p = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    journal = tmp_path / "f" / "runs.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not journal.exists() or journal.read_text().count("\n") < 1):
        time.sleep(0.1)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "--resume --out f" in err and "Traceback" not in err, err
    kept = journal.read_text().count("\n")
    assert 1 <= kept < 8 and (tmp_path / "f" / "result.json").exists()
    again = subprocess.run([*args, "--resume"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "8 of 8 simulations" in again.stdout and journal.read_text().count("\n") == 8


def test_an_out_folder_holding_a_users_file_is_refused_and_left_alone(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "notes.txt").write_text("mine")
    assert main(["falsify", str(_scenario(tmp_path)), "--budget", "2", "--out", "o"]) == 2
    err = capsys.readouterr().err
    assert "notes.txt, which vtol-mj falsify does not write" in err and err.count("\n") == 1
    assert [p.name for p in (tmp_path / "o").iterdir()] == ["notes.txt"]
