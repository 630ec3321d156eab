"""Validation campaigns: every combination of a parameter grid times a range of seeds.

A *configuration* is one combination of grid values; a *task* is a configuration and a seed
(``noise.seed``). Tasks run on a process pool (default) or a Dask distributed cluster; each
gives one row (its summary, flattened), appended to the journal ``runs.jsonl`` as soon as it
finishes, so an interrupted sweep keeps every finished row and ``--resume`` runs only the
missing tasks; ``runs.csv`` is written from the journal when the sweep ends or stops.
``aggregate.csv`` / ``aggregate.json`` hold one row per configuration: run count, collision
rate with its exact (Clopper-Pearson) 95 % upper bound, success rate, clearance quantiles and
step-time percentiles. A task's row depends only on its scenario and seed, never on the
executor or on the other tasks (:data:`~vtol_mj.sim.metrics.TIMING_FIELDS` aside); a row's
``outcome`` is its :class:`Verdict` (a task whose scenario could not be flown is ``invalid``); a task whose
worker process died is a row ``aborted`` with the reason, nothing measured. ``sweep.json`` holds the sweep's identity
(:func:`identity`: the grid, the seeds and a hash of every file its scenario reads), which
``--resume`` compares before it adds a row.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import modulefinder
import os
import stat
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np

from .. import __version__
from ..io.channels import strict_json, write_json
from ..sim.metrics import Outcome, Summary
from ..sim.scenario import OVERRIDES, Scenario, ScenarioError, from_dict, set_field
from . import executor


class Verdict(StrEnum):
    """A row's ``outcome``: its run's :class:`~vtol_mj.sim.metrics.Outcome`, or ``invalid`` (the task's scenario
    could not be flown: no run, nothing measured). The values are the strings ``runs.jsonl`` and ``runs.csv`` hold."""

    CONTROLLER_ERROR = Outcome.CONTROLLER_ERROR
    ABORTED = Outcome.ABORTED
    COLLIDED = Outcome.COLLIDED
    REACHED = Outcome.REACHED
    TIMEOUT = Outcome.TIMEOUT
    INVALID = "invalid"

    @classmethod
    def of(cls, row: dict[str, Any]) -> Verdict:
        """The verdict of a row (a ``ValueError`` if its ``outcome`` is none)."""
        return cls(row["outcome"])


#: The strings a row's ``outcome`` may hold.
VERDICTS = frozenset(v.value for v in Verdict)
#: The verdicts of a failed run (and any run with a contact: :func:`aggregate`).
FAILED = frozenset({Verdict.COLLIDED, Verdict.ABORTED, Verdict.CONTROLLER_ERROR})
#: The field ``--seeds`` sets in every run (a grid may not set it too).
SEED_FIELD = "noise.seed"
#: Columns of runs.csv before the summary's.
ID_FIELDS = ("task", "config")


def grid_keys() -> list[str]:
    """The short names a grid accepts: those of :data:`~vtol_mj.sim.scenario.OVERRIDES` but the seed's."""
    return [key for key, field in OVERRIDES.items() if field != SEED_FIELD]


def parse_grid(specs: Iterable[str]) -> dict[str, list[Any]]:
    """``["gamma=0.05,0.1", "obstacles.0.center=[7,6,0],[1,2,3]"]`` -> ``{"controller.gamma": [0.05, 0.1],
    "obstacles.0.center": [[7, 6, 0], [1, 2, 3]]}``.

    Values are split at the commas outside brackets and double-quoted strings (:func:`split_values`)
    and read as JSON where they parse (numbers, true/false, lists, ``"a,b"``), else kept as strings.
    """
    grid: dict[str, list[Any]] = {}
    for spec in specs:
        key, sep, values = spec.partition("=")
        key = key.strip()
        if not sep or not key or not values.strip():
            raise ScenarioError(f"--grid: {spec!r}: expected KEY=V1,V2,...")
        field = OVERRIDES.get(key, key)
        if field == SEED_FIELD:
            raise ScenarioError(f"--grid: {key}: the seed is set per run by --seeds")
        if field in grid:
            raise ScenarioError(f"--grid: {key}: given twice")
        try:
            pieces = [v.strip() for v in split_values(values)]
        except ValueError as err:
            raise ScenarioError(f"--grid: {key}: {err} in {values!r}") from None
        if any(v == "" for v in pieces):
            raise ScenarioError(f"--grid: {key}: empty value in {values!r}")
        grid[field] = [_value(v) for v in pieces]
    return grid


