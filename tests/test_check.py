"""``vtol-mj check``: suite files, pass / fail lines, recording, JUnit, ``--json``, ``--add``, the pytest plugin,
and the example in ``examples/my-controller`` (one case made to fail on purpose)."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from xml.etree import ElementTree

import pytest
from scipy.stats import binomtest

from vtol_mj.cli import main
from vtol_mj.studies import check

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "my-controller"
#: Two cheap cases of the bundled paper task, cut short (a run about 0.5 s here).
CHEAP = """\
# my suite: this comment stays
tolerance = 0.01

[[case]]
name = "short"
scenario = "paper"
set = { duration = 2.0 }

[[case]]
name = "short-ed"
scenario = "paper"
set = { duration = 2.0, safety = "ed" }
slow = true
"""
#: The paper's sphere with ED and no inflation: flies into it (825 contact steps in 6 s).
COLLIDES = """\
name = "col"
duration = 4.0
[start]
position = [7.0, 7.0, 0.0]
[goal]
position = [0.0, 0.0, 0.0]
[[obstacles]]
center = [3.5, 3.5, 0.0]
radius = 1.0
[controller]
safety = "ed"
inflate = false
"""


def _suite(tmp_path: Path, text: str = CHEAP) -> Path:
    path = tmp_path / "suite.toml"
    path.write_text(text)
    return path


def _check(capsys, *args: str) -> tuple[int, str, str]:
    rc = main(["check", *args, "--workers", "1"])
    out, err = capsys.readouterr()
    return rc, out, err


# -- the suite file --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, field",
    [
        ('[[case]]\nscenario = "paper"\ntolerence = 0.1\n', "case.0.tolerence: unknown key; did you mean 'tolerance'?"),
        ('tolerance = "1cm"\n', "tolerance: Input should be a valid number"),
        ('[[case]]\nscenario = "paper"\nseeds = "0:4"\nkind = "golden"\n', "case.0.seeds: a golden case flies one"),
        ('[[case]]\nscenario = "paper"\nkind = "distribution"\n', "case.0.seeds: a distribution case needs seeds"),
        ('[[case]]\nscenario = "paper"\nseeds = "0:4"\n', "case.0.max_failure_rate: a distribution case needs it"),
        ('[[case]]\nscenario = "paper"\nseeds = "3:1"\nmax_failure_rate = 0.5\n', "case.0.seeds: '3:1'"),
        ('[[case]]\nscenario = "paper"\nquantile = 0.1\n', "case.0.quantile: only a distribution case takes it"),
        ('[[case]]\nscenario = "nothing/*.toml"\n', "case.0.scenario: 'nothing/*.toml' matches no file"),
        ('[[case]]\nscenario = "missing.toml"\n', "case.0 (missing).scenario: missing.toml: cannot read: no such file"),
        ('[[case]]\nscenario = "paper"\nset = { gamma = 5 }\n', "controller.gamma: Input should be less than"),
        ('[[case]]\nscenario = "paper"\nset = { nope = 1 }\n', "nope: unknown key"),
        ('[[case]]\nscenario = "paper"\nset = { seed = 1 }\nseed = 2\n', "case.0.set.seed: the seed is given twice"),
        ('[[case]]\nscenario = "paper"\n[[case]]\nscenario = "paper"\n', "case.1.name: 'paper' is already the name"),
        ('[[case]]\nscenario = "paper"\noutcome = "won"\n', "case.0.outcome: Input should be"),
        ("[[case]\n", "invalid TOML"),
    ],
)
def test_a_bad_suite_is_one_line_naming_the_field_and_writes_nothing(tmp_path, capsys, text, field):
    suite, out = _suite(tmp_path, text), tmp_path / "out"
    rc, stdout, err = _check(capsys, str(suite), "--out", str(out))
    assert rc == 2 and stdout == "", (stdout, err)
    assert err.count("\n") == 1 and err.startswith(f"vtol-mj: {suite}: ") and field in err, err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["suite.toml"]


def test_a_controller_module_beside_a_case_needs_trust_code(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("VTOL_MJ_TRUST_CODE", raising=False)
    (tmp_path / "mine.py").write_text("raise SystemExit('imported')\n")
    (tmp_path / "mine.toml").write_text(COLLIDES.replace('safety = "ed"', 'solver = "mine:Mine"'))
    suite = _suite(tmp_path, '[[case]]\nscenario = "mine.toml"\n')
    rc, _, err = _check(capsys, str(suite), "--out", str(tmp_path / "out"))
    assert rc == 2 and "controller.solver: the Python file" in err and "pass --trust-code" in err, err
    assert not (tmp_path / "out").exists()


def test_the_project_suite_is_the_old_matrix():
    """The 13 cases of tests/golden.py (the four slow ones and the two sample paths as it had them), then the three
    moving-obstacle cases, in the goldens' order."""
    suite = check.load_suite(ROOT / "tests" / "golden" / "clearance.toml")
    goldens = json.loads((ROOT / "tests" / "golden" / "clearance.json").read_text())
    assert [c.name for c in suite.cases] == list(goldens) and len(goldens) == 16
    assert {c.name for c in suite.cases if c.slow} == {"paper-cbf-qcqp", "paper-ed-qcqp", "paper-cbf-noise-s1-rti",
                                                      "paper-robust-s1-rti"}  # fmt: skip
    assert {c.name for c in suite.cases if c.kind == "sample-path"} == {"paper-cbf-noise-s1-rti", "paper-robust-s1-rti"}
    assert all(c.tolerance == 0.01 and c.min_clearance == 0.0 for c in suite.cases)
    by = {c.name: c for c in suite.cases}
    noisy = by["paper-cbf-noise-s1-rti"]
    assert noisy.config == {"noise.variance": 0.05} and noisy.seeds == (1,)
    assert by["paper-cbf-N10-g0.05-rti"].config == {"controller.horizon": 10, "controller.gamma": 0.05}
    assert by["paper-cbf-rti"].seeds == (0,) and suite.goldens == ROOT / "tests" / "golden" / "clearance.json"


