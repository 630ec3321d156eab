"""``vtol-mj sweep``: grids, seeds, aggregates, executors, resume and interruption."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from scipy.stats import binomtest

from vtol_mj.sim.metrics import TIMING_FIELDS, Outcome, Summary, is_timing
from vtol_mj.sim.scenario import ScenarioError, load_scenario
from vtol_mj.studies import sweep

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"
#: Short noisy runs: 1 s of the paper's task, so a sweep of a few runs takes seconds. No wall-time
#: budget: a sample cut short by a loaded machine would change a run's path, and rows are compared.
QUICK = ["--grid", "duration=1.0", "--grid", "noise_var=0.05", "--grid", "controller.time_budget=inf"]


def _cli(*args, cwd, **kw):
    return subprocess.run(
        [sys.executable, "-m", "vtol_mj.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=600, **kw
    )


def test_grid_keys_values_and_seeds():
    grid = sweep.parse_grid(
        ["gamma=0.05,0.1", "horizon=10,20", "safety=cbf,ed", "obstacles.0.radius=1.5", "noise_var=0.05"]
    )
    assert grid == {
        "controller.gamma": [0.05, 0.1],
        "controller.horizon": [10, 20],
        "controller.safety": ["cbf", "ed"],
        "obstacles.0.radius": [1.5],
        "noise.variance": [0.05],
    }
    assert sweep.parse_seeds("0:100") == range(0, 100) and sweep.parse_seeds("7") == range(7, 8)
    configs = sweep.configurations(load_scenario(PAPER), grid)
    assert len(configs) == 8 and configs[-1]["controller.safety"] == "ed"
    sc = sweep.scenario_for(load_scenario(PAPER), configs[-1], seed=3)
    assert sc.obstacles[0].radius == 1.5 and sc.noise.seed == 3 and sc.controller.horizon == 20


@pytest.mark.parametrize(
    "specs, seeds, message",
    [
        (["gamma"], "0:1", "--grid: 'gamma': expected KEY=V1,V2"),
        (["gamma=0.1,"], "0:1", "empty value"),
        (["gamma=0.1", "controller.gamma=0.2"], "0:1", "given twice"),
        (["gamma=2"], "0:1", "controller.gamma"),
        (["obstacles.3.radius=1"], "0:1", "obstacles.3.radius: no such field"),
        (["controller.gama=0.1"], "0:1", "did you mean 'gamma'"),
        ([], "5:2", "--seeds"),
        ([], "a:b", "--seeds"),
    ],
)
def test_bad_grid_and_seeds_are_named(specs, seeds, message):
    with pytest.raises(ScenarioError) as info:
        sweep.configurations(load_scenario(PAPER), sweep.parse_grid(specs))
        sweep.parse_seeds(seeds)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_aggregate_counts_and_the_exact_upper_bound():
    configs = [{"controller.gamma": 0.1}, {"controller.gamma": 0.3}]
    a, b = (sweep.config_id(c) for c in configs)
    rows = [
        {
            "config": a,
            "outcome": "reached",
            "contacts": 0,
            "min_center_clearance": 0.8 + 0.01 * i,
            "min_geometric_clearance": 0.4,
            "step_time_ms.median": 1.0,
            "step_time_ms.p95": 2.0,
            "step_time_ms.p99": 3.0 + i,
            "step_time_ms.max": 4.0,
        }
        for i in range(8)
    ] + [
        {
            "config": b,
            "outcome": o,
            "contacts": c,
            "min_center_clearance": 0.2,
            "min_geometric_clearance": -0.01 if o == "collided" else 0.1,
            "step_time_ms.median": 1.0,
            "step_time_ms.p95": 2.0,
            "step_time_ms.p99": 3.0,
            "step_time_ms.max": 4.0,
        }
        for o, c in [("collided", 3), ("reached", 0), ("timeout", 0), ("aborted", 0), ("invalid", None)]
    ]
    rows[-1] = {"config": b, "outcome": "invalid", "reason": "start.position: ..."}
    first, second = sweep.aggregate(rows, configs)
    assert first["runs"] == 8 and first["collided"] == 0 and first["success_rate"] == 1.0
    assert first["collision_rate_upper95"] == pytest.approx(binomtest(0, 8).proportion_ci(method="exact").high)
    assert first["collision_rate_upper95"] == pytest.approx(1 - 0.025 ** (1 / 8))  # closed form for 0 of n
    assert first["min_center_clearance.min"] == pytest.approx(0.8) and first["step_time_ms.p99"] == 10.0
    # The invalid row (a scenario that could not be flown) is no run: not counted as collision-free.
    assert second["runs"] == 4 and second["invalid"] == 1 and second["collided"] == 1 and second["success_rate"] == 0.25
    assert second["aborted"] == 1 and second["failed"] == 2 and second["failure_rate"] == 0.5
    assert second["failure_rate_upper95"] == pytest.approx(binomtest(2, 4).proportion_ci(method="exact").high)


def test_verdicts_are_the_outcomes_and_invalid():
    assert {v.value for v in sweep.Verdict} == {o.value for o in Outcome} | {"invalid"}
    assert sweep.Verdict.of({"outcome": "collided"}) is sweep.Verdict.COLLIDED
    with pytest.raises(ValueError):
        sweep.Verdict.of({"outcome": "crashed"})


def test_timing_fields_are_summary_fields_and_name_their_flattened_keys():
    assert set(TIMING_FIELDS) <= set(Summary.__dataclass_fields__)
    assert is_timing("step_time_ms.p95") and is_timing("deadline_misses") and not is_timing("contacts")


def test_a_journal_line_without_a_verdict_is_not_a_row(tmp_path):
    journal = tmp_path / "runs.jsonl"
    rows = [{"task": "a", "outcome": "reached"}, {"task": "b", "outcome": "crashed"}, {"task": "c"}]
    journal.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert sweep.Journal.read(journal) == rows[:1]  # the others run again


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _untimed(row):
    return {k: v for k, v in row.items() if not is_timing(k)}


@pytest.mark.slow
def test_sweep_writes_rows_and_aggregates_and_dask_gives_the_same_rows(tmp_path):
    args = ["sweep", str(PAPER), "--grid", "gamma=0.1,0.3", "--seeds", "0:2", *QUICK]
    pool = _cli(*args, "--out", "pool", "--workers", "2", cwd=tmp_path)
    assert pool.returncode == 0, pool.stderr
    rows = _rows(tmp_path / "pool" / "runs.csv")
    assert len(rows) == 4 and len({r["task"] for r in rows}) == 4
    agg = json.loads((tmp_path / "pool" / "aggregate.json").read_text())
    assert [a["runs"] for a in agg] == [2, 2] and [a["controller.gamma"] for a in agg] == [0.1, 0.3]
    assert len(_rows(tmp_path / "pool" / "aggregate.csv")) == 2
    dask = _cli(*args, "--out", "dask", "--dask", "local", "--workers", "2", cwd=tmp_path)
    assert dask.returncode == 0, dask.stderr
    assert [_untimed(r) for r in _rows(tmp_path / "dask" / "runs.csv")] == [_untimed(r) for r in rows]


def test_resume_runs_only_the_missing_tasks(tmp_path):
    args = ["sweep", str(PAPER), "--seeds", "0:3", *QUICK, "--out", "s", "--workers", "1"]
    assert _cli(*args, cwd=tmp_path).returncode == 0
    journal = tmp_path / "s" / "runs.jsonl"
    lines = journal.read_text().splitlines()
    journal.write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])  # the last row cut mid-line by a kill
    again = _cli(*args, cwd=tmp_path)
    assert again.returncode == 2 and "--resume" in again.stderr  # never overwrites a sweep silently
    resumed = _cli(*args, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    rows = sweep.Journal.read(journal)
    assert sorted(r["seed"] for r in rows) == [0, 1, 2]
    assert [json.loads(x)["task"] for x in lines[:2]] == [r["task"] for r in rows[:2]]  # kept, not re-run
    assert len(_rows(tmp_path / "s" / "runs.csv")) == 3
    other = _cli("sweep", str(PAPER), "--seeds", "0:4", *QUICK, "--out", "s", "--resume", cwd=tmp_path)
    assert other.returncode == 2 and "different sweep" in other.stderr


def test_sigint_stops_a_sweep_keeping_finished_rows(tmp_path):
    args = [
        sys.executable,
        "-m",
        "vtol_mj.cli",
        "sweep",
        str(PAPER),
        "--seeds",
        "0:40",
        *QUICK,
        "--out",
        "s",
        "--workers",
        "2",
    ]
    p = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    journal = tmp_path / "s" / "runs.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not journal.exists() or journal.read_text().count("\n") < 2):
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "--resume" in err and "Traceback" not in err
    rows = _rows(tmp_path / "s" / "runs.csv")
    assert 2 <= len(rows) < 40 and (tmp_path / "s" / "aggregate.json").exists()
    assert len(rows) == journal.read_text().count("\n")


def test_bad_sweep_input_exits_2_and_writes_nothing(tmp_path):
    for args in (["--grid", "gamma=5"], ["--seeds", "3:1"], ["--grid", "nonsense"], ["--workers", "0"], ["--resume"]):
        r = _cli("sweep", str(PAPER), *args, cwd=tmp_path)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, args
    assert not (tmp_path / "logs").exists()
    assert os.listdir(tmp_path) == []