def split_values(text: str) -> list[str]:
    """``'[7,6,0],"a,b",c'`` -> ``['[7,6,0]', '"a,b"', 'c']``: ``text`` split at the commas outside
    brackets (``[]``, ``{}``) and double-quoted strings (``\\"`` escapes a quote); ``ValueError`` if a
    bracket or quote is not closed, or a bracket closes that was not opened."""
    pieces, depth, start, quoted, i = [], 0, 0, False, 0
    while i < len(text):
        ch = text[i]
        if quoted:
            if ch == "\\":
                i += 1
            elif ch == '"':
                quoted = False
        elif ch == '"':
            quoted = True
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
            if depth < 0:
                raise ValueError(f"unbalanced {ch!r}")
        elif ch == "," and depth == 0:
            pieces.append(text[start:i])
            start = i + 1
        i += 1
    if quoted or depth:
        raise ValueError("unclosed " + ("quote" if quoted else "bracket"))
    return [*pieces, text[start:]]


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _number(value: Any) -> Any:
    """A grid word ``inf``, ``-inf`` or ``nan`` as the float it names (JSON has no word for them; the grid,
    its hashes and rows keep the word); any other value as it is."""
    return float(value) if isinstance(value, str) and value.strip().lower().lstrip("+-") in ("inf", "nan") else value


def parse_seeds(spec: str) -> range:
    """``"A:B"`` -> ``range(A, B)`` (half-open); ``"S"`` -> ``range(S, S + 1)``."""
    a, sep, b = spec.partition(":")
    try:
        seeds = range(int(a), int(b)) if sep else range(int(a), int(a) + 1)
    except ValueError:
        raise ScenarioError(f"--seeds: {spec!r}: expected A:B with integers A < B") from None
    if len(seeds) == 0 or seeds.start < 0 or seeds.stop > 2**63:
        raise ScenarioError(f"--seeds: {spec!r}: expected 0 <= A < B <= 2^63")
    return seeds


def configurations(base: Scenario, grid: dict[str, list[Any]]) -> list[dict[str, Any]]:
    """Every combination of the grid values (in grid order), each validated against ``base``."""
    keys = list(grid)
    out = []
    for values in itertools.product(*(grid[k] for k in keys)):
        config = dict(zip(keys, values))
        scenario_for(base, config, seed=0)  # refuse a bad value before anything runs
        out.append(config)
    return out


def scenario_for(base: Scenario, config: dict[str, Any], seed: int) -> Scenario:
    """``base`` with the configuration's fields and ``noise.seed = seed``, re-validated."""
    data = base.model_dump(mode="json")
    for field, value in config.items():
        try:
            set_field(data, field, _number(value))
        except ScenarioError as err:
            raise ScenarioError(f"--grid: {err}") from None
    data["noise"]["seed"] = seed
    label = ", ".join(f"{k}={v}" for k, v in config.items()) or "base"
    return from_dict(data, origin=f"{base.name} [{label}]", source_text=base.source_text, source_dir=base.source_dir)


def canonical(value: Any) -> Any:
    """A grid value as it is hashed: numbers as floats (``3`` and ``3.0`` alike), lists element-wise."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    return value


def config_id(config: dict[str, Any]) -> str:
    """A short stable name of a configuration (its values :func:`canonical`: ``3`` and ``3.0`` alike)."""
    text = json.dumps({k: canonical(v) for k, v in config.items()}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def task_id(config: dict[str, Any], seed: int) -> str:
    return f"{config_id(config)}-s{seed}"


def _ids(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """The columns that name a task's row: its task and config ids and its grid values."""
    return {"task": task_id(config, seed), "config": config_id(config), **{f"grid.{k}": v for k, v in config.items()}}


