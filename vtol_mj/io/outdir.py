"""Output folders a command owns (:class:`Folder`, :class:`RunFolder`): checked, claimed and locked up front,
before anything runs; a command writes into a folder only beside what it wrote itself, and replaces only
what it wrote; a run writes into a temporary sibling renamed into place when it ends, so a folder never
mixes the files of two runs.

``--out`` is resolved first, creating nothing: symlinks are followed (the files go into the real folder)
and ``..`` is taken. Refused then, with one line (:class:`OutDirError`): a path or name longer than the
filesystem allows; ``/``, the home folder, the current folder, and any folder holding one of them or the
scenario file; for a run, a mount point (its files are moved into place by a rename, which cannot cross
filesystems); a folder holding anything the command does not write (a user's file, a subfolder, ``.git``),
named; a folder in use by another vtol-mj process.

The lock is ``fcntl.flock`` on the folder itself, held while the command runs: a second command into
the same folder fails at once, and the kernel drops the lock when the holder dies, however it dies.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple


class OutDirError(ValueError):
    """The folder cannot be used; the message is one line naming it."""


def _reason(err: OSError) -> str:
    return err.strerror or type(err).__name__


#: How every MCAP file starts: the magic, then the opcode of the header record.
MCAP_START = b"\x89MCAP0\r\n\x01"


def mcap_by_vtol_mj(path: Path) -> bool:
    """Whether ``path`` is an MCAP that vtol-mj's writer began: its header record, the first, names the
    library ``vtol-mj`` (:mod:`vtol_mj.io.writer`)."""
    try:
        with path.open("rb") as f:
            head = f.read(64)
    except OSError:
        return False
    # the header record: opcode, u64 length, then the strings profile and library (u32 length + bytes each)
    profile = len(MCAP_START) + 8
    library = profile + 4 + int.from_bytes(head[profile : profile + 4], "little")
    size = int.from_bytes(head[library : library + 4], "little")
    return head.startswith(MCAP_START) and head[library + 4 : library + 4 + size] == b"vtol-mj"


def _json_with(*keys: str) -> Callable[[Path], bool]:
    """A test that a file is a JSON object holding ``keys`` (what vtol-mj writes under its name)."""

    def written(path: Path) -> bool:
        try:
            data = json.loads(path.read_bytes())
        except (OSError, ValueError):
            return False
        return isinstance(data, dict) and set(keys) <= data.keys()

    return written


class Kind(NamedTuple):
    """What one command writes into its folder: ``files`` (and their temporaries: :data:`TEMPORARY`) and
    ``folders``. A folder holding any of them is that command's when its ``witness`` passes ``written``."""

    command: str
    files: frozenset[str]
    witness: str
    written: Callable[[Path], bool]
    folders: frozenset[str] = frozenset()


#: The name of a temporary file that vtol-mj writes and renames to FILE: ``.FILE.tmp``, or ``.FILE.`` and
#: the eight characters of ``tempfile.mkstemp`` (``io.channels.write_json``; ``.FILE.tmp``: an earlier version's).
TEMPORARY = re.compile(r"\.(?P<file>.+)\.(tmp|[a-z0-9_]{8})")
#: ``vtol-mj run``: its log of record is the witness. No marker file: a folder is a run's by its files
#: alone, so one written by any earlier version is too.
RUN = Kind("run", frozenset({"summary.json", "run.mcap", "run.rrd"}), "run.mcap", mcap_by_vtol_mj)
#: ``vtol-mj report`` (:func:`vtol_mj.studies.report.write`).
REPORT = Kind(
    "report",
    frozenset({"REPORT.md", "report.json", "campaign_clearance.png", "campaign_worst.png"}
              | {f"fig1{c}.png" for c in "abcde"}),
    "report.json",
    _json_with("scenario", "entries", "claims"),
)  # fmt: skip
#: ``vtol-mj sweep`` (``logs/``: ``--keep-logs``).
SWEEP = Kind(
    "sweep",
    frozenset({"sweep.json", "runs.jsonl", "runs.csv", "aggregate.csv", "aggregate.json"}),
    "sweep.json",
    _json_with("grid", "seeds"),  # (vtol_mj.studies.sweep.identity; before it, "scenario" held the text too)
    frozenset({"logs"}),
)

