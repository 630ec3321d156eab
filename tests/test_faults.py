"""Fault injection: every way a hostile user or a failing machine can end a run or a sweep, and the
promise each keeps — the exit code, one line on stderr, nothing lost, nothing doubled, nothing left over."""

import json
import os
import re
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import vtol_mj
from vtol_mj.cli import main
from vtol_mj.io.reader import read_log
from vtol_mj.studies import sweep

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def _cli(*args, preexec_fn=None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vtol_mj.cli", *args], capture_output=True, text=True, timeout=600,
                          preexec_fn=preexec_fn, **kw)  # fmt: skip


def _start(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vtol_mj.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def _wait_for(predicate, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.05)


# -- output folders ------------------------------------------------------------------------------


def test_a_non_empty_out_is_refused_and_force_replaces_it(tmp_path):
    out = tmp_path / "D"
    assert _cli("run", str(PAPER), "--duration", "0.5", "--out", str(out)).returncode == 1  # not reached in 0.5 s
    assert {p.name for p in out.iterdir()} == {"run.mcap", "run.rrd", "summary.json"}
    before = (out / "summary.json").read_text()
    r = _cli("run", str(PAPER), "--duration", "0.3", "--no-rrd", "--out", str(out))
    assert r.returncode == 2 and "not empty" in _one_line(r.stderr) and "--force" in r.stderr
    assert (out / "summary.json").read_text() == before
    r = _cli("run", str(PAPER), "--duration", "0.3", "--no-rrd", "--gamma", "0.3", "--out", str(out), "--force")
    assert r.returncode == 1
    assert {p.name for p in out.iterdir()} == {"run.mcap", "summary.json"}  # no run.rrd of the first run
    assert json.loads((out / "summary.json").read_text())["gamma"] == 0.3
    assert oct((out / "summary.json").stat().st_mode & 0o777) == oct(0o644)
    assert [p.name for p in tmp_path.iterdir()] == ["D"]  # no staging folder left
    # --force replaces the files only when the new ones are ready: a scenario refused while the scene
    # is built leaves them as they were.
    refused = tmp_path / "kalman.toml"
    refused.write_text(PAPER.read_text() + '\n[estimator]\nkind = "kalman"\n')
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    r = _cli("run", str(refused), "--solver", "nmpc", "--out", str(out), "--force")
    assert r.returncode == 2 and "estimator.kind" in _one_line(r.stderr)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D", "kalman.toml"]


def test_concurrent_runs_into_one_folder_fail_fast(tmp_path):
    out = tmp_path / "D"
    # 600 s of flight (about 25 s here): still flying when the signal comes, however slow the second refusal is
    # (at 60 s, 2.5 s of flight, a loaded machine's run had ended and its exit restored SIGTERM's default action).
    first = _start("run", str(PAPER), "--duration", "600", "--no-rrd", "--out", str(out))
    _wait_for(lambda: any(p.name.startswith("D.partial-") for p in tmp_path.iterdir()))
    second = _cli("run", str(PAPER), "--duration", "0.3", "--no-rrd", "--out", str(out))
    assert second.returncode == 2 and "in use by another vtol-mj process" in _one_line(second.stderr)
    assert first.poll() is None, "the first run ended before the signal"
    first.send_signal(signal.SIGTERM)  # stops cleanly: aborted, its log whole and moved into place
    assert first.wait(timeout=600) == 1
    log = read_log(out / "run.mcap")
    assert log.end is not None and not log.salvaged and log.end["reason"].startswith("interrupted")


def test_an_unwritable_out_is_refused_before_the_run(tmp_path):
    r = _cli("run", str(PAPER), "--out", "/proc/1/vtol-mj-out")  # unwritable even for root
    assert r.returncode == 2 and "cannot create" in _one_line(r.stderr)


# -- a full disk, killed processes ---------------------------------------------------------------


def _file_size_limit(limit: int):
    def apply():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def test_a_full_disk_aborts_cleanly_and_replay_salvages_the_log(tmp_path):
    """A file-size limit stands in for a full disk (the write fails the same way, EFBIG for ENOSPC): the
    run stops at once, outcome aborted, reason disk full; the MCAP has no footer and replay reads it up
    to its last complete chunk with a one-line warning; no temporary file is left."""
    out = tmp_path / "D"
    r = _cli("run", str(PAPER), "--duration", "60", "--out", str(out), "--json", "--no-rrd",
             preexec_fn=_file_size_limit(150_000))  # fmt: skip
    assert r.returncode == 1, r.stderr
    summary = json.loads(r.stdout)
    assert summary["outcome"] == "aborted" and summary["reason"].startswith("disk full"), summary["reason"]
    assert 0 < summary["samples"] < 1200
    assert {p.name for p in out.iterdir()} == {"run.mcap", "summary.json"}  # no temporary left
    log = read_log(out / "run.mcap")
    assert log.salvaged and 0 < len(log.trace.t) <= summary["samples"]
    rep = _cli("replay", str(out / "run.mcap"), "--summary")
    assert rep.returncode == 0 and "salvaged" in _one_line(rep.stderr)
    assert json.loads(rep.stdout)["outcome"] == "aborted"


def test_a_full_disk_found_only_at_the_end_is_still_an_abort(tmp_path):
    """A run shorter than the writer's lag: the log's end (its one chunk, 20 kB, and its summary section, 33 kB
    in all) fails only when it is closed, after the last sample (the probe: REACHED printed, exit 1). The outcome
    is aborted, disk full, in the printed summary and in summary.json (a file-size limit of 31 kB: the setup's
    generated C, 30 kB, still fits)."""
    out = tmp_path / "D"
    r = _cli("run", str(PAPER), "--duration", "0.2", "--out", str(out), "--json", "--no-rrd",
             preexec_fn=_file_size_limit(31_000))  # fmt: skip
    assert r.returncode == 1, r.stderr
    summary = json.loads(r.stdout)
    assert summary["outcome"] == "aborted" and summary["reason"].startswith("disk full"), summary["reason"]
    assert summary["samples"] == 4  # the whole run flew; its log could not be kept
    assert json.loads((out / "summary.json").read_text())["outcome"] == "aborted"


def test_sigkill_of_the_run_leaves_a_readable_log(tmp_path):
    """The writer outlives a killed run and closes the MCAP: replay --summary reads it (aborted)."""
    out = tmp_path / "D"
    p = _start("run", str(PAPER), "--duration", "600", "--no-rrd", "--out", str(out))
    staging = tmp_path / f"D.partial-{p.pid}"
    _wait_for(lambda: (staging / "run.mcap").exists() and (staging / "run.mcap").stat().st_size > 50_000)
    p.send_signal(signal.SIGKILL)
    _, stderr = p.communicate(timeout=60)  # to the end of the writer, which holds the pipe too
    assert "Traceback" not in stderr, stderr  # the writer finds nobody to report to, and says nothing
    _wait_for(lambda: read_log(staging / "run.mcap").end is not None, timeout=60)
    rep = _cli("replay", str(staging / "run.mcap"), "--summary")
    assert rep.returncode == 0 and rep.stderr == ""
    s = json.loads(rep.stdout)
    assert s["outcome"] == "aborted" and s["samples"] > 0
    # The killed run's files are not thrown away unasked: the next run into D is refused, --force replaces them.
    r = _cli("run", str(PAPER), "--duration", "0.3", "--no-rrd", "--out", str(out))
    assert r.returncode == 2 and staging.name in _one_line(r.stderr) and "--force" in r.stderr
    assert staging.exists() and list(out.iterdir()) == []  # the killed run had claimed D
    r = _cli("run", str(PAPER), "--duration", "0.3", "--no-rrd", "--out", str(out), "--force")
    assert r.returncode == 1 and [p.name for p in tmp_path.iterdir()] == ["D"]


def _children(pid: int) -> list[tuple[int, str]]:
    """(pid, command line) of the processes whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                out.append(
                    (int(stat.parent.name), (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode())
                )
        except (OSError, IndexError, ValueError):
            continue
    return out


def test_sigkill_of_the_writer_aborts_the_run(tmp_path):
    out = tmp_path / "D"
    p = _start("run", str(PAPER), "--duration", "600", "--no-rrd", "--out", str(out), "--json")
    staging = tmp_path / f"D.partial-{p.pid}"
    _wait_for(lambda: (staging / "run.mcap").exists() and (staging / "run.mcap").stat().st_size > 50_000)
    writers = [pid for pid, cmd in _children(p.pid) if "vtol_mj.io.writer" in cmd]
    assert len(writers) == 1
    os.kill(writers[0], signal.SIGKILL)
    stdout, stderr = p.communicate(timeout=600)
    assert p.returncode == 1
    s = json.loads(stdout)
    assert s["outcome"] == "aborted" and s["reason"].startswith("the log writer stopped")
    assert "Traceback" not in stderr


def test_ctrl_c_during_the_setup_writes_nothing(tmp_path):
    out = tmp_path / "D"
    p = _start("run", str(PAPER), "--solver", "qcqp", "--horizon", "200", "--out", str(out))
    _wait_for(lambda: any(q.name.startswith("D.partial-") for q in tmp_path.iterdir()))
    time.sleep(0.5)  # the setup (IPOPT's N = 200 problem) takes seconds
    p.send_signal(signal.SIGINT)
    _, stderr = p.communicate(timeout=120)
    assert p.returncode == 130 and "during the setup" in _one_line(stderr), stderr
    assert list(tmp_path.iterdir()) == []


# -- valid scenarios never end in a traceback ----------------------------------------------------


def test_a_solver_error_is_a_failed_solve_and_stdout_stays_json(tmp_path):
    """N = 200 on OSQP spends its QP budget at every sample (an iteration limit of 0 was an OSQPException): the
    failed solves are flown by the fallback chain, nothing a solver prints reaches stdout, and since no sample of
    the first 10 had a plan of the solver's own, the run stops saying so (the probe: 2.5 s a sample, never
    leaving the start, to the end of the duration)."""
    sc = tmp_path / "osqp.toml"
    sc.write_text(PAPER.read_text().replace("dt = 0.05", 'dt = 0.05\nqp_solver = "osqp"'))
    r = _cli(
        "run", str(sc), "--horizon", "200", "--duration", "2.0", "--json", "--no-rrd", "--out", str(tmp_path / "D")
    )
    s = json.loads(r.stdout)
    assert s["outcome"] == "aborted" and "Traceback" not in r.stderr and s["samples"] == 10
    assert "no plan of the controller's own in its first 10 samples" in s["reason"]
    assert "maximum iterations reached" in s["reason"] and s["failed_solves"] == 10


@pytest.mark.parametrize(
    "args, message",
    [
        (["--duration", "1e300"], "GB for its trace"),
        (["--duration", "1e9"], "GB for its trace"),
        (["--seed", str(2**64)], "noise.seed"),
    ],
)
def test_resource_limits_are_checked_up_front(tmp_path, capsys, args, message):
    out = tmp_path / "D"
    assert main(["run", str(PAPER), *args, "--out", str(out)]) == 2
    assert message in _one_line(capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize(
    "text, message",
    [
        (None, "not a regular file"),  # /dev/zero
        ("x" * (5 << 20), "larger than a scenario"),
        (PAPER.read_text().replace('name = "paper"', f'name = "{"n" * 300}"'), "name"),
        (PAPER.read_text().replace("position = [7.0, 7.0, 0.0]", "position = [70.0, 7.0, 0.0]"), "position_max"),
    ],
    # Short ids: pytest 8.0 (the oldest allowed) puts the whole 5 MB text in the id, and so in PYTEST_CURRENT_TEST, an
    # environment variable too long for any process the command starts (E2BIG; pytest 9 shortens long ids itself).
    ids=["dev-zero", "5-MB", "long-name", "outside-the-arena"],
)
def test_bad_scenario_files_are_one_line(tmp_path, capsys, text, message):
    path = Path("/dev/zero") if text is None else tmp_path / "s.toml"
    if text is not None:
        path.write_text(text)
    assert main(["run", str(path), "--out", str(tmp_path / "D")]) == 2
    assert message in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "D").exists()


def test_a_log_writer_that_cannot_start_is_one_line_and_nothing_flies(tmp_path, capsys, monkeypatch):
    """Where no process can be started (an environment too large for exec, E2BIG; no memory; the process limit),
    ``vtol-mj run`` still reads and checks its input (a bad scenario is said as such, exit 2), then says in one line
    that the writer could not start: exit 1, nothing flown, no folder (it was a traceback)."""
    import vtol_mj.io.writer as writer

    def no_process(*args, **kwargs):
        raise OSError(7, "Argument list too long")

    monkeypatch.setattr(writer.subprocess, "Popen", no_process)
    out = tmp_path / "D"
    assert main(["run", str(PAPER), "--out", str(out)]) == 1
    line = _one_line(capsys.readouterr().err)
    assert "cannot start the log writer (Argument list too long)" in line and "nothing written" in line
    assert not out.exists()
    (tmp_path / "bad.toml").write_text(PAPER.read_text().replace("horizon = 20", "horizon = -1"))
    assert main(["run", str(tmp_path / "bad.toml"), "--out", str(out)]) == 2
    assert "horizon" in _one_line(capsys.readouterr().err) and not out.exists()


# -- sweeps --------------------------------------------------------------------------------------


def test_concurrent_resumes_neither_double_nor_lose_rows(tmp_path):
    """A second sweep or `--resume` into a folder in use fails fast (the folder is locked); a journal with
    a row written twice (the old race) counts each task once."""
    from vtol_mj.io.outdir import lock

    out = tmp_path / "S"
    args = ("sweep", str(PAPER), "--grid", "duration=1.5", "--seeds", "0:3", "--workers", "1", "--out", str(out))
    first = _start(*args)
    _wait_for(lambda: (out / "sweep.json").exists())
    second = _cli(*args, "--resume")
    first.communicate(timeout=600)
    assert first.returncode == 0
    # The second may start after the first has finished (three short runs): then it resumed a whole sweep. The
    # lock is checked for certain by holding it here, as a running sweep does.
    assert second.returncode == 0 or "in use by another vtol-mj process" in _one_line(second.stderr)
    held = lock(out)
    try:
        blocked = _cli(*args, "--resume")
    finally:
        os.close(held)
    assert blocked.returncode == 2 and "in use by another vtol-mj process" in _one_line(blocked.stderr)
    journal = out / "runs.jsonl"
    lines = journal.read_text().splitlines()
    journal.write_text("\n".join([*lines, lines[0]]) + "\n")
    again = _cli(*args, "--resume")
    assert again.returncode == 0 and "(3 of 3 runs)" in again.stdout and "3 runs" in again.stdout
    assert len(sweep.Journal.read(journal)) == 3
    table = json.loads((out / "aggregate.json").read_text())
    assert table[0]["runs"] == 3


def test_grid_values_hash_canonically_and_seed_keys_are_refused():
    assert sweep.config_id({"duration": 3}) == sweep.config_id({"duration": 3.0})
    assert sweep.config_id({"duration": 3}) != sweep.config_id({"duration": 3.5})
    with pytest.raises(sweep.ScenarioError, match="--seeds"):
        sweep.parse_grid(["noise.seed=3"])
    with pytest.raises(sweep.ScenarioError, match="--seeds"):
        sweep.parse_grid(["seed=3,4"])


def test_a_sweep_with_configurations_that_cannot_fly_exits_1(tmp_path):
    r = _cli("sweep", str(PAPER), "--grid", "obstacles.0.radius=1.0,4.9", "--grid", "duration=0.3", "--seeds", "0:2",
             "--workers", "1", "--out", str(tmp_path / "S"))  # fmt: skip
    assert r.returncode == 1 and "could not fly" in r.stderr
    table = json.loads((tmp_path / "S" / "aggregate.json").read_text())
    bad = [a for a in table if a["invalid"]]
    assert len(bad) == 1 and bad[0]["invalid"] == 2 and bad[0]["runs"] == 0


@pytest.mark.parametrize("compiled", [True, False])
def test_a_diverged_simulation_is_aborted_never_counted_safe(tmp_path, compiled):
    """All masses 1e-9: MuJoCo warns and resets the state (the vehicle would jump back to its reference pose, far
    from the sphere). The run ends at that step, aborted with the warning named, the reset pose not recorded, and a
    sweep counts it failed."""
    from vtol_mj.sim.scenario import from_dict

    text = (ROOT / "tests" / "data" / "menagerie_style.xml").read_text()
    (tmp_path / "tiny.xml").write_text(re.sub(r'mass="[.0-9]+"', 'mass="1e-9"', text))
    data = {"name": "tiny", "duration": 2.0, "vehicle": {"mjcf": "tiny.xml"}, "start": {"position": [7, 7, 0]},
            "goal": {"position": [0, 0, 0]}, "obstacles": [{"center": [3.5, 3.5, 0], "radius": 1.0}]}  # fmt: skip
    result = vtol_mj.run(from_dict(data, source_dir=str(tmp_path)), compiled=compiled)
    s = result.summary
    assert s.outcome == "aborted" and s.reason.startswith("MuJoCo warning mjWARN_") and s.physics_steps < 25
    np.testing.assert_allclose(result.trace.com_position, [[7, 7, 0]] * s.physics_steps, atol=1e-3)
    row = {"task": "t", "config": sweep.config_id({}), **sweep.flatten(s.as_dict())}
    (agg,) = sweep.aggregate([row], [{}])
    assert agg["failed"] == 1 and agg["success_rate"] == 0


def test_a_compiler_that_fails_falls_back_to_casadi(monkeypatch, tmp_path):
    """A full disk or a broken compiler at the setup (the generated C cannot be built): the function runs as
    CasADi's, with one warning naming it, instead of a CalledProcessError traceback."""
    import casadi as ca

    from vtol_mj.model.codegen import compile_function

    monkeypatch.setenv("CC", "false")  # a compiler that fails
    monkeypatch.setenv("VTOL_MJ_CACHE", str(tmp_path))  # nothing built before
    x = ca.SX.sym("x", 2)
    with pytest.warns(UserWarning, match="cannot compile vtol_test_square .*CasADi Function"):
        square = compile_function(ca.Function("vtol_test_square", [x], [x * x]))
    np.testing.assert_allclose(square(np.array([3.0, -2.0])), [9.0, 4.0])
