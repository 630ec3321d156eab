"""What a person sees in the terminal: the usage lines, the summary's words and width, the files named."""

import subprocess
import sys
from pathlib import Path

import pytest

import vtol_mj
from vtol_mj.cli import WIDTH, _summary_lines, build_parser, main
from vtol_mj.control.options import libraries
from vtol_mj.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def summary():
    return vtol_mj.run(load_scenario(PAPER), duration=0.5).summary.as_dict()


def test_choices_are_in_the_usage_line_and_checked_first(capsys):
    usage = build_parser()._subparsers._group_actions[0].choices["run"].format_usage()  # type: ignore[union-attr]
    assert "--safety {cbf,ed}" in usage and "--solver {rti,qcqp,cbf-qp,nmpc,MODULE:CLASS}" in usage
    with pytest.raises(SystemExit) as e:
        main(["run", str(PAPER), "--safety", "cbff"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "invalid choice: 'cbff'" in err


def test_plain_vtol_mj_prints_what_it_can_do():
    r = subprocess.run([sys.executable, "-m", "vtol_mj.cli"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert "usage: vtol-mj" in r.stderr and all(c in r.stderr for c in ("run", "replay", "report", "bench", "sweep"))


def test_version():
    r = subprocess.run([sys.executable, "-m", "vtol_mj.cli", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"vtol-mj {vtol_mj.__version__}"


def test_the_summary_fits_80_columns_and_names_every_file(summary, tmp_path):
    files = [tmp_path / "a-rather-long-folder-name" / n for n in ("summary.json", "run.mcap", "run.rrd")]
    long = dict(
        summary, reason="disk full (log writer: OSError: [Errno 28] No space left on device)", outcome="aborted"
    )
    for s in (summary, long):
        lines = _summary_lines(s, files)
        # Only a path longer than the terminal may overrun it, alone on its line (never broken).
        assert all(len(line) <= WIDTH or len(line.split()) <= 2 for line in lines), lines
        # A row goes on to its next line after a comma, so that no clause ("yaw 2%") is split, unless
        # the clause is longer than the line.
        for prev, line in zip(lines, lines[1:]):
            if line.startswith(" " * 18):
                assert prev.endswith(",") or len(prev) + 1 + len(line.strip().split(", ")[0]) > WIDTH, (prev, line)
        text = " ".join(" ".join(lines).split())
        assert f"{files[0].parent}/: summary.json, run.mcap, run.rrd" in text


def test_the_summary_says_what_it_means(summary):
    one = dict(summary, slack_steps=1, failed_solves=1, contacts=0)
    text = " ".join(_summary_lines(one, []))
    assert "slack at 1 sample," not in text and "slack at 1 sample" in text and "1 failed solve," in text
    assert "0 contact steps" in text and "gamma = 0.1" in text
    ed = dict(summary, safety="ed")
    assert "gamma" not in " ".join(_summary_lines(ed, []))
    kinds = dict.fromkeys(summary["fallback_kinds"], 0)
    replaced = dict(summary, fallbacks=4, fallback_kinds={**kinds, "exact": 3, "hover": 1})
    text = " ".join(" ".join(_summary_lines(replaced, [])).split())
    assert "4 plans replaced (3 re-solved exactly, 1 braked to hover)" in text


def test_replay_does_not_overwrite_without_force(tmp_path):
    out = tmp_path / "D"
    assert subprocess.run([sys.executable, "-m", "vtol_mj.cli", "run", str(PAPER), "--duration", "0.3", "--out",
                           str(out)], capture_output=True, timeout=600).returncode == 1  # fmt: skip
    before = (out / "run.rrd").stat().st_mtime_ns
    r = subprocess.run([sys.executable, "-m", "vtol_mj.cli", "replay", str(out / "run.mcap")], capture_output=True,
                       text=True, timeout=600)  # fmt: skip
    assert r.returncode == 2 and "--force" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert (out / "run.rrd").stat().st_mtime_ns == before
    r = subprocess.run([sys.executable, "-m", "vtol_mj.cli", "replay", str(out / "run.mcap"), "--force"],
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert r.returncode == 0 and (out / "run.rrd").stat().st_mtime_ns != before


def test_a_list_that_ends_at_the_last_column_is_not_split_inside_an_entry(summary):
    """The probe's Menagerie-style run: "thrust3 28%" ended at column 80, and its comma made 81, so the line was
    broken inside the entry ("thrust3\\n 28%,")."""
    names = ("thrust1", "thrust2", "thrust3", "thrust4")
    s = dict(summary, max_actuator_fraction=dict(zip(names, (0.32, 0.30, 0.28, 0.29))),
             actuator_saturated_steps=dict.fromkeys(names, 0))  # fmt: skip
    lines = _summary_lines(s, [])
    assert all(len(line) <= WIDTH for line in lines), lines
    assert not any(line.strip().startswith("28%") for line in lines), lines
    assert any(line.strip() == "thrust3 28%, thrust4 29%" for line in lines), lines


@pytest.mark.parametrize(
    "solver, says, never",
    [("rti", "MPC-CBF (the fast path: real-time iteration of QPs on DAQP)", ()),
     ("qcqp", "MPC-CBF (the exact QCQP on IPOPT)", ()),
     ("cbf-qp", "CBF-QP safety filter", ("MPC-", "max constraint violation", "max slack", "slack at")),
     ("mine:Ctl", "your controller mine:Ctl", ("MPC-", "N = 20", "max constraint violation", "failed solve")),
     ("nmpc", "NMPC with the discrete CBF on the rigid body (baseline, on fatrop)", ("linear model",))],
)  # fmt: skip
def test_the_summary_names_the_method_that_flew(summary, solver, says, never):
    qp, nlp = libraries(solver, "daqp", "fatrop", False)
    text = " ".join(" ".join(_summary_lines(dict(summary, solver=solver, qp_solver=qp, nlp_solver=nlp), [])).split())
    assert says in text
    assert not [word for word in never if word in text]


def test_what_json_prints_is_strict_json(summary):
    """``--json``, ``replay --summary``, ``bench --json``, the sweep's journal and aggregates: a non-finite number
    is null, never ``Infinity`` or ``NaN`` (which JSON has not)."""
    import json

    from vtol_mj.cli import _json
    from vtol_mj.studies.sweep import flatten

    text = _json(dict(summary, max_constraint_violation=float("inf"), max_torque=[float("nan"), 1.0]))
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert data["max_constraint_violation"] is None and data["max_torque"] == [None, 1.0]
    assert flatten({"a": [float("inf")]}) == {"a": "[null]"}