#: ``vtol-mj check`` (``check.json``; ``logs/``: the failing cases' runs, every case's with ``--keep-logs``).
CHECK = Kind(
    "check",
    frozenset({"check.json"}),
    "check.json",
    _json_with("suite", "cases"),  # (vtol_mj.studies.check.report)
    frozenset({"logs"}),
)


#: ``vtol-mj falsify`` (:mod:`vtol_mj.studies.falsify`; ``counterexamples/``: a scenario file per falsifying point).
FALSIFY = Kind(
    "falsify",
    frozenset({"falsify.json", "runs.jsonl", "runs.csv", "best.toml", "convergence.png", "result.json"}),
    "falsify.json",
    _json_with("spec", "space"),
    frozenset({"counterexamples"}),
)


def _own(entry: os.DirEntry[str], kind: Kind) -> bool:
    """Whether ``entry`` is a regular file ``kind``'s command writes (or one of its temporaries)."""
    temporary = TEMPORARY.fullmatch(entry.name)
    named = entry.name in kind.files or temporary is not None and temporary["file"] in kind.files
    return named and entry.is_file(follow_symlinks=False)


def foreign(path: Path, kind: Kind) -> str | None:
    """Why the folder ``path`` is not ``kind``'s (its first entry that the command does not write, or a
    missing witness), or None: it is empty or holds only what the command writes."""
    entries = sorted(os.scandir(path), key=lambda e: e.name)
    for e in entries:
        if not (_own(e, kind) or e.name in kind.folders and e.is_dir(follow_symlinks=False)):
            return f"it holds {e.name}, which vtol-mj {kind.command} does not write"
    if entries and not kind.written(path / kind.witness):
        return f"it holds no {kind.witness} written by vtol-mj {kind.command}"
    return None


def _clear(path: Path, kind: Kind) -> None:
    """Remove from the folder ``path`` the files ``kind``'s command wrote; anything else stays."""
    for e in list(os.scandir(path)):
        if _own(e, kind):
            os.unlink(e.path)


def _short(name: str) -> str:
    return name if len(name) <= 40 else f"{name[:20]}...{name[-12:]}"


def fits(path: Path, suffix: str = "") -> None:
    """Refuse the absolute, normalised ``path`` when it is longer than PATH_MAX or one of its names (the
    last with ``suffix``: a sibling's) longer than NAME_MAX of the filesystem it would be created on."""
    limit = os.pathconf("/", "PC_PATH_MAX")
    if (size := len(os.fsencode(f"{path}{suffix}"))) >= limit:
        raise OutDirError(f"{_short(str(path))} is {size} bytes long: more than a path may have ({limit - 1})")
    base = here = Path(path.anchor)
    for k, part in enumerate(path.parts[1:], 2):
        size, extra = len(os.fsencode(part)), len(os.fsencode(suffix)) if k == len(path.parts) else 0
        if size + extra > (limit := os.pathconf(base, "PC_NAME_MAX")):
            sibling = f" ({size + extra} with the suffix {suffix} of its temporary sibling)" if size <= limit else ""
            raise OutDirError(f"the name {_short(part)} is {size} bytes{sibling}: more than a name may have "
                              f"on its filesystem ({limit})")  # fmt: skip
        here = here / part
        if here.is_dir():
            base = here


def protected(path: Path, scenario_dir: str | None = None) -> str | None:
    """Why a command must not write into the absolute, resolved ``path`` (nor replace it): it is, or holds,
    the current folder or the home folder, or it holds the scenario file (``/`` holds them all); None if
    it may."""
    places = []
    with contextlib.suppress(OSError):  # a deleted current folder has no path
        places.append(("the current folder", Path(os.getcwd())))
    if os.path.isabs(home := os.path.expanduser("~")):  # "~" itself where no home is known
        places.append(("the home folder", Path(os.path.realpath(home))))
    if scenario_dir:  # the file itself: its folder and their parents hold it
        places.append(("the scenario file", Path(os.path.realpath(scenario_dir), "scenario")))
    hits = [("is" if path == where else "holds", what) for what, where in places if path in (where, *where.parents)]
    if not hits:
        return None
    verb, what = min(hits, key=lambda hit: hit[0] == "holds")  # "is the home folder" before "holds ..."
    return f"{verb} {what}"