# -- judging ---------------------------------------------------------------------------------------------


def _row(outcome="reached", clearance=0.3, contacts=0, seed=0):
    return {"task": f"x-s{seed}", "config": "x", "seed": seed, "outcome": outcome, "contacts": contacts,
            "min_center_clearance": None if clearance is None else clearance + 0.4,
            "min_geometric_clearance": clearance}  # fmt: skip


def _case(**kw):
    base = dict(name="c", kind="golden", scenario=Path("x.toml"), config={}, seeds=(0,), slow=False, tolerance=0.01,
                min_clearance=0.0, outcome=None)  # fmt: skip
    return check.Case(**{**base, **kw})


def test_a_golden_case_holds_within_its_tolerance_and_names_what_failed():
    golden = {"outcome": "reached", "contacts": 0, "min_center_clearance": 0.7, "min_geometric_clearance": 0.3}
    assert check.judge(_case(), [_row(clearance=0.309)], golden).passed
    r = check.judge(_case(), [_row(clearance=0.32)], golden)
    off = "m: off by 0.0200 > tolerance 0.01"
    assert r.failures == [f"min_center_clearance 0.7200 m, golden 0.7000 {off}",
                          f"min_geometric_clearance 0.3200 m, golden 0.3000 {off}"]  # fmt: skip
    assert "FAIL c  min_center_clearance" in r.line()
    r = check.judge(_case(), [_row("collided", -0.01, 12)], golden)
    assert r.failures[:3] == ["12 contact steps (golden 0)", "min_geometric_clearance -0.0100 m <= min_clearance 0 m",
                              "outcome collided, expected reached"]  # fmt: skip
    (none,) = check.judge(_case(), [_row()], None).failures
    assert none == "no golden: record it with vtol-mj check SUITE --record (pytest: --vtol-record)"
    sample = _case(kind="sample-path")  # safety only: the clearance may move, the outcome may not
    assert check.judge(sample, [_row(clearance=0.9)], golden).passed
    assert not check.judge(sample, [_row("timeout", 0.9)], golden).passed
    invalid = {"task": "x-s0", "config": "x", "outcome": "invalid", "reason": "airframe inside obstacles.0"}
    r = check.judge(_case(), [invalid], golden)
    assert r.error and r.failures == ["could not fly: airframe inside obstacles.0"]


