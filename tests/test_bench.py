"""``vtol-mj bench``: the obstacle fields, a row as the median of its repetitions, the ratios per repetition,
the run order, a tiny real bench, the output formats."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vtol_mj.io.channels import strict_json
from vtol_mj.sim.scenario import load_scenario, with_overrides
from vtol_mj.studies import bench

ROOT = Path(__file__).resolve().parent.parent
PAPER = load_scenario(ROOT / "scenarios" / "paper.toml")
KEYS = {
    "method",
    "horizon",
    "obstacles",
    "step_ms",
    "solve_ms",
    "real_time_factor",
    "path_length",
    "min_center_clearance",
    "ratios",
}


@pytest.mark.parametrize("count", bench.OBSTACLE_COUNTS)
def test_obstacle_fields_keep_the_paper_obstacle_and_the_way_open(count):
    sc = bench.obstacle_field(PAPER, count)
    assert len(sc.obstacles) == count and sc.obstacles[0] == PAPER.obstacles[0]
    start, goal = np.array(sc.start.position), np.array(sc.goal.position)
    axis = (goal - start) / np.linalg.norm(goal - start)
    for ob in sc.obstacles[1:]:
        d = np.array(ob.center) - start
        off_line = np.linalg.norm(d - (d @ axis) * axis)
        assert off_line == pytest.approx(2.0) and off_line - ob.radius > 1.42  # the vehicle passes beside it


def test_path_length_of_a_polyline():
    assert bench.path_length(np.array([[0, 0, 0], [3, 4, 0], [3, 4, 2.0]])) == pytest.approx(7.0)


def _run(method, n, o, median, clearance=0.8, path=10.0, wall=1.0, misses=0, split=None):
    """A synthetic run as :func:`bench.measure` gives it."""
    return {"method": method, "horizon": n, "obstacles": o, "qp_solver": None, "nlp_solver": None,
            "outcome": "reached", "path_length": path, "min_center_clearance": clearance, "fallbacks": 0,
            "slack_steps": 0, "time_to_goal": 9.0,
            "timing": {"step_ms": {"median": median, "p95": 2 * median, "p99": 3 * median, "max": 4 * median},
                       "solve_ms": {"median": median / 2, "p95": median, "p99": median, "max": median},
                       "real_time_factor": 20.0 / wall, "wall_time_s": wall, "simulated_time_s": 20.0,
                       "samples": 400, "deadline_misses": misses, "time_budget_cuts": 0,
                       "split_ms": split}}  # fmt: skip


def _row(method, n, o, medians, clearance=0.8):
    """A row of one synthetic run per repetition, its median step times ``medians``."""
    return bench.combine([_run(method, n, o, m, clearance) for m in medians])


def test_a_row_is_the_median_of_its_repetitions_with_its_spread():
    parts = ({"qp_solves": 0.2, "physics": 0.5}, {"qp_solves": 0.4, "physics": 0.7}, {"qp_solves": 0.3, "physics": 0.5})
    runs = [_run("rti", 20, 1, m, misses=d, split=sp) for m, d, sp in zip((1.0, 1.2, 0.9), (0, 2, 1), parts)]
    row = bench.combine(runs)
    assert row["step_ms"] == pytest.approx({"median": 1.0, "p95": 2.0, "p99": 3.0, "max": 4.0})
    assert row["solve_ms"]["median"] == pytest.approx(0.5)
    assert row["spread"]["step_median"] == pytest.approx(0.2) and row["spread"]["step_p99"] == pytest.approx(0.2)
    assert row["split_ms"] == pytest.approx({"qp_solves": 0.3, "physics": 0.5})
    assert row["deadline_misses"] == 3  # every repetition's misses count for --check
    assert row["repeatable"] and row["differs"] == [] and row["path_length"] == 10.0 and "timing" not in row
    assert [t["step_ms"]["median"] for t in row["repetitions"]] == [1.0, 1.2, 0.9]
    moved = bench.combine([_run("rti", 20, 1, 1.0), _run("rti", 20, 1, 1.0, path=10.5, clearance=0.7)])
    assert not moved["repeatable"] and moved["differs"] == ["path_length", "min_center_clearance"]
    assert moved["path_length"] == 10.0  # the first repetition's
    assert bench.combine([_run("qcqp", 20, 1, 1.0)] * 2)["split_ms"] is None


def test_ratios_are_taken_per_repetition_at_the_same_horizon_and_obstacle_count():
    """Ratios of the rows of one repetition, their median: here 20 in every repetition, though the
    medians across repetitions (0.5 and 20) give 40."""
    rows = [
        _row("rti", 20, 1, [0.5, 1.0, 0.25], 0.80),
        _row("qcqp", 20, 1, [10.0, 20.0, 5.0], 0.81),
        _row("nmpc", 20, 1, [50.0, 100.0, 20.0], 1.0),
        _row("rti", 40, 1, [1.0, 2.0, 0.5], 0.9),
        _row("qcqp", 40, 1, [30.0, 60.0, 15.0], 0.9),
        _row("cbf-qp", None, 1, [0.25, 0.5, 0.125], 0.7),
        _row("rti", 20, 16, [2.0, 3.0, 1.0], 0.5),
    ]
    bench.add_ratios(rows)
    assert rows[0]["ratios"] == pytest.approx({"speedup_vs_qcqp": 20.0, "speedup_p99_vs_qcqp": 20.0,
                                               "clearance_minus_qcqp": -0.01, "speedup_vs_nmpc": 100.0,
                                               "speedup_p99_vs_nmpc": 100.0, "clearance_minus_nmpc": -0.2,
                                               "best_speedup_vs_qcqp": 20.0, "best_speedup_p99_vs_qcqp": 20.0,
                                               "best_speedup_vs_nmpc": 80.0,
                                               "best_speedup_p99_vs_nmpc": 80.0})  # fmt: skip
    assert rows[0]["ratio_spread"]["speedup_vs_qcqp"] == pytest.approx(0.0)
    assert rows[0]["ratio_spread"]["speedup_vs_nmpc"] == pytest.approx(0.2)  # 100, 100, 80
    assert rows[3]["ratios"] == pytest.approx({"speedup_vs_qcqp": 30.0, "speedup_p99_vs_qcqp": 30.0,
                                               "clearance_minus_qcqp": 0.0, "best_speedup_vs_qcqp": 30.0,
                                               "best_speedup_p99_vs_qcqp": 30.0})  # fmt: skip
    assert rows[5]["ratios"]["speedup_vs_qcqp"] == pytest.approx(40.0)  # cbf-qp against N = 20
    assert "speedup_vs_qcqp" not in rows[1]["ratios"] and rows[6]["ratios"] == {}
    assert rows[0]["best_ms"] == pytest.approx({"median": 0.25, "p99": 0.75})  # the least repetition
    assert rows[0]["ratios"]["best_speedup_vs_nmpc"] == pytest.approx(80.0)  # 20 / 0.25, not a median of ratios
    growth, spread = bench.growth(rows)
    assert {k: v for k, v in growth.items() if not k.startswith("best_")} == pytest.approx(
        {"rti_N40_over_N20": 2.0, "rti_16obs_over_1obs": 4.0}  # 4, 3, 4
    )
    assert growth["best_rti_16obs_over_1obs"] == pytest.approx(4.0)  # 1.0 / 0.25
    assert spread == pytest.approx({"rti_N40_over_N20": 0.0, "rti_16obs_over_1obs": 0.25})


def test_the_recording_is_measured_against_its_row_in_each_repetition():
    plain = bench.combine([_run("rti", 20, 1, 1.0, wall=w) for w in (1.0, 2.0, 1.0)])
    recorded = [_run("rti", 20, 1, 1.0, wall=w) for w in (1.5, 2.6, 1.3)]
    rec = bench.recording(recorded, plain)
    assert rec["overhead"] == pytest.approx(1.3) and rec["spread"]["overhead"] == pytest.approx(0.2 / 1.3)
    assert rec["ms_per_sample"] == pytest.approx(1e3 * 0.5 / 400)  # 0.5, 0.6, 0.3 s over 400 samples
    assert rec["wall_time_s"] == pytest.approx(1.5) and rec["repeatable"] and rec["row"] == "rti N=20 obstacles=1"
    assert not bench.recording([_run("rti", 20, 1, 1.0, path=9.0)] * 3, plain)["repeatable"]


def test_the_bench_runs_every_row_once_untimed_then_interleaved():
    rows = bench.rows_to_run(quick=True)
    jobs = bench.schedule(rows, 3)
    runs = [(j.row, j.recording) for j in jobs]
    one = [(row, False) for row in rows] + [(bench.RECORDED, True)]
    assert runs == one * 4 and [j.repetition for j in jobs] == [r for r in (-1, 0, 1, 2) for _ in one]
    assert len(bench.schedule(rows, 2, warmup=False)) == 2 * len(one)


def test_a_tiny_bench_agrees_with_itself_in_everything_but_time(tmp_path):
    """Two repetitions of the quick rows (half a second each): every row repeated the same run, its timing
    the median of the two, its ratios and the fast path's split there; the output plain data."""
    short = with_overrides(PAPER, duration=0.5)
    result = bench.bench(short, quick=True, recording_dir=str(tmp_path), repeat=2, warmup=0.25)
    rows = result["rows"]
    assert [(r["method"], r["horizon"], r["obstacles"]) for r in rows] == [
        (row.label, None if row.method == "cbf-qp" else row.horizon, row.obstacles)
        for row in bench.rows_to_run(quick=True)
    ]
    for r in rows:
        assert KEYS <= set(r) and r["repeatable"], bench.describe(r)
        reps = r["repetitions"]
        assert len(reps) == 2 and r["deadline_misses"] == reps[0]["deadline_misses"] + reps[1]["deadline_misses"]
        low, high = sorted(t["step_ms"]["median"] for t in reps)
        assert r["step_ms"]["median"] == pytest.approx((low + high) / 2)
        assert low == pytest.approx(r["step_ms"]["median"] * (1 - r["spread"]["step_median"]))
        assert (r["split_ms"] is not None) == r["method"].startswith("rti"), bench.describe(r)
        for t in reps:
            if t["split_ms"] is not None:  # the parts add up to the loop's wall time per sample
                assert sum(t["split_ms"].values()) == pytest.approx(1e3 * t["wall_time_s"] / t["samples"])
                assert t["split_ms"]["qp_solves"] > 0 and t["split_ms"]["physics"] > 0
    best = {f"best_speedup{p99}_vs_{ref}" for p99 in ("", "_p99") for ref in ("qcqp", "nmpc")}
    assert {"speedup_vs_qcqp", "speedup_vs_nmpc"} <= set(rows[0]["ratios"]) <= set(rows[0]["ratio_spread"]) | {
        "clearance_minus_qcqp", "clearance_minus_nmpc"} | best  # fmt: skip
    grown = {"rti_N40_over_N20", "rti_16obs_over_1obs"}
    assert set(result["growth_spread"]) == grown and set(result["growth"]) == grown | {f"best_{g}" for g in grown}
    assert result["recording"]["repeatable"] and result["repeat"] == 2 and result["warmup_s"] == 0.25
    m = result["machine"]
    assert m["affinity"] == sorted(os.sched_getaffinity(0)) and len(m["load_before"]) == len(m["load_after"]) == 3
    text = bench.table(result)
    assert "| rti | 20 | 1 |" in text and "QP solves" in text and "repeatable: every row" in text and "mujoco" in text
    strict_json(result)  # plain data


def test_quick_set_holds_what_the_issue_names():
    rows = bench.rows_to_run(quick=True)
    named = {("rti", 20, 1, None), ("rti", 20, 1, "osqp"), ("qcqp", 20, 1, None), ("nmpc", 20, 1, None),
             ("nmpc", 20, 1, "ipopt")}  # fmt: skip
    assert named <= set(rows)
    full = bench.rows_to_run(quick=False)
    # Per obstacle count: 3 methods x 3 horizons, the other QP and NLP solvers at N = 20, cbf-qp.
    assert len(full) == 3 * (3 * 3 + 2 + 1) and len(set(full)) == len(full)


def test_bench_rejects_a_bad_scenario_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration = -1\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [1, 0, 0]\n')
    p = subprocess.run(
        [sys.executable, "-m", "vtol_mj.cli", "bench", "--quick", "--scenario", str(bad)],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "duration" in p.stderr and not p.stdout