def _unescape(field: str) -> str:
    """A path as /proc/self/mountinfo writes it (space, tab, newline, backslash as octal escapes)."""
    return re.sub(r"\\([0-7]{3})", lambda m: chr(int(m[1], 8)), field)


def mount_point(path: Path) -> bool:
    """Whether the folder ``path`` (absolute, resolved) is a mount point: on another filesystem than its
    parent (``os.path.ismount``: their ``st_dev`` differ), or a bind mount (in /proc/self/mountinfo)."""
    if os.path.ismount(path):
        return True
    try:
        lines = Path("/proc/self/mountinfo").read_text().splitlines()
    except OSError:
        return False
    return any(len(f := line.split()) > 4 and _unescape(f[4]) == str(path) for line in lines)


def _make(path: Path) -> list[Path]:
    """Create the folder ``path`` and its missing parents; the folders this call created, top first (one
    that another process created meanwhile is not among them)."""
    missing = []
    while not path.exists():
        missing.append(path)
        path = path.parent
    made = []
    for p in reversed(missing):
        try:
            p.mkdir()
        except FileExistsError:
            if not p.is_dir():
                raise
            continue
        made.append(p)
    return made


def _sibling(path: Path, suffix: str) -> Path:
    """Create the folder ``path`` + ``suffix`` beside ``path`` (``-2``, ``-3``, ... appended while taken:
    a killed run's with this process's id stays as it is)."""
    n = 1
    while True:
        sibling = path.with_name(f"{path.name}{suffix}" + (f"-{n}" if n > 1 else ""))
        try:
            sibling.mkdir()
            return sibling
        except FileExistsError:
            n += 1


def lock(path: Path) -> int:
    """An exclusive ``flock`` on the folder ``path`` (its descriptor; close it to release), or
    :class:`OutDirError` if another process holds it."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise OutDirError(f"{path} is in use by another vtol-mj process") from None
    return fd


class Folder:
    """A command's ``--out`` (``kind``: what the command writes). :meth:`check` resolves it and refuses what
    the module docstring lists, creating nothing; :meth:`claim` then creates and locks it and refuses it
    when it holds anything else than ``kind``'s files, or (without ``replace``) when it is not empty;
    :meth:`release` unlocks it. :attr:`path` is then the resolved folder (relative if it was given so)."""

    #: The suffix of the temporary sibling renamed into the folder's place (:class:`RunFolder`), if any: the
    #: folder's name must fit with it, and a mount point cannot be replaced by a rename.
    suffix = ""

    def __init__(self, path: str | Path, kind: Kind, *, replace: bool, scenario_dir: str | None = None):
        self.path, self.kind, self.replace, self.scenario_dir = Path(path), kind, replace, scenario_dir
        self._fd: int | None = None
        self._made: list[Path] = []

    def check(self) -> Path:
        """Resolve :attr:`path` (creating nothing) and refuse it where it must not be written."""
        try:
            real = Path(os.path.realpath(self.path))
            fits(real, self.suffix)
            if real.exists() and not real.is_dir():
                raise OutDirError(f"{self.path} exists and is not a directory")
            if why := protected(real, self.scenario_dir):
                raise OutDirError(f"{real} {why}: the output needs a folder of its own")
            if self.suffix and real.is_dir() and mount_point(real):
                raise OutDirError(f"{real} is a mount point: a run moves its files into place by a rename, "
                                  f"which cannot cross filesystems; give a folder inside it")  # fmt: skip
        except OSError as err:  # a relative path in a deleted current folder, a folder it cannot search
            raise OutDirError(f"{self.path}: {_reason(err)}") from None
        self.path = real if self.path.is_absolute() else Path(os.path.relpath(real))  # as the user gave it
        return self.path

    def claim(self) -> Path:
        """:meth:`check`, then create (if needed) and lock the folder; returns :attr:`path`."""
        path = self.check()
        try:
            self._made = _make(path)
        except OSError as err:
            raise OutDirError(f"cannot create {path}: {_reason(err)}") from None
        try:
            self._fd = lock(path)
            why = foreign(path, self.kind)
            entries = sorted(p.name for p in path.iterdir())
            if why:
                raise OutDirError(f"{path} is not a vtol-mj {self.kind.command} folder: {why}; give an empty or "
                                  f"new one")  # fmt: skip
            if entries and not self.replace:
                raise OutDirError(f"{path} is not empty ({entries[0]}, ...): use --force to replace it")
            if entries and not os.access(path, os.W_OK | os.X_OK):
                raise OutDirError(f"cannot replace the files in {path}: {os.strerror(errno.EACCES)}")
        except OutDirError:
            self.release(remove=True)
            raise
        except OSError as err:
            self.release(remove=True)
            raise OutDirError(f"cannot open {path}: {_reason(err)}") from None
        return path

    def release(self, *, remove: bool) -> None:
        """Drop the lock; with ``remove``, also the folders :meth:`claim` created, deepest first, while they
        are empty (nothing that another process put there is removed)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        for p in reversed(self._made if remove else []):
            try:
                p.rmdir()
            except OSError:
                break
        self._made = []