def lost_row(config: dict[str, Any], seed: int, reason: str) -> dict[str, Any]:
    """The row of a task whose worker process died: ``aborted`` with the reason, nothing measured."""
    return {**_ids(config, seed), "seed": seed, "outcome": Verdict.ABORTED.value, "reason": reason}


def measured(row: dict[str, Any]) -> bool:
    """Whether a row's contacts were measured (a run that ran: not ``invalid``, its worker alive to the end)."""
    return Verdict.of(row) is Verdict.COLLIDED or math.isfinite(_float(row.get("contacts")))


def lost(row: dict[str, Any]) -> bool:
    """Whether a row is a lost run: one that ran (not ``invalid``) but whose worker died before it was measured."""
    return Verdict.of(row) is not Verdict.INVALID and not measured(row)


@dataclass(frozen=True)
class TaskResult:
    """What a worker sends back for one task: its run's summary, or (``summary`` None) why the task's scenario
    could not be flown."""

    config: dict[str, Any]
    seed: int
    summary: Summary | None
    reason: str | None = None

    def row(self) -> dict[str, Any]:
        """The task's row as ``runs.jsonl`` and ``runs.csv`` hold it: its ids, then the summary flattened (an
        invalid task: its verdict and the reason)."""
        ids = _ids(self.config, self.seed)
        if self.summary is None:
            return {**ids, "outcome": Verdict.INVALID.value, "reason": self.reason}
        return {**ids, **flatten(self.summary.as_dict())}


# -- the sweep's identity ------------------------------------------------------------------------

#: MJCF elements whose file attributes are read under ``<compiler meshdir=...>`` or ``texturedir`` (either
#: defaulting to ``assetdir``), as ``dm_control.mjcf`` reads them; other elements' files sit beside the file.
_ASSET_DIR = {"mesh": "meshdir", "hfield": "meshdir", "skin": "meshdir", "texture": "texturedir"}
#: Attributes that name a file (a cube texture's six faces too).
_FILE_ATTRIBUTES = ("file", "fileright", "fileleft", "fileup", "filedown", "filefront", "fileback")


def mjcf_files(path: Path) -> list[Path]:
    """An MJCF file and every file it reads, as ``dm_control.mjcf`` (the run's reader) resolves them: its
    ``<include>``s beside the including file (recursively), and the files of its meshes, height fields,
    skins and textures under that file's folder and its ``<compiler>``'s ``meshdir`` / ``texturedir`` /
    ``assetdir``. A file that does not parse as XML is listed alone (the run then refuses it)."""
    files: list[Path] = []
    todo = [path]
    while todo:
        xml = todo.pop(0)
        if xml in files:  # an include cycle
            continue
        files.append(xml)
        try:
            root = ElementTree.parse(xml).getroot() if xml.is_file() else None
        except (ElementTree.ParseError, OSError):
            root = None
        if root is None:
            continue
        compiler = {k: v for c in root.iter("compiler") for k, v in c.attrib.items()}
        for el in root.iter():
            if el.tag == "include" and "file" in el.attrib:
                todo.append(_joined(xml.parent, el.attrib["file"]))
                continue
            under = compiler.get(_ASSET_DIR[el.tag], compiler.get("assetdir", "")) if el.tag in _ASSET_DIR else ""
            files += [_joined(xml.parent, under, el.attrib[a]) for a in _FILE_ATTRIBUTES if el.attrib.get(a)]
    return list(dict.fromkeys(files))


def _joined(*parts: str | Path) -> Path:
    """The parts joined as ``os.path.join`` does (an absolute part restarts the path), normalized."""
    return Path(os.path.normpath(os.path.join(*parts)))


