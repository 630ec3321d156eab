"""How the bench times (vtol_mj.studies.timing) and what a run measures for it: the run order, the median
across repetitions and its spread, ratios per repetition, pinning, and the QP and physics times a run keeps."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import vtol_mj
from vtol_mj.sim.scenario import load_scenario
from vtol_mj.studies import timing

PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"


def test_the_runs_are_interleaved_after_one_warm_up_of_each():
    order = timing.interleaved("ABC", 2)
    assert order == [(-1, "A"), (-1, "B"), (-1, "C"), (0, "A"), (0, "B"), (0, "C"), (1, "A"), (1, "B"), (1, "C")]
    assert timing.interleaved("AB", 3, warmup=False) == [(0, "A"), (0, "B"), (1, "A"), (1, "B"), (2, "A"), (2, "B")]


def test_the_median_across_repetitions_and_its_spread():
    assert timing.across([1.0, 1.1, 0.95]) == pytest.approx((1.0, 0.1))  # the farthest is 10 % above
    assert timing.across([2.0, 2.0]) == (2.0, 0.0)
    assert timing.across([0.5, 1.0, 4.0, 1.2]) == pytest.approx((1.1, 2.9 / 1.1))  # even count: the middle pair
    assert timing.across([1.0, None]) == (None, None) and timing.across([]) == (None, None)
    assert timing.spread([0.0, 0.0]) is None  # no relative spread about 0


def test_ratios_are_taken_within_each_repetition():
    """The ratio of each repetition's pair, their median: a drift that slows a repetition's rows alike
    leaves its ratio alone (the ratio of the medians across repetitions, 25 / 3.5, would not)."""
    slow, fast = [10.0, 20.0, 30.0, 40.0], [1.0, 4.0, 3.0, 4.0]
    assert timing.ratios(slow, fast) == pytest.approx([10.0, 5.0, 10.0, 10.0])
    assert timing.across(timing.ratios(slow, fast)) == pytest.approx((10.0, 0.5))
    assert timing.ratios([1.0, None, 1.0], [2.0, 1.0, 0.0]) == [0.5, None, None]


def test_pin_holds_the_process_to_one_cpu_and_refuses_one_it_may_not_use():
    allowed = sorted(os.sched_getaffinity(0))
    code = f"from vtol_mj.studies import timing; print(timing.pin({allowed[-1]}))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert p.stdout.strip() == f"[{allowed[-1]}]"  # a subprocess: this one stays unpinned
    with pytest.raises(ValueError, match=r"--pin: CPU \d+ is not one this process may run on"):
        timing.pin(max(allowed) + 1000)
    assert sorted(os.sched_getaffinity(0)) == allowed


@pytest.mark.parametrize("flag", [("--repeat", "0"), ("--pin", "100000")])
def test_bench_refuses_a_bad_repeat_or_cpu_with_one_line(flag):
    p = subprocess.run([sys.executable, "-m", "vtol_mj.cli", "bench", "--quick", *flag], capture_output=True, text=True)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and flag[0] in p.stderr and not p.stdout


def test_a_run_keeps_its_qp_and_physics_times_and_its_log_holds_them(tmp_path):
    """The fast path's QP time is part of its solve time (the check after it too); the physics time is
    measured; both read back from the log. A method that does not measure it has NaN (null in the log),
    as a log written before the field reads."""
    from vtol_mj.io.channels import FIELDS, FLOATS
    from vtol_mj.io.reader import Columns, read_log
    from vtol_mj.io.writer import McapRecorder

    sc = load_scenario(PAPER)
    tr = vtol_mj.run(sc, duration=0.5, recorder=McapRecorder(tmp_path, rrd=False)).trace
    assert np.all(tr.qp_time > 0) and np.all(tr.qp_time <= tr.solve_time) and np.all(tr.solve_time <= tr.step_time)
    assert np.all(tr.physics_time > 0)
    logged = read_log(tmp_path / "run.mcap").trace
    np.testing.assert_array_equal(logged.qp_time, tr.qp_time)
    np.testing.assert_array_equal(logged.physics_time, tr.physics_time)
    other = vtol_mj.run(sc, duration=0.25, solver="cbf-qp").trace
    assert np.all(np.isnan(other.qp_time)) and np.all(other.physics_time > 0)
    columns = Columns(1, 4)
    record = {name: getattr(tr, name)[0] for name, _ in FLOATS if name not in ("qp_time", "physics_time")}
    record.update({name: kind(getattr(tr, name)[0]) for name, kind in FIELDS})
    columns.add({**record, "physics_ctrl": np.zeros((1, 4)), "physics_contacts": [0]})  # a log before the fields
    old = columns.trace(np.zeros(1), np.zeros((1, 7)), np.zeros(0), np.zeros(7), np.zeros(3), np.zeros((1, 1, 3)))
    assert np.isnan(old.qp_time).all() and np.isnan(old.physics_time).all()
