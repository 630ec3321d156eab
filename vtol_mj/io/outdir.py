"""Output folders a command owns: claimed and locked up front, refused when another process holds them
or (without ``--force``) when they are not empty; a run writes into a temporary sibling renamed into
place when it ends, so a folder never mixes the files of two runs.

The lock is ``fcntl.flock`` on the folder itself, held while the command runs: a second command into
the same folder fails at once with one line (:class:`OutDirError`), and the kernel drops the lock
when the holder dies, however it dies.
"""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
from pathlib import Path


class OutDirError(ValueError):
    """The folder cannot be used; the message is one line naming it."""


def _reason(err: OSError) -> str:
    return err.strerror or type(err).__name__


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


def claim(path: Path, *, force: bool) -> tuple[int, Path | None]:
    """Create (if needed) and lock the folder ``path``; refuse it when it holds files unless ``force``
    (the caller replaces them when its own files are ready: :meth:`RunFolder.commit`). Returns the lock's
    descriptor and the top-most folder created (None: it existed), for :func:`release`."""
    if path.exists() and not path.is_dir():
        raise OutDirError(f"{path} exists and is not a directory")
    top = path
    while not top.parent.exists():
        top = top.parent
    created = None if path.exists() else top
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutDirError(f"cannot create {path}: {_reason(err)}") from None
    fd = lock(path)
    entries = sorted(path.iterdir())
    if entries and not force:
        os.close(fd)
        raise OutDirError(f"{path} is not empty ({entries[0].name}, ...): use --force to replace it")
    if entries and not os.access(path, os.W_OK | os.X_OK):
        os.close(fd)
        raise OutDirError(f"--force: cannot clear {path}: {os.strerror(errno.EACCES)}")
    return fd, created


def _remove(entry: Path) -> None:
    shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()


def release(fd: int, created: Path | None, *, remove: bool) -> None:
    """Drop the lock; with ``remove``, also the folders :func:`claim` created (they are empty)."""
    os.close(fd)
    if remove and created is not None:
        shutil.rmtree(created, ignore_errors=True)


class RunFolder:
    """A run's ``--out``: :meth:`open` claims and locks it and makes the temporary sibling the run writes
    into (:attr:`staging`); :meth:`commit` renames that into place; :meth:`discard` removes it all.
    Refusals (in use, not empty, a killed run's files left beside it, unwritable) are :class:`OutDirError`
    before anything runs. With ``force``, what the folder held and what killed runs left are replaced at
    :meth:`commit`: a run that fails or is refused before then leaves them as they were."""

    def __init__(self, path: Path, *, force: bool = False):
        self.path, self.force = path, force
        self.staging = path.parent / f"{path.name}.partial-{os.getpid()}"  # a killed run's files stay here
        self._fd: int | None = None
        self._created: Path | None = None

    def leftovers(self) -> list[Path]:
        """Staging folders of earlier runs into this folder that were killed before their commit (the lock
        is held: no live run writes to them)."""
        return sorted(p for p in self.path.parent.glob(f"{self.path.name}.partial-*") if p != self.staging)

    def open(self) -> Path:
        self._fd, self._created = claim(self.path, force=self.force)
        left = self.leftovers()
        if left and not self.force:
            self.discard()
            raise OutDirError(f"{left[0]} holds the files of a run that was killed (vtol-mj replay reads its "
                              f"run.mcap): use --force to replace them")  # fmt: skip
        try:
            self.staging.mkdir()
            probe = self.staging / ".probe"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as err:
            self.discard()
            raise OutDirError(f"cannot write into {self.path.parent}: {_reason(err)}") from None
        return self.staging

    def commit(self) -> None:
        """Move the run's files into place: what the folder held (``force``) and killed runs' leftovers
        go first, so that a rename replaces the empty folder."""
        if self.force:
            for entry in [*self.path.iterdir(), *self.leftovers()]:
                _remove(entry)
        try:
            os.rename(self.staging, self.path)
        except OSError as err:
            if err.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
            for entry in self.staging.iterdir():  # the folder was filled meanwhile: move file by file
                os.replace(entry, self.path / entry.name)
            self.staging.rmdir()
        if self._fd is not None:
            release(self._fd, None, remove=False)
            self._fd = None

    def discard(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)
        if self._fd is not None:
            release(self._fd, self._created, remove=True)
            self._fd = None