def files_read(sc: Scenario) -> dict[str, Path]:
    """The files a run of ``sc`` reads besides its scenario file, by what they are: ``vehicle file X`` for
    the vehicle's MJCF (a preset's packaged one too) and every file it includes or references
    (:func:`mjcf_files`), ``controller module X`` for a user's controller module beside the scenario
    (``controller.solver = "module:Class"`` with ``module.py`` there) and the modules beside it that it
    imports (:func:`plugin_imports`). Paths are named relative to the
    scenario's folder (a preset's: to the package's)."""
    from ..control.registry import BUILTIN, module_file
    from ..sim.build import vehicle_file
    from ..sim.vehicles import MODELS

    here, modules = Path(sc.source_dir or "."), Path(sc.controller_dir or ".")
    base = here if sc.vehicle.mjcf is not None else MODELS.parent
    files = {f"vehicle file {_relative(p, base)}": p for p in mjcf_files(vehicle_file(sc).path)}
    solver = sc.controller.solver
    module, sep, _ = solver.partition(":")
    if solver not in BUILTIN and sep and (path := module_file(module, sc.controller_dir)) is not None:
        for p in [path, *plugin_imports(module, modules)]:
            files[f"controller module {_relative(p, here)}"] = p
    return files


def plugin_imports(module: str, folder: Path) -> list[Path]:
    """The files of the modules beside a scenario that its controller module ``module`` imports, directly or
    through each other (a ``helpers.py``, a package of the user's), found by :mod:`modulefinder`: the files
    are compiled and their imports read, nothing is run. Modules found elsewhere (installed ones) are not
    listed; a file that does not compile ends the search there (the run then reports it)."""
    finder = modulefinder.ModuleFinder(path=[str(folder)])
    try:
        finder.import_hook(module)
    except (ImportError, SyntaxError, ValueError, OSError):
        pass
    found = (getattr(m, "__file__", None) for name, m in finder.modules.items() if name != module)
    files = [Path(f) for f in found if f]
    return sorted(p for p in files if p.suffix == ".py")


def _relative(path: Path, base: Path) -> str:
    try:
        return str(path.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path)


def digest(path: Path) -> str:
    """SHA-256 of a regular file's bytes (read in chunks: any size), else ``missing``, ``not a regular
    file`` (a device or a FIFO is never read) or ``unreadable (reason)``."""
    try:
        if not stat.S_ISREG(path.stat().st_mode):
            return "not a regular file"
        with path.open("rb") as f:
            return hashlib.file_digest(f, "sha256").hexdigest()
    except FileNotFoundError:
        return "missing"
    except OSError as err:
        return f"unreadable ({err.strerror or err})"


def identity(
    base: Scenario, configs: list[dict[str, Any]], grid: dict[str, list[Any]], seeds: range, scenario_file: str
) -> dict[str, Any]:
    """What a sweep is, as ``sweep.json`` records it and ``--resume`` compares it (:func:`difference`): the
    vtol-mj version, the grid (values :func:`canonical`), the seeds, and ``inputs``: a SHA-256 of the
    scenario's text (``scenario_file`` names it) and of every file any configuration reads
    (:func:`files_read`: a grid may set the vehicle or the controller)."""
    files: dict[str, Path] = {}
    for config in configs:
        files.update(files_read(scenario_for(base, config, seed=0)))
    inputs = {f"scenario file {scenario_file}": hashlib.sha256(base.source_text.encode()).hexdigest()}
    inputs.update({label: digest(path) for label, path in files.items()})
    return {
        "version": __version__,
        "grid": {k: [canonical(v) for v in vals] for k, vals in grid.items()},
        "seeds": [seeds.start, seeds.stop],
        "inputs": inputs,
    }