def test_a_distribution_is_judged_by_its_clopper_pearson_bound_and_its_quantile():
    rows = [_row(clearance=0.1 + 0.01 * s, seed=s) for s in range(18)]
    rows += [_row("collided", -0.02, 5, seed=18), _row("aborted", None, 0, seed=19)]
    case = _case(kind="distribution", seeds=tuple(range(20)), max_failure_rate=0.3, confidence=0.9, quantile=0.1,
                 min_quantile_clearance=0.05)  # fmt: skip
    m = check.measure(case, rows)
    upper = binomtest(2, 20).proportion_ci(confidence_level=0.9, method="exact").high
    assert (m["runs"], m["failed"]) == (20, 2) and m["failure_rate_upper"] == pytest.approx(upper, abs=1e-12)
    assert m["clearance_quantile"] == -0.02  # the 2nd of 20 runs (inverted CDF): -inf (the abort), then -0.02
    r = check.judge(case, rows, None)
    assert r.failures == ["clearance q10 -0.0200 m <= min_quantile_clearance 0.05 m"], r.failures
    tight = check.judge(_case(**{**case.__dict__, "max_failure_rate": 0.2,
                                 "min_quantile_clearance": -1.0}), rows, None)  # fmt: skip
    assert tight.failures == [f"2 of 20 runs failed: failure rate 90% upper bound {upper:.3f} > max_failure_rate 0.2"]


# -- the command -----------------------------------------------------------------------------------------


def test_record_then_check_then_a_regression_fails_with_its_line_log_and_junit(tmp_path, capsys):
    suite = _suite(tmp_path)
    rc, out, err = _check(capsys, str(suite), "--record", "--out", str(tmp_path / "rec"))
    assert rc == 0, err
    assert "RECORDED short" in out and "RECORDED short-ed" in out and "2 of 2 cases recorded" in out
    assert any(line.split()[:3] == ["short", "min_geometric_clearance", "-"] for line in out.splitlines()), out
    goldens = json.loads((tmp_path / "suite.golden.json").read_text())
    assert list(goldens) == ["short", "short-ed"] and set(goldens["short"]) == {*check.GOLDEN_FIELDS, "scenario"}

    rc, out, err = _check(capsys, str(suite), "--out", str(tmp_path / "ok"), "--junit", str(tmp_path / "ok.xml"))
    assert rc == 0 and out.count("PASS ") == 2 and "2 of 2 cases held" in out, (out, err)
    assert not (tmp_path / "ok" / "logs").exists()  # a passing case's log is not kept
    ok = ElementTree.parse(tmp_path / "ok.xml").getroot()
    assert ok.get("tests") == "2" and ok.get("failures") == "0" and ok.findall(".//failure") == []

    goldens["short"]["min_geometric_clearance"] += 0.05  # the regression: 5 cm lost against the golden
    (tmp_path / "suite.golden.json").write_text(json.dumps(goldens, indent=2) + "\n")
    rc, out, err = _check(capsys, str(suite), "--out", str(tmp_path / "bad"), "--junit", str(tmp_path / "bad.xml"))
    assert rc == 1, (out, err)
    (line,) = [line for line in out.splitlines() if line.startswith("FAIL ")]
    want = goldens["short"]["min_geometric_clearance"]
    assert line.startswith("FAIL short ") and f"golden {want:.4f} m: off by 0.0500 > tolerance 0.01" in line, line
    log = Path(line.split("; log: ")[1])
    assert log.name == "run.mcap" and log.is_file() and log.is_relative_to(tmp_path / "bad" / "logs" / "short")
    assert not (tmp_path / "bad" / "logs" / "short-ed").exists() and "1 of 2 cases held" in out
    root = ElementTree.parse(tmp_path / "bad.xml").getroot()
    assert (root.get("tests"), root.get("failures"), root.get("errors")) == ("2", "1", "0")
    (failure,) = root.findall(".//testcase[@name='short']/failure")
    assert "min_geometric_clearance" in failure.get("message") and f"log: {log}" in failure.text
    assert root.findall(".//testcase[@name='short-ed']/failure") == []
    report = json.loads((tmp_path / "bad" / "check.json").read_text())
    assert report["passed"] is False and [c["passed"] for c in report["cases"]] == [False, True]

    rc, out, _ = _check(capsys, str(suite), "--json", "--skip-slow", "--out", str(tmp_path / "js"))
    data = json.loads(out)  # only the JSON on stdout
    assert rc == 1 and [c["name"] for c in data["cases"]] == ["short"]
    assert data["cases"][0]["golden"] == goldens["short"] and data["passed"] is False


