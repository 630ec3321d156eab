"""Output folders never cost the user data: ``--force`` replaces only what vtol-mj wrote, ``/``, the home
folder, the current folder and the scenario's are refused, and every refusal (also of a symlink's, mount
point's or too long a name's trouble) comes before the run, in one line, leaving the tree as it was."""

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from vtol_mj.cli import main
from vtol_mj.io import outdir
from vtol_mj.io.outdir import REPORT, RUN, SWEEP, Folder, OutDirError, RunFolder

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SHORT = ("--duration", "0.3", "--no-rrd")


def _cli(*args, cwd=None, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vtol_mj.cli", *args], capture_output=True, text=True, timeout=600,
                          cwd=cwd, env=env)  # fmt: skip


def _one_line(stderr: str) -> str:
    lines = [line for line in stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def _tree(root: Path) -> dict[str, object]:
    """Every entry under ``root`` (symlinks not followed): a file's bytes, a link's target, or "dir"."""
    tree: dict[str, object] = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(folder, name)
            tree[str(p.relative_to(root))] = (
                os.readlink(p) if p.is_symlink() else "dir" if p.is_dir() else p.read_bytes()
            )
    return tree


def _project(root: Path) -> Path:
    """A user's project folder: a scenario file, src/, .git/."""
    root.mkdir()
    (root / "my.toml").write_text(PAPER.read_text())
    (root / "src").mkdir()
    (root / "src" / "main.py").write_text("print('mine')\n")
    (root / ".git").mkdir()
    (root / ".git" / "HEAD").write_text("ref: refs/heads/main\n")
    return root


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """The files of a real short run (a legacy run folder: nothing but summary.json and run.mcap)."""
    out = tmp_path_factory.mktemp("run") / "D"
    assert _cli("run", str(PAPER), *SHORT, "--out", str(out)).returncode == 1
    return out


def _copy_run(run_dir: Path, to: Path) -> Path:
    shutil.copytree(run_dir, to)
    return to


# -- --force replaces only a run's files ---------------------------------------------------------


def test_force_never_touches_a_project_folder(tmp_path):
    proj = _project(tmp_path / "proj")
    before = _tree(tmp_path)
    for args, cwd, says in [
        (("my.toml", "--out", "."), proj, "is the current folder"),
        (("my.toml", "--out", ".."), proj, "holds the current folder"),
        (("proj/my.toml", "--out", "proj"), tmp_path, "holds the scenario file"),
        ((str(PAPER), "--out", "."), proj, "is the current folder"),
        ((str(PAPER), "--out", "proj"), tmp_path, "holds .git, which vtol-mj run does not write"),
    ]:
        r = _cli("run", *args, *SHORT, "--force", cwd=cwd)
        assert r.returncode == 2 and says in _one_line(r.stderr), (args, r.stderr)
        assert _tree(tmp_path) == before, args


def test_force_replaces_only_what_a_run_wrote(tmp_path, run_dir):
    mcap = (run_dir / "run.mcap").read_bytes()
    cases = {
        "notes": ({"run.mcap": mcap, "notes.txt": b"mine"}, "holds notes.txt"),
        "sub": ({"run.mcap": mcap, "sub/x": b"mine"}, "holds sub"),
        "backup": ({"run.mcap": mcap, ".summary.json.bak": b"mine"}, "holds .summary.json.bak"),
        "fake": ({"summary.json": b"{}", "run.mcap": b"not an MCAP"}, "no run.mcap written by vtol-mj run"),
        "summary-only": ({"summary.json": b"{}"}, "no run.mcap written by vtol-mj run"),
        "empty-mcap": ({"run.mcap": b""}, "no run.mcap written by vtol-mj run"),
        "other-mcap": ({"run.mcap": mcap.replace(b"vtol-mj", b"ros2bag", 1)}, "no run.mcap written"),
    }
    for name, (files, _) in cases.items():
        for rel, data in files.items():
            (tmp_path / name / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / name / rel).write_bytes(data)
    (tmp_path / "link").mkdir()
    (tmp_path / "link" / "run.mcap").symlink_to(run_dir / "run.mcap")  # not a file vtol-mj wrote
    cases["link"] = ({}, "holds run.mcap, which vtol-mj run does not write")
    before = _tree(tmp_path)
    for name, (_, says) in cases.items():
        folder = RunFolder(tmp_path / name, force=True)
        with pytest.raises(OutDirError, match="is not a vtol-mj run folder") as err:
            folder.open()
        assert says in str(err.value), name
    assert _tree(tmp_path) == before
    # a legacy run folder (no marker: the files a run writes, its MCAP by vtol-mj) is replaceable
    legacy = RunFolder(_copy_run(run_dir, tmp_path / "legacy"), force=True)
    (legacy.open() / "run.mcap").write_bytes(b"new")
    legacy.commit()
    assert sorted(p.name for p in (tmp_path / "legacy").iterdir()) == ["run.mcap"]


def test_force_replaces_only_killed_runs_leftovers(tmp_path, run_dir):
    _copy_run(run_dir, tmp_path / "D.partial-11")  # a killed run's: replaced
    (tmp_path / "D.partial-12").mkdir()
    (tmp_path / "D.partial-12" / "notes.txt").write_text("mine")  # not a run's: refused
    (tmp_path / "D.partial-keep").mkdir()  # not a staging folder's name: not looked at
    before = _tree(tmp_path)
    with pytest.raises(OutDirError, match="D.partial-12 is not a killed vtol-mj run's folder: it holds notes.txt"):
        RunFolder(tmp_path / "D", force=True).open()
    assert _tree(tmp_path) == before
    shutil.rmtree(tmp_path / "D.partial-12")
    folder = RunFolder(tmp_path / "D", force=True)
    (folder.open() / "run.mcap").write_bytes(b"new")
    folder.commit()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D", "D.partial-keep"]


def test_a_killed_runs_staging_with_this_process_id_is_kept(tmp_path, run_dir):
    """Process ids repeat (a container's run is often the same pid): the staging name taken by a killed
    run is one of its leftovers, never this run's to remove."""
    stale = _copy_run(run_dir, tmp_path / f"D.partial-{os.getpid()}")
    before = _tree(tmp_path)
    with pytest.raises(OutDirError, match=f"{stale.name} holds the files of a run that was killed"):
        RunFolder(tmp_path / "D").open()
    assert _tree(tmp_path) == before
    folder = RunFolder(tmp_path / "D", force=True)
    assert folder.open().name == f"D.partial-{os.getpid()}-2"
    folder.discard()
    assert _tree(tmp_path) == before


# -- places no command writes into ---------------------------------------------------------------


def test_root_home_cwd_and_the_scenario_folder_are_refused(tmp_path, monkeypatch):
    """As a function (check creates nothing, so nothing can be lost even if it were wrong), then the CLI on
    a home and a current folder that are tmp folders."""
    home, work = tmp_path / "home", tmp_path / "home" / "work"
    scenarios = tmp_path / "scenarios"
    for p in (work, scenarios):
        p.mkdir(parents=True)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(work)
    for path, says in [
        ("/", "/ holds the current folder"),
        (str(home), "is the home folder"),
        (str(tmp_path), "holds the current folder"),
        (".", "is the current folder"),
        ("..", "is the home folder"),
        (str(scenarios), "holds the scenario file"),
    ]:
        for kind in (RUN, SWEEP, REPORT):
            with pytest.raises(OutDirError, match=says):
                Folder(path, kind, replace=True, scenario_dir=str(scenarios)).check()
    assert Folder(tmp_path / "x", RUN, replace=True, scenario_dir=str(scenarios)).check() == tmp_path / "x"
    assert outdir.protected(tmp_path / "x", str(scenarios)) is None
    before = _tree(tmp_path)
    env = {**os.environ, "HOME": str(home)}
    for out in (str(home), ".", ".."):
        r = _cli("run", str(PAPER), *SHORT, "--out", out, "--force", cwd=work, env=env)
        assert r.returncode == 2 and "needs a folder of its own" in _one_line(r.stderr), r.stderr
    assert _tree(tmp_path) == before


def test_sweep_and_report_write_only_beside_their_own_files(tmp_path, monkeypatch, capsys):
    proj = _project(tmp_path / "proj")
    (tmp_path / "csv").mkdir()
    (tmp_path / "csv" / "runs.csv").write_text("my,data\n")  # a sweep's name, not a sweep's file
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "REPORT.md").write_text("# mine\n")
    (tmp_path / "scen").mkdir()
    (tmp_path / "scen" / "s.toml").write_text(PAPER.read_text())
    monkeypatch.chdir(proj)
    before = _tree(tmp_path)
    sweep = ["sweep", str(PAPER), "--grid", "duration=0.3", "--workers", "1"]
    for argv, says in [
        ([*sweep, "--out", "."], "is the current folder"),
        (
            ["sweep", "my.toml", "--grid", "duration=0.3", "--out", "src"],
            "not a vtol-mj sweep folder: it holds main.py",
        ),
        ([*sweep, "--out", "../csv"], "holds no sweep.json written by vtol-mj sweep"),
        ([*sweep, "--out", "../notes"], "holds REPORT.md, which vtol-mj sweep does not write"),
        ([*sweep, "--resume", "--out", "new/S"], "not found (not a sweep folder)"),  # new/ is not left behind
        (["report", "--quick", "--out", "."], "is the current folder"),
        (["sweep", "../scen/s.toml", "--grid", "duration=0.3", "--out", "../scen"], "holds the scenario file"),
        (["report", "--quick", "--scenario", "../scen/s.toml", "--out", "../scen"], "holds the scenario file"),
        (["report", "--quick", "--out", "../notes"], "holds no report.json written by vtol-mj report"),
        (["report", "--quick", "--out", "src"], "not a vtol-mj report folder: it holds main.py"),
    ]:
        assert main(argv) == 2, argv
        assert says in _one_line(capsys.readouterr().err), argv
        assert _tree(tmp_path) == before, argv


