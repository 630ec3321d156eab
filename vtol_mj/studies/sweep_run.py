"""A sweep into its folder (``vtol-mj sweep``): claimed and locked, resumed from its journal, run, tabled.

:func:`run_sweep` claims the output folder (locked until the sweep ends: a concurrent sweep or ``--resume``
into it is refused), checks that a resume continues the same sweep (:func:`~vtol_mj.studies.sweep.difference`),
writes ``sweep.json``, runs the tasks the journal ``runs.jsonl`` lacks (each row appended as it finishes), and
writes ``runs.csv`` and the aggregates from every row, also when the sweep was stopped. :func:`claimed` is that
folder's part, which ``vtol-mj falsify`` shares.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..io.channels import write_json
from ..io.outdir import SWEEP, Folder, OutDirError
from ..sim.scenario import Scenario
from . import sweep


class SweepRefused(Exception):
    """A sweep refused before any run: its input or its folder (one line, naming the option)."""


@dataclass(frozen=True)
class SweepResult:
    """What a sweep wrote: its folder, every row (in task order), the aggregate table, the task count, whether
    every task ran, and why the executor could not run (``error``: a Dask cluster out of reach) if so."""

    out: Path
    rows: list[dict[str, Any]]
    table: list[dict[str, Any]]
    total: int
    complete: bool
    error: str | None = None

    @property
    def lost(self) -> list[dict[str, Any]]:
        """The rows of runs whose worker process died (:func:`~vtol_mj.studies.sweep.lost`)."""
        return [r for r in self.rows if sweep.lost(r)]

    @property
    def invalid(self) -> list[dict[str, Any]]:
        """The aggregate rows of the configurations with runs that could not fly."""
        return [a for a in self.table if a["invalid"]]


def run_sweep(
    base: Scenario,
    configs: list[dict[str, Any]],
    seeds: range,
    definition: dict[str, Any],
    *,
    out: Path,
    resume: bool,
    workers: int,
    dask: str | None,
    keep_logs: bool,
    stop: Callable[[], bool],
    progress: Callable[[int, int], None],
) -> SweepResult:
    """Every task of ``configs`` x ``seeds`` into the folder ``out`` (``definition``: the sweep's
    :func:`~vtol_mj.studies.sweep.identity`); with ``resume``, only those its journal lacks. ``progress(done,
    total)`` before the runs and after each; ``stop()`` true stops the sweep (finished rows kept).
    :class:`SweepRefused` (nothing run, the folder left as it was) if the folder cannot be claimed or holds
    another sweep."""
    with claimed(Folder(out, SWEEP, replace=True, scenario_dir=base.source_dir), "sweep.json", definition, resume,
                 what="sweep", difference=sweep.difference, refused=SweepRefused) as out:  # fmt: skip
        journal_path = out / "runs.jsonl"
        order = {sweep.task_id(c, s): i for i, (c, s) in enumerate((c, s) for c in configs for s in seeds)}
        rows = [r for r in sweep.Journal.read(journal_path) if r.get("task") in order]
        finished = {r["task"] for r in rows}
        tasks = [(c, s) for c in configs for s in seeds if sweep.task_id(c, s) not in finished]
        total = len(order)
        progress(total - len(tasks), total)
        journal = sweep.Journal(journal_path)

        def on_row(row: dict[str, Any]) -> None:
            journal.append(row)
            rows.append(row)
            progress(len(rows), total)

        error = None
        try:
            logs = str(out / "logs") if keep_logs else None
            complete = sweep.execute(tasks, base, workers=workers, dask=dask, log_dir=logs, on_row=on_row, stop=stop)
        except OSError as err:
            error, complete = f"--dask: cannot reach {dask}: {err}", False
        finally:
            journal.close()
        rows.sort(key=lambda r: order[r["task"]])
        sweep.write_table(out / "runs.csv", rows)
        table = sweep.aggregate(rows, configs)
        sweep.write_aggregate(out, table)
        return SweepResult(out, rows, table, total, complete, error)


@contextlib.contextmanager
def claimed(
    folder: Folder,
    definition_file: str,
    definition: dict[str, Any],
    resume: bool,
    *,
    what: str,
    difference: Callable[[dict[str, Any], dict[str, Any]], str | None],
    refused: type[Exception],
) -> Iterator[Path]:
    """A study's folder, claimed and locked for the block: ``refused`` (one line; nothing run, the folder left as
    it was) if it cannot be claimed, if a resume (``resume``) does not continue the same study (``what``: its noun;
    ``difference(old, new)`` of its definitions), or if a new study is begun in a folder holding one (its journal
    ``runs.jsonl``). Then ``definition`` is written to ``definition_file`` there."""
    try:
        out = folder.claim()
    except OutDirError as err:
        raise refused(f"--out: {err}") from None
    try:
        _check(out / definition_file, definition, resume, what, difference, refused)
    except refused:
        folder.release(remove=True)
        raise
    try:
        yield out
    finally:
        folder.release(remove=False)


def _check(def_path: Path, definition: dict[str, Any], resume: bool, what: str, difference, refused) -> None:
    """Refuse a resume of another study (or of none), and a new study into a folder that holds one; then write
    the definition."""
    out, journal = def_path.parent, def_path.parent / "runs.jsonl"
    if resume:
        if not def_path.exists():
            raise refused(f"--resume: {def_path} not found (not a {what} folder)")
        try:
            old = json.loads(def_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            why = getattr(err, "strerror", None) or err
            raise refused(f"--resume: {def_path}: not a {what} definition ({why})") from None
        if not isinstance(old, dict):
            raise refused(f"--resume: {def_path}: not a {what} definition")
        if why := difference(old, definition):
            raise refused(f"--resume: {out}: {why}")
    elif journal.exists():
        raise refused(f"--out: {out} already holds a {what} (use --resume to continue it)")
    try:
        write_json(def_path, definition)
    except OSError as err:
        raise refused(f"--out: cannot write into {out}: {err.strerror}") from None