def test_a_golden_recorded_for_another_scenario_is_stale_not_a_regression(tmp_path, capsys):
    (tmp_path / "task.toml").write_text((ROOT / "scenarios" / "paper.toml").read_text())
    suite = _suite(tmp_path, CHEAP.replace('scenario = "paper"', 'scenario = "task.toml"'))
    rc, _, err = _check(capsys, str(suite), "--record", "--skip-slow", "--out", str(tmp_path / "rec"))
    assert rc == 0, err
    # the text's comments and layout are no part of what flies
    (tmp_path / "task.toml").write_text("# a comment\n" + (ROOT / "scenarios" / "paper.toml").read_text())
    rc, out, _ = _check(capsys, str(suite), "--skip-slow", "--out", str(tmp_path / "same"))
    assert rc == 0 and "PASS short" in out, out
    # the obstacle moved 1 mm: the golden no longer speaks for this case (its clearance may still be in tolerance)
    text = (tmp_path / "task.toml").read_text()
    assert "center = [3.5, 3.5, 0.0]" in text
    (tmp_path / "task.toml").write_text(text.replace("center = [3.5, 3.5, 0.0]", "center = [3.501, 3.5, 0.0]"))
    rc, out, _ = _check(capsys, str(suite), "--skip-slow", "--out", str(tmp_path / "moved"))
    (line,) = [line for line in out.splitlines() if line.startswith("FAIL ")]
    assert rc == 1 and "stale golden: recorded for another scenario" in line and "--record" in line, out
    rc, out, _ = _check(capsys, str(suite), "--record", "--skip-slow", "--out", str(tmp_path / "again"))
    assert rc == 0 and any(line.split()[:2] == ["short", "scenario"] and "changed" in line for line in out.splitlines())


def test_record_refuses_a_collided_run_unless_asked_and_keeps_its_log(tmp_path, capsys):
    (tmp_path / "col.toml").write_text(COLLIDES)
    suite = _suite(tmp_path, '# mine\n[[case]]\nscenario = "col.toml"\n')
    rc, out, err = _check(capsys, str(suite), "--record", "--out", str(tmp_path / "r1"))
    assert rc == 1, err
    (line,) = [line for line in out.splitlines() if line.startswith("NOT RECORDED")]
    assert "col  the run collided" in line and "--record-failures records it; log: " in line, line
    assert Path(line.split("; log: ")[1]).is_file() and not (tmp_path / "suite.golden.json").exists()
    rc, out, err = _check(capsys, str(suite), "--record", "--record-failures", "--out", str(tmp_path / "r2"))
    assert rc == 0 and "RECORDED col" in out, (out, err)
    golden = json.loads((tmp_path / "suite.golden.json").read_text())["col"]
    assert golden["outcome"] == "collided" and golden["contacts"] > 0
    rc, out, _ = _check(capsys, str(suite), "--out", str(tmp_path / "r3"))  # recorded, it still fails: a contact
    assert rc == 1 and "contact steps" in out and "min_clearance 0 m" in out


def test_add_appends_a_counterexample_keeping_the_file_and_records_its_golden(tmp_path, capsys):
    suite = _suite(tmp_path)
    (tmp_path / "counterexamples").mkdir()
    found = tmp_path / "counterexamples" / "best.toml"
    found.write_text(COLLIDES.replace('safety = "ed"\ninflate = false', 'safety = "cbf"').replace("4.0", "2.0"))
    add = ["--add", str(found), "--name", "falsified-1"]
    rc, out, err = _check(capsys, str(suite), *add, "--out", str(tmp_path / "a"))
    assert rc == 0, (out, err)
    assert "added case falsified-1 (golden)" in out and "RECORDED falsified-1" in out
    text = suite.read_text()
    assert text.startswith(CHEAP) and 'name = "falsified-1"\nscenario = "counterexamples/best.toml"\n' in text
    assert "# added by vtol-mj check --add" in text
    assert list(json.loads((tmp_path / "suite.golden.json").read_text())) == ["falsified-1"]
    rc, out, _ = _check(capsys, str(suite), "--case", "falsified-*", "--out", str(tmp_path / "b"))
    assert rc == 0 and out.startswith("PASS falsified-1")
    before = suite.read_text()
    rc, _, err = _check(capsys, str(suite), *add, "--out", str(tmp_path / "c"))
    assert rc == 2 and "--name:" in err and "already has a case 'falsified-1'" in err and suite.read_text() == before
    rc, _, err = _check(capsys, str(suite), "--add", str(found), "--name", "again", "--out", str(tmp_path / "c"))
    assert rc == 2 and "is already case falsified-1 of" in err and suite.read_text() == before
    (tmp_path / "col.toml").write_text(COLLIDES)  # a counterexample that still collides: added, not recorded
    rc, out, _ = _check(capsys, str(suite), "--add", str(tmp_path / "col.toml"), "--out", str(tmp_path / "d"))
    assert rc == 1 and "added case col (golden)" in out and "NOT RECORDED col  the run collided" in out
    assert 'scenario = "col.toml"' in suite.read_text() and "col" not in json.loads(
        (tmp_path / "suite.golden.json").read_text()
    )