def test_release_removes_only_the_empty_folders_it_created(tmp_path):
    folder = Folder(tmp_path / "a" / "b" / "c", SWEEP, replace=True)
    folder.claim()
    (tmp_path / "a" / "theirs.txt").write_text("another process's")  # put there meanwhile
    folder.release(remove=True)
    assert _tree(tmp_path) == {"a": "dir", "a/theirs.txt": b"another process's"}


# -- --out that is not a plain folder ------------------------------------------------------------


def test_a_symlink_to_a_folder_is_followed(tmp_path):
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to("real")
    r = _cli("run", str(PAPER), *SHORT, "--out", "link", cwd=tmp_path)
    assert r.returncode == 1 and "real/: summary.json, run.mcap" in r.stdout, r.stderr
    r = _cli("run", str(PAPER), *SHORT, "--gamma", "0.3", "--out", "link", "--force", "--json", cwd=tmp_path)
    assert r.returncode == 1 and json.loads(r.stdout)["gamma"] == 0.3, r.stderr
    assert json.loads((tmp_path / "real" / "summary.json").read_text())["gamma"] == 0.3
    assert sorted(_tree(tmp_path)) == ["link", "real", "real/run.mcap", "real/summary.json"]  # nothing stranded
    assert os.readlink(tmp_path / "link") == "real"