def difference(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """The first thing in which sweep identity ``new`` differs from ``old`` (:func:`identity`), in words
    (``vehicle file X changed since the sweep began``); None if they are the same sweep."""
    for key, what in (("seeds", "the seeds differ"), ("grid", "the grid differs")):
        if old.get(key) != new[key]:
            return f"a different sweep ({what})"
    before, now = old.get("inputs"), new["inputs"]
    if not isinstance(before, dict):
        return "the sweep was begun by a vtol-mj that did not record the files its scenario reads"
    for label in dict.fromkeys([*now, *before]):
        if before.get(label) != now.get(label):
            if label not in before:
                return f"{label} is read now but was not when the sweep began"
            if label not in now:
                return f"{label} was read when the sweep began but is not now"
            return f"{label} changed since the sweep began"
    if old.get("version") != new["version"]:
        return f"the sweep began on vtol-mj {old.get('version')}, this is vtol-mj {new['version']}"
    return None


def run_task(
    base_data: dict[str, Any],
    source_text: str,
    source_dir: str,
    config: dict[str, Any],
    seed: int,
    log_dir: str | None = None,
) -> TaskResult:
    """One task in a worker: its run's summary, or why its scenario could not be flown.

    Takes plain data (picklable for any executor). ``log_dir``: also record ``run.mcap`` there.
    """
    from ..io.writer import McapRecorder
    from ..sim.runner import run

    base = from_dict(base_data, origin="sweep", source_text=source_text, source_dir=source_dir)
    sc = scenario_for(base, config, seed)
    recorder = None
    if log_dir is not None:
        path = Path(log_dir) / task_id(config, seed)
        path.mkdir(parents=True, exist_ok=True)
        recorder = McapRecorder(path, rrd=False)
    try:
        summary = run(sc, recorder=recorder).summary
    except ScenarioError as err:  # found only once the scene is built (the airframe inside an obstacle)
        if recorder is not None:
            recorder.close()
        return TaskResult(config, seed, None, str(err))
    return TaskResult(config, seed, summary)


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}, "c": [1, 2]}`` -> ``{"a.b": 1, "c": "[1, 2]"}`` (lists as JSON)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = strict_json(v) if isinstance(v, list) else v
    return out


