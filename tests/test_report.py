"""``vtol-mj report``: the Fig. 1 set in MuJoCo, figures, report.json and REPORT.md."""

import json
import os
import subprocess
import sys

import pytest

KEYS = {
    "name",
    "safety",
    "solver",
    "horizon",
    "gamma",
    "noise_variance",
    "seed",
    "min_center_clearance",
    "min_geometric_clearance",
    "contacts",
    "deviation_onset_s",
    "time_to_goal",
    "final_position_error",
    "solve_time_ms",
}


def _report(tmp_path, solvers):
    out = tmp_path / "report"
    r = subprocess.run(
        [sys.executable, "-m", "vtol_mj.cli", "report", "--solvers", solvers, "--seeds", "6", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=1800,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )
    assert r.returncode == 0, r.stderr
    return out, json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def rti_report(tmp_path_factory):
    return _report(tmp_path_factory.mktemp("rti"), "rti")


def test_outputs(rti_report):
    out, rep = rti_report
    for name in ("fig1a.png", "fig1b.png", "fig1c.png", "fig1d.png", "fig1e.png", "REPORT.md"):
        assert (out / name).stat().st_size > 1000, name
    for entry in rep["entries"]:
        assert KEYS <= set(entry)
        assert set(entry["solve_time_ms"]) == {"median", "p95", "p99", "max"}
    md = (out / "REPORT.md").read_text()
    for claim in rep["claims"]["rti"]:
        assert claim["claim"] in md
        assert claim["reproduced"] or claim["why_not"], claim  # a miss is always explained


def test_acceptance_claims(rti_report):
    _, rep = rti_report
    by = {e["variant"]: e for e in rep["entries"]}
    cbf, ed = by["cbf-N20-g0.1"], by["ed-N20"]
    assert cbf["deviation_onset_s"] < ed["deviation_onset_s"]
    assert cbf["min_center_clearance"] > ed["min_center_clearance"]
    for N in (10, 20):
        margins = [by[f"cbf-N{N}-g{g}"]["min_center_clearance"] for g in (0.05, 0.1, 0.3)]
        assert margins == sorted(margins, reverse=True), (N, margins)  # smaller gamma, no smaller margin


def test_variants_keep_their_names_and_are_found_by_value():
    from vtol_mj.studies.report import variant as v

    names = [x.name for x in v.variants()]
    assert names == [
        *(f"cbf-N10-g{g}" for g in (0.05, 0.1, 0.3)), "ed-N10", *(f"cbf-N20-g{g}" for g in (0.05, 0.1, 0.3)), "ed-N20",
        *(f"cbf-N20-g0.1-noise-s{s}" for s in (0, 1, 2)), "cbf-N20-g0.1-terminal10",
    ]  # fmt: skip
    by = {x: x for x in v.variants()}
    assert by[v.cbf(20, 0.1)].figures == ("a", "b", "d", "e") and by[v.ed(10)].figures == ("b",)
    assert v.NOISY[0].overrides == {"safety": "cbf", "horizon": 20, "gamma": 0.1, "noise_var": 0.05, "seed": 0}
    assert v.TERMINAL.overrides == {"safety": "cbf", "horizon": 20, "gamma": 0.1, "terminal_horizon": 10}
    assert v.SOLVERS == v.METHODS == ("rti", "qcqp")


def test_bad_arguments_exit_2(tmp_path):
    for args in (["--solvers", "cplex"], ["--workers", "0"], ["--scenario", str(tmp_path / "missing.toml")]):
        r = subprocess.run(
            [sys.executable, "-m", "vtol_mj.cli", "report", *args, "--out", str(tmp_path / "o")],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
        assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_both_backends_agree_where_the_constraints_can_be_met(tmp_path):
    _, rep = _report(tmp_path, "rti,qcqp")
    agree = rep["backends_agree"]
    assert agree["ok_regular"] and len(agree["regular"]) >= 6, agree
    by = {(e["variant"], e["solver"]): e for e in rep["entries"]}
    assert by[("cbf-N20-g0.1", "qcqp")]["outcome"] == "reached"