def test_dotdot_creates_nothing_it_does_not_need(tmp_path):
    r = _cli("run", str(PAPER), *SHORT, "--out", "a/../b", cwd=tmp_path)
    assert r.returncode == 1 and "b/: summary.json, run.mcap" in r.stdout, r.stderr
    assert sorted(_tree(tmp_path)) == ["b", "b/run.mcap", "b/summary.json"]


def test_a_mount_point_is_refused_before_the_run(tmp_path, monkeypatch, capsys):
    """A run's files are renamed into place, which a mount point (a container's volume) cannot take: one
    line before the run. A bind mount is not available to tests: /proc is a real mount point, and
    ``os.path.ismount`` is made to say so of a tmp folder."""
    assert main(["run", str(PAPER), *SHORT, "--out", "/proc"]) == 2
    assert "/proc is a mount point" in _one_line(capsys.readouterr().err)
    (tmp_path / "M").mkdir()
    (tmp_path / "M" / "notes.txt").write_text("on the volume")
    before = _tree(tmp_path)
    ismount = os.path.ismount
    monkeypatch.setattr(os.path, "ismount", lambda p: str(p) == str(tmp_path / "M") or ismount(p))
    assert main(["run", str(PAPER), *SHORT, "--out", str(tmp_path / "M"), "--force"]) == 2
    assert "is a mount point" in _one_line(capsys.readouterr().err)
    assert _tree(tmp_path) == before
    # sweeps and reports write in place: a mount point is theirs to use
    assert Folder(tmp_path / "M" / "S", SWEEP, replace=True).check() == tmp_path / "M" / "S"
    # a bind mount of a folder of the same filesystem: ismount misses it, /proc/self/mountinfo lists it
    monkeypatch.setattr(os.path, "ismount", lambda p: False)
    assert outdir.mount_point(Path("/proc")) and not outdir.mount_point(tmp_path / "M")


def test_too_long_names_are_refused_before_the_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    for out, says in [
        ("x" * (limit + 1), f"more than a name may have on its filesystem ({limit})"),
        ("x" * (limit - 4), "with the suffix .partial-"),  # fits, but not its staging sibling's name
        ("d/" + "y" * (limit + 1) + "/z", "more than a name may have"),
        ("a/" * 2100, "more than a path may have"),
    ]:
        assert main(["run", str(PAPER), *SHORT, "--out", out]) == 2
        assert says in _one_line(capsys.readouterr().err)
        assert list(tmp_path.iterdir()) == []
    assert main(["sweep", str(PAPER), "--out", "x" * (limit + 1)]) == 2  # a sweep's folder has no sibling
    assert "more than a name may have" in _one_line(capsys.readouterr().err)


def test_a_failed_commit_keeps_the_files_and_says_where(tmp_path, monkeypatch):
    folder = RunFolder(tmp_path / "D")
    (folder.open() / "run.mcap").write_bytes(b"the run")

    def rename(src, dst):
        raise OSError(errno.EXDEV, os.strerror(errno.EXDEV))

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OutDirError, match=f"the run's files stay in {tmp_path}/D.partial-{os.getpid()}"):
        folder.commit()
    assert (tmp_path / f"D.partial-{os.getpid()}" / "run.mcap").read_bytes() == b"the run"