class RunFolder(Folder):
    """A run's ``--out``: :meth:`open` claims and locks it and makes the temporary sibling the run writes
    into (:attr:`staging`, ``DIR.partial-PID``); :meth:`commit` renames that into place; :meth:`discard`
    removes it and what :meth:`open` created. Refusals (the module docstring's, a mount point, not empty,
    a killed run's files left beside it, unwritable) are :class:`OutDirError` before anything runs. With
    ``force``, the run's files the folder held and what killed runs left are replaced at :meth:`commit`:
    a run that fails or is refused before then leaves them as they were."""

    def __init__(self, path: str | Path, *, force: bool = False, scenario_dir: str | None = None):
        super().__init__(path, RUN, replace=force, scenario_dir=scenario_dir)
        self.suffix = f".partial-{os.getpid()}"
        self.staging: Path | None = None

    def leftovers(self) -> list[Path]:
        """Staging folders of earlier runs into this folder that were killed before their commit (the lock
        is held: no live run writes to them)."""
        name = re.compile(re.escape(self.path.name) + r"\.partial-\d+(-\d+)?")
        found = (p for p in self.path.parent.iterdir() if name.fullmatch(p.name) and p != self.staging)
        return sorted(p for p in found if p.is_dir() and not p.is_symlink())

    def open(self) -> Path:
        """:meth:`claim` the folder, refuse killed runs' leftovers beside it (with ``force``: those that are not
        a run's), and make the staging folder; returns it."""
        path = self.claim()
        try:
            left = self.leftovers()
            if left and not self.replace:
                raise OutDirError(f"{left[0]} holds the files of a run that was killed (vtol-mj replay reads its "
                                  f"run.mcap): use --force to replace them")  # fmt: skip
            for p in left:
                if why := foreign(p, RUN):
                    raise OutDirError(f"{p} is not a killed vtol-mj run's folder: {why}; --force leaves it")
            self.staging = staging = _sibling(path, self.suffix)
            probe = staging / ".probe"
            probe.write_bytes(b"")
            probe.unlink()
        except OutDirError:
            self.discard()
            raise
        except OSError as err:
            self.discard()
            raise OutDirError(f"cannot write into {path.parent}: {_reason(err)}") from None
        return staging

    def commit(self) -> None:
        """Move the run's files into place: with ``force``, the run files the folder held and killed runs'
        leftovers go first (only those: anything else put there since stays), so that a rename replaces the
        empty folder. :class:`OutDirError`, naming where the files stay, if they cannot be moved."""
        assert self.staging is not None, "commit before open"
        try:
            if self.replace:
                _clear(self.path, RUN)
                for p in self.leftovers():
                    _clear(p, RUN)
                    with contextlib.suppress(OSError):
                        p.rmdir()
            try:
                os.rename(self.staging, self.path)
            except OSError as err:
                if err.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
                for entry in self.staging.iterdir():  # the folder was filled meanwhile: move file by file
                    os.replace(entry, self.path / entry.name)
                self.staging.rmdir()
        except OSError as err:
            raise OutDirError(f"the run's files stay in {self.staging}: cannot move them into {self.path}: "
                              f"{_reason(err)}") from None  # fmt: skip
        finally:
            self.release(remove=False)
        self.staging = None

    def discard(self) -> None:
        """Remove the staging folder and the folders :meth:`open` created; the folder's files stay."""
        if self.staging is not None:
            shutil.rmtree(self.staging, ignore_errors=True)
            self.staging = None
        self.release(remove=True)
