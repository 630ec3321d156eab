"""``vtol-mj bench``: the obstacle fields, one real row, the ratios, the output formats."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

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


def _row(method, n, o, median, clearance):
    return {"method": method, "horizon": n, "obstacles": o, "step_ms": {"median": median, "p99": 3 * median},
            "min_center_clearance": clearance}  # fmt: skip


def test_ratios_are_taken_at_the_same_horizon_and_obstacle_count():
    rows = [
        _row("rti", 20, 1, 0.5, 0.80),
        _row("qcqp", 20, 1, 10.0, 0.81),
        _row("nmpc", 20, 1, 50.0, 1.0),
        _row("rti", 40, 1, 1.0, 0.9),
        _row("qcqp", 40, 1, 30.0, 0.9),
        _row("cbf-qp", None, 1, 0.25, 0.7),
        _row("rti", 20, 16, 2.0, 0.5),
    ]
    bench.add_ratios(rows)
    assert rows[0]["ratios"] == pytest.approx({"speedup_vs_qcqp": 20.0, "speedup_p99_vs_qcqp": 20.0,
                                               "clearance_minus_qcqp": -0.01, "speedup_vs_nmpc": 100.0,
                                               "speedup_p99_vs_nmpc": 100.0, "clearance_minus_nmpc": -0.2})  # fmt: skip
    assert rows[3]["ratios"] == pytest.approx({"speedup_vs_qcqp": 30.0, "speedup_p99_vs_qcqp": 30.0,
                                               "clearance_minus_qcqp": 0.0})  # fmt: skip
    assert rows[5]["ratios"]["speedup_vs_qcqp"] == pytest.approx(40.0)  # cbf-qp against N = 20
    assert "speedup_vs_qcqp" not in rows[1]["ratios"] and rows[6]["ratios"] == {}
    assert bench.growth(rows) == pytest.approx({"rti_N40_over_N20": 2.0, "rti_16obs_over_1obs": 4.0})


def test_one_real_row_and_the_table():
    short = with_overrides(PAPER, duration=1.0)
    row = bench.measure(short, bench.Row("rti", 10, 4))
    assert KEYS - {"ratios"} <= set(row) and row["obstacles"] == 4 and row["horizon"] == 10
    # A count, not a goal: deadline misses depend on the machine and its load (speed lives in the bench).
    assert row["qp_solver"] == "daqp" and 0 <= row["deadline_misses"] <= 20
    assert set(row["step_ms"]) == {"median", "p95", "p99", "max"}
    assert 0 < row["step_ms"]["median"] <= row["step_ms"]["p95"] <= row["step_ms"]["p99"] <= row["step_ms"]["max"]
    assert row["solve_ms"]["median"] <= row["step_ms"]["median"]  # the step includes the DFL law
    assert 0 < row["path_length"] < 10 and row["real_time_factor"] > 0
    bench.add_ratios([row])
    result = {
        "machine": bench.machine(),
        "scenario": "paper",
        "quick": True,
        "rows": [row],
        "growth": {},
        "recording": {"real_time_factor": 20.0, "wall_time_s": 1.0, "simulated_time_s": 20.0},
    }
    text = bench.table(result)
    assert "| rti | 10 | 4 |" in text and result["machine"]["cores"] >= 1 and "mujoco" in text
    json.dumps(result)  # plain data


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