class Journal:
    """``runs.jsonl``: one JSON row per finished task, appended and flushed as it arrives, so
    every finished run survives any interruption (``--resume`` reads it back)."""

    def __init__(self, path: Path):
        self.path = path
        cut = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
        self._file = path.open("a")
        if cut:  # a row cut by a kill: end its line, so the next row starts on its own
            self._file.write("\n")

    @staticmethod
    def read(path: Path) -> list[dict[str, Any]]:
        """The journal's rows, one per task (the first row of a task id; a later one is a duplicate). A line that
        is not a row (cut by a kill, or without a :class:`Verdict`) is skipped: that task runs again."""
        if not path.exists():
            return []
        rows: dict[str, dict[str, Any]] = {}
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a kill
                continue
            if isinstance(row, dict) and "task" in row and row.get("outcome") in VERDICTS:
                rows.setdefault(row["task"], row)
        return list(rows.values())

    def append(self, row: dict[str, Any]) -> None:
        self._file.write(strict_json(row) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def write_table(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rows as CSV (columns in first-seen order; missing values empty), via a temporary file."""
    columns: dict[str, None] = {}
    for r in rows:
        columns.update(dict.fromkeys(r))
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        w.writerows({k: "" if v is None else v for k, v in r.items()} for r in rows)
    tmp.replace(path)


def _float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def aggregate(rows: list[dict[str, Any]], configs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per configuration (in ``configs`` order, those with at least one row; one whose every
    run was ``invalid`` has ``runs`` 0 and only its ``invalid`` count).

    ``collided``: outcome ``collided`` or any contact; ``controller_errors``: outcome ``controller_error`` (a
    user's controller raised or gave no input at some sample); ``failed``: a run that collided, aborted (a
    crash: the vehicle flown into the singularity, the simulation invalid) or had a controller error. Rates
    count the runs that ran (``invalid`` rows,
    scenarios that could not be flown, are counted apart); ``lost`` runs (their worker process died:
    aborted, nothing measured, see :func:`measured`) are failed runs, and left out of the collision
    rate, which is over the runs whose contacts were measured (None if none were). The 95 % upper
    bounds are the exact Clopper-Pearson interval's (``scipy.stats.binomtest``). Clearance quantiles are over the runs'
    minimum clearances; step times: the median of the runs' medians and the largest p95 / p99 / max.
    """
    out = []
    for config in configs:
        cid = config_id(config)
        every = [r for r in rows if r["config"] == cid]
        mine = [r for r in every if Verdict.of(r) is not Verdict.INVALID]
        if not every:
            continue
        if not mine:
            out.append({"config": cid, **config, "runs": 0, "invalid": len(every)})
            continue
        n = len(mine)
        m = sum(measured(r) for r in mine)
        verdicts = [Verdict.of(r) for r in mine]
        contact = [_float(r.get("contacts")) > 0 for r in mine]
        collided = sum(v is Verdict.COLLIDED or c for v, c in zip(verdicts, contact))
        aborted = verdicts.count(Verdict.ABORTED)
        errors = verdicts.count(Verdict.CONTROLLER_ERROR)
        failed = sum(v in FAILED or c for v, c in zip(verdicts, contact))
        reached = verdicts.count(Verdict.REACHED)

        def upper95(k: int, n: int = n) -> float:
            return upper_bound(k, n, 0.95)

        agg = {
            "config": cid,
            **config,
            "runs": n,
            "invalid": len(every) - n,
            "lost": n - m,
            "collided": collided,
            "collision_rate": collided / m if m else None,
            "collision_rate_upper95": upper95(collided, m) if m else None,
            "aborted": aborted,
            "controller_errors": errors,
            "failed": failed,
            "failure_rate": failed / n,
            "failure_rate_upper95": upper95(failed),
            "success_rate": reached / n,
        }
        for metric in ("min_center_clearance", "min_geometric_clearance"):
            vals = np.array([_float(r.get(metric)) for r in mine])
            vals = vals[np.isfinite(vals)]
            for label, q in (("min", 0.0), ("q01", 0.01), ("q05", 0.05), ("median", 0.5)):
                agg[f"{metric}.{label}"] = float(np.quantile(vals, q)) if len(vals) else None
        med = [_float(r.get("step_time_ms.median")) for r in mine]
        agg["step_time_ms.median"] = float(np.nanmedian(med)) if np.isfinite(med).any() else None
        for p in ("p95", "p99", "max"):
            times = [_float(r.get(f"step_time_ms.{p}")) for r in mine]
            agg[f"step_time_ms.{p}"] = float(np.nanmax(times)) if np.isfinite(times).any() else None
        out.append(agg)
    return out


def upper_bound(k: int, n: int, confidence: float = 0.95) -> float:
    """The exact (Clopper-Pearson) upper bound at ``confidence`` of a rate of which ``k`` of ``n`` runs were
    seen (``scipy.stats.binomtest``): the rates of the sweep's aggregates, of campaigns and of ``vtol-mj check``."""
    from scipy.stats import binomtest

    return float(binomtest(k, n).proportion_ci(confidence_level=confidence, method="exact").high)


def write_aggregate(out: Path, table: list[dict[str, Any]]) -> None:
    """``aggregate.json`` and ``aggregate.csv`` (written to temporary names, then renamed)."""
    write_json(out / "aggregate.json", table)
    write_table(out / "aggregate.csv", table)


def execute(
    tasks: list[tuple[dict[str, Any], int]],
    base: Scenario,
    *,
    workers: int,
    dask: str | None,
    log_dir: str | None,
    on_row: Callable[[dict[str, Any]], None],
    stop: Callable[[], bool] = lambda: False,
) -> bool:
    """Run the tasks on :func:`~vtol_mj.studies.executor.execute`; ``on_row`` gets each task's row
    (:meth:`TaskResult.row`) as it finishes (in completion order; a task whose worker process died: its
    :func:`lost_row`). Returns False if ``stop()`` turned true (finished rows kept)."""
    base_data, text = base.model_dump(mode="json"), base.source_text
    args = [(base_data, text, base.source_dir, config, seed, log_dir) for config, seed in tasks]

    def died(i: int, reason: str) -> None:
        on_row(lost_row(*tasks[i], reason))

    def done(_: int, result: TaskResult) -> None:
        on_row(result.row())

    return executor.execute(run_task, args, workers=workers, dask=dask, on_result=done, on_lost=died, stop=stop)