# -- the example, as CI runs it --------------------------------------------------------------------------


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vtol_mj", "check", *args], capture_output=True, text=True,
                          timeout=600, cwd=cwd)  # fmt: skip


def test_the_example_suite_holds_and_a_case_made_to_fail_fails_in_ci(tmp_path):
    done = _cli(str(EXAMPLE / "suite.toml"), "--trust-code", "--junit", str(tmp_path / "ci.xml"), "--out",
                str(tmp_path / "ci"), cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.count("PASS ") == 4 and "4 of 4 cases held" in done.stdout
    assert ElementTree.parse(tmp_path / "ci.xml").getroot().get("failures") == "0"

    copy = tmp_path / "mine"
    shutil.copytree(EXAMPLE, copy)
    goldens = json.loads((copy / "suite.golden.json").read_text())
    goldens["paper-detour-3s"]["min_geometric_clearance"] = 0.3  # recorded wrong on purpose: 0.134 m flies
    (copy / "suite.golden.json").write_text(json.dumps(goldens, indent=2) + "\n")
    done = _cli("suite.toml", "--trust-code", "--case", "paper-detour*", "--skip-slow", "--junit", "junit.xml",
                "--out", "out", cwd=copy)  # fmt: skip
    assert done.returncode == 1, done.stdout + done.stderr
    (line,) = [line for line in done.stdout.splitlines() if line.startswith("FAIL ")]
    assert line.startswith("FAIL paper-detour-3s ") and "min_geometric_clearance 0.1338 m, golden 0.3000 m" in line
    assert (copy / line.split("; log: ")[1]).is_file()
    root = ElementTree.parse(copy / "junit.xml").getroot()
    (failure,) = root.iter("failure")
    assert root.get("failures") == "1" and "golden 0.3000 m" in failure.get("message")
    assert [tc.get("name") for tc in root.iter("testcase")] == ["paper-detour", "paper-detour-3s",
                                                                 "paper-detour-noise"]  # fmt: skip


# -- the pytest plugin -----------------------------------------------------------------------------------


def test_the_plugin_loads_nothing_heavy_and_is_registered():
    code = ("import sys, importlib.metadata as m; import vtol_mj.pytest_plugin; "
            "print(sorted(k for k in sys.modules if k.split('.')[0] in ('mujoco', 'casadi', 'numpy', 'pydantic'))); "
            "print([e.value for e in m.entry_points(group='pytest11') if e.name == 'vtol_mj'])")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.stdout.splitlines() == ["[]", "['vtol_mj.pytest_plugin']"], done.stdout + done.stderr


USER_TEST = """\
from pathlib import Path

import pytest

from vtol_mj.pytest_plugin import suite_cases

SUITE = Path(__file__).parent / "suite.toml"


@pytest.mark.parametrize("case", suite_cases(SUITE))
def test_clearance(vtol_check, case):
    vtol_check(SUITE, case)
"""


def _pytest(folder: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args], cwd=folder,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def test_the_plugin_flies_a_users_cases_records_them_and_fails_a_regression(tmp_path):
    _suite(tmp_path)
    (tmp_path / "test_mine.py").write_text(USER_TEST)
    done = _pytest(tmp_path)
    assert done.returncode == 1 and "no golden: record it" in done.stdout, done.stdout
    done = _pytest(tmp_path, "--vtol-record")
    assert done.returncode == 0 and "vtol-mj goldens recorded" in done.stdout, done.stdout
    assert "RECORDED short into" in done.stdout and "min_geometric_clearance" in done.stdout
    goldens = json.loads((tmp_path / "suite.golden.json").read_text())
    assert list(goldens) == ["short", "short-ed"]
    done = _pytest(tmp_path, "-m", "not slow")
    assert done.returncode == 0 and "1 passed, 1 deselected" in done.stdout, done.stdout
    goldens["short"]["outcome"] = "reached"
    (tmp_path / "suite.golden.json").write_text(json.dumps(goldens, indent=2) + "\n")
    done = _pytest(tmp_path, "-m", "not slow")
    assert done.returncode == 1 and "FAIL short  outcome timeout, expected reached" in done.stdout, done.stdout
    assert "short-ed" not in done.stdout
    log = Path(done.stdout.split("; log: ")[1].split()[0])  # the failing run's log, kept under pytest's tmp_path
    assert log.name == "run.mcap" and log.is_file()


def test_the_plugin_refuses_to_record_a_collided_run_unless_asked(tmp_path):
    (tmp_path / "col.toml").write_text(COLLIDES)
    _suite(tmp_path, '[[case]]\nscenario = "col.toml"\n')
    (tmp_path / "test_mine.py").write_text(USER_TEST)
    done = _pytest(tmp_path, "--vtol-record")
    assert done.returncode == 1 and "NOT RECORDED col  the run collided" in done.stdout, done.stdout
    assert not (tmp_path / "suite.golden.json").exists()
    done = _pytest(tmp_path, "--vtol-record", "--vtol-record-failures")
    assert done.returncode == 0 and json.loads((tmp_path / "suite.golden.json").read_text())["col"]["contacts"] > 0


def test_the_example_reads_like_the_projects_own_tests():
    """The example's test flies its suite through the plugin (as tests/test_regression.py does the project's)."""
    text = (EXAMPLE / "test_suite.py").read_text()
    assert "suite_cases(SUITE)" in text and "vtol_check(SUITE, case, trust_code=True)" in text
    assert textwrap.dedent(text).count("def test_") == 1


def test_a_case_measures_the_same_on_the_executor_as_in_pytests_process(tmp_path, capsys):
    """`vtol-mj check` (a worker process) and the plugin (this process) fly a case through the same task: the
    same numbers to the bit, and the project's golden holds."""
    suite = ROOT / "tests" / "golden" / "clearance.toml"
    rc, out, err = _check(capsys, str(suite), "--case", "paper-cbf-rti", "--json", "--out", str(tmp_path / "o"))
    assert rc == 0, err
    (case,) = json.loads(out)["cases"]
    (here,) = [c for c in check.load_suite(suite).cases if c.name == "paper-cbf-rti"]
    assert case["passed"] and case["measured"] == check.measure(here, check.fly_here(here, None))


def test_goldens_merge_in_suite_order_and_only_a_whole_suite_drops_stale_ones():
    old = {"gone": {"x": 1}, "b": {"x": 2}, "a": {"x": 3}}
    assert list(check.merged(old, {"a": {"x": 4}}, ["a", "b"])) == ["a", "b", "gone"]
    assert check.merged(old, {"a": {"x": 4}}, ["a", "b"], drop=["gone"]) == {"a": {"x": 4}, "b": {"x": 2}}


def test_sigint_stops_a_check_after_the_running_case_and_exits_130(tmp_path):
    cases = "".join(f'[[case]]\nname = "c{i}"\nscenario = "paper"\nset = {{ gamma = {0.1 + i / 100} }}\n'
                    for i in range(8))  # fmt: skip
    suite = _suite(tmp_path, cases)
    args = [sys.executable, "-m", "vtol_mj", "check", str(suite), "--record", "--workers", "1", "--out", "o"]
    p = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout is not None
    while not (line := p.stdout.readline()).startswith("RECORDED") and line:  # the lines arrive as cases finish
        pass
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 130 and "check stopped after" in err and "Traceback" not in err, err
    recorded = json.loads((tmp_path / "suite.golden.json").read_text())
    assert 1 <= len(recorded) < 8 and list(recorded) == [f"c{i}" for i in range(len(recorded))]
    assert json.loads((tmp_path / "o" / "check.json").read_text())["record"] is True
