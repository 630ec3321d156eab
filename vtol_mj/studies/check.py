"""Clearance regression suites (``vtol-mj check``, the pytest plugin): a suite file, its goldens, the rules.

A *suite* is a TOML file a user keeps in their own repository (:func:`load_suite`): the cases to fly (a scenario
file or a glob of them, each with overrides and a seed, or several seeds), what to assert per case, and where
the goldens live (``goldens``, default ``<suite stem>.golden.json`` beside it; paths are relative to the suite
file). A case is of one of three kinds:

* ``golden`` (the default): one run, deterministic on a build; no contact, minimum geometric clearance above
  ``min_clearance``, the golden's outcome (or the case's ``outcome``), and ``|clearance - golden| <= tolerance``
  for the minimum centre and geometric clearances (:data:`METRICS`);
* ``sample-path``: one run of a noisy closed loop, which a last-bit change anywhere sends elsewhere: its
  safety only (no contact, the floor, the outcome); its golden is kept for information;
* ``distribution``: several seeds (``seeds``), judged as a campaign judges them: the failed runs (collided,
  aborted, a controller error, any contact: :data:`vtol_mj.studies.sweep.FAILED`), whose exact (Clopper-Pearson)
  upper bound at ``confidence`` must be at most ``max_failure_rate``, and the ``quantile`` of the runs' minimum
  geometric clearances (a sample, ``inverted_cdf``; a run without one counts as -inf), which must lie above
  ``min_quantile_clearance``. Its golden (the counts, the bound, the quantile) is kept for information.

Cases fly through the sweep's task (:func:`vtol_mj.studies.sweep.run_task`) on its executor
(:func:`vtol_mj.studies.executor.execute`), each recording ``run.mcap``; :func:`judge` compares a case's rows with
its golden; :func:`record` gives the goldens to write, refusing a run that collided, aborted, had a controller
error or could not fly unless asked. The goldens file is ``{case: {outcome, contacts, min_center_clearance,
min_geometric_clearance, scenario}}`` (a distribution case: ``{runs, failed, failure_rate_upper, clearance_quantile,
scenario}``; ``scenario``: the case's :func:`fingerprint`, which a one-run case's check compares: a golden recorded
for another scenario is stale, not a regression), written atomically (:func:`vtol_mj.io.channels.write_json`).
"""

from __future__ import annotations

import fnmatch
import math
import os
import re
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError

from ..io.channels import write_json
from ..sim.scenario import (
    MAX_FILE_BYTES,
    OVERRIDES,
    Bool,
    FiniteFloat,
    Int,
    Scenario,
    ScenarioError,
    Text,
    load_scenario,
    scenario_path,
    unknown_key,
)
from . import executor, sweep
from .sweep import FAILED, Verdict

#: The clearances a golden case compares [m].
METRICS = ("min_center_clearance", "min_geometric_clearance")
#: What a golden of a one-run case holds.
GOLDEN_FIELDS = ("outcome", "contacts", *METRICS)
#: |clearance - golden| allowed by default [m] (the project's suite, ``tests/golden/clearance.toml``, says why).
TOLERANCE = 0.01
KINDS = ("golden", "sample-path", "distribution")
#: The outcomes a case may expect.
OUTCOMES = tuple(v.value for v in Verdict if v is not Verdict.INVALID)

Name = Annotated[str, Strict(), Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.-]+$")]
NonNegative = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]
Rate = Annotated[float, Strict(), Field(ge=0, le=1, allow_inf_nan=False)]
Open01 = Annotated[float, Strict(), Field(gt=0, lt=1, allow_inf_nan=False)]
Seed = Annotated[Int, Field(ge=0, lt=2**63)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CaseEntry(_Strict):
    """One ``[[case]]`` table of a suite file, as written (a glob in ``scenario`` stands for several cases)."""

    #: The case's name (its golden's key, its log folder); default the scenario file's stem. With a glob:
    #: a prefix, each case ``NAME-STEM``.
    name: Name | None = None
    #: A scenario file relative to the suite file, a glob of them (``counterexamples/*.toml``), or a bundled name.
    scenario: Text
    #: Overrides: the short names of ``vtol_mj.sim.scenario.OVERRIDES`` or dotted scenario fields.
    set: dict[str, Any] = {}
    #: The run's ``noise.seed`` (default: the scenario's own); ``seeds``: a distribution's, ``"A:B"`` or a list.
    seed: Seed | None = None
    seeds: Text | list[Seed] | None = None
    kind: Literal[KINDS] | None = None  # type: ignore[valid-type]
    #: Marked ``slow`` in pytest (deselected by ``-m "not slow"``); skipped by ``vtol-mj check --skip-slow``.
    slow: Bool = False
    tolerance: NonNegative | None = None
    min_clearance: FiniteFloat | None = None
    outcome: Literal[OUTCOMES] | None = None  # type: ignore[valid-type]
    max_failure_rate: Rate | None = None
    confidence: Open01 | None = None
    quantile: Rate | None = None
    min_quantile_clearance: FiniteFloat | None = None


class SuiteFile(_Strict):
    """A suite file's top level: its defaults and its cases."""

    goldens: Text | None = None
    tolerance: NonNegative = TOLERANCE
    #: The floor of every case's minimum geometric clearance [m] (strictly above it).
    min_clearance: FiniteFloat = 0.0
    confidence: Open01 = 0.95
    quantile: Rate = 0.05
    case: list[CaseEntry] = []


@dataclass(frozen=True)
class Case:
    """One case as it flies: its scenario, the sweep configuration (dotted fields, the seed apart) and seeds."""

    name: str
    kind: str
    scenario: Path
    config: dict[str, Any]
    seeds: tuple[int, ...]
    slow: bool
    tolerance: float
    min_clearance: float
    outcome: str | None
    max_failure_rate: float | None = None
    confidence: float = 0.95
    quantile: float = 0.05
    min_quantile_clearance: float = 0.0
    #: The scenario as validated (the sweep's task takes its plain data).
    base: Scenario | None = field(default=None, compare=False, repr=False)


@dataclass(frozen=True)
class Suite:
    path: Path
    goldens: Path
    cases: list[Case]

    def select(self, patterns: Iterable[str] = (), skip_slow: bool = False) -> list[Case]:
        """The cases whose names match any of ``patterns`` (``fnmatch``; none given: all), slow ones dropped with
        ``skip_slow``; :class:`ScenarioError` if a pattern matches no case."""
        patterns = list(patterns)
        for p in patterns:
            if not any(fnmatch.fnmatchcase(c.name, p) for c in self.cases):
                raise ScenarioError(f"--case: {p!r} matches no case of {self.path}")
        chosen = [c for c in self.cases if not patterns or any(fnmatch.fnmatchcase(c.name, p) for p in patterns)]
        return [c for c in chosen if not (skip_slow and c.slow)]


# -- the suite file ----------------------------------------------------------------------------------


def _one_line(err: ValidationError, origin: str) -> str:
    e = sorted(err.errors(), key=lambda e: e["type"] != "extra_forbidden")[0]
    loc = tuple(e["loc"])
    where = ".".join(str(p) for p in loc)
    if e["type"] == "extra_forbidden":
        model = CaseEntry if loc and loc[0] == "case" and len(loc) > 2 else SuiteFile
        msg = unknown_key(str(loc[-1]), list(model.model_fields))
    elif e["type"] == "missing":
        msg = "required field is missing"
    else:
        msg = e["msg"].replace("Value error, ", "")
    return f"{origin}: {where}: {msg}" if where else f"{origin}: {msg}"


def read_suite(path: str | Path) -> SuiteFile:
    """A suite file parsed and validated, nothing else read (:class:`ScenarioError`: one line)."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: cannot read: {'no such file' if not path.exists() else 'not a regular file'}")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise ScenarioError(f"{path}: larger than a suite ({MAX_FILE_BYTES >> 20} MB at most)")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read: {getattr(err, 'strerror', None) or err}") from None
    return parse_suite(text, str(path))


def parse_suite(text: str, origin: str) -> SuiteFile:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{origin}: invalid TOML: {err}") from None
    except RecursionError:
        raise ScenarioError(f"{origin}: invalid TOML: arrays or tables nested too deeply") from None
    try:
        return SuiteFile.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(_one_line(err, origin)) from None


def _is_glob(text: str) -> bool:
    return any(ch in text for ch in "*?[")


def _scenario_files(entry: CaseEntry, here: Path, where: str) -> list[Path]:
    if _is_glob(entry.scenario):
        found = sorted(p for p in here.glob(entry.scenario) if p.is_file())
        if not found:
            raise ScenarioError(f"{where}.scenario: {entry.scenario!r} matches no file (relative to {here})")
        return found
    path = here / entry.scenario
    return [path if path.exists() else scenario_path(entry.scenario)]


def _seed_and_config(entry: CaseEntry, where: str) -> tuple[int | None, dict[str, Any]]:
    """The seed the case's ``set`` gives (``seed`` or ``noise.seed``), and the other overrides as dotted fields."""
    seed, config = None, {}
    for key, value in entry.set.items():
        dotted = OVERRIDES.get(key, key)
        if dotted == sweep.SEED_FIELD:
            if entry.seed is not None or entry.seeds is not None:
                raise ScenarioError(f"{where}.set.{key}: the seed is given twice (set.{key} and seed/seeds)")
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**63:
                raise ScenarioError(f"{where}.set.{key}: expected an integer 0 <= seed < 2^63")
            seed = value
            continue
        if dotted in config:
            raise ScenarioError(f"{where}.set.{key}: {dotted} is given twice")
        config[dotted] = value
    return (entry.seed if seed is None else seed), config


def _seeds(entry: CaseEntry, where: str) -> list[int] | None:
    if entry.seeds is None:
        return None
    if isinstance(entry.seeds, str):
        try:
            seeds = list(sweep.parse_seeds(entry.seeds))
        except ScenarioError as err:
            raise ScenarioError(f"{where}.seeds: {str(err).removeprefix('--seeds: ')}") from None
    else:
        seeds = list(entry.seeds)
    if len(seeds) < 2 or len(set(seeds)) != len(seeds):
        raise ScenarioError(f"{where}.seeds: a distribution takes at least two distinct seeds")
    return seeds


def untrusted_module(sc: Scenario) -> str | None:
    """Why flying ``sc`` needs ``--trust-code`` (a controller module beside it, not the package's), or None."""
    from ..control import registry

    module, sep, _ = sc.controller.solver.partition(":")
    if sc.controller.solver in registry.BUILTIN or not sep:
        return None
    path = registry.module_file(module, sc.controller_dir)
    if path is None or registry.trusted(None) or path.resolve().is_relative_to(registry.PACKAGE_DIR):
        return None
    return f"controller.solver: the Python file {path} beside the scenario runs when it flies: pass --trust-code"


def load_suite(path: str | Path, *, scenarios: bool = True) -> Suite:
    """The suite at ``path``, every case resolved (globs expanded, names unique). With ``scenarios`` every case's
    scenario is loaded and its overrides and seeds validated as the run will take them (a user's controller module
    needing ``--trust-code`` refused); without, only the suite file and the globs are read (pytest's collection).
    :class:`ScenarioError` with one line naming the file and the field."""
    path = Path(path)
    data = read_suite(path)
    here = path.resolve().parent
    goldens = here / data.goldens if data.goldens else here / f"{path.stem}.golden.json"
    cases: list[Case] = []
    names: dict[str, str] = {}
    for i, entry in enumerate(data.case):
        where = f"{path}: case.{i}"
        kind = entry.kind or ("distribution" if entry.seeds is not None else "golden")
        seed, config = _seed_and_config(entry, where)
        seeds = _seeds(entry, where)
        if kind == "distribution":
            if seeds is None:
                raise ScenarioError(f'{where}.seeds: a distribution case needs seeds ("A:B" or a list)')
            if entry.max_failure_rate is None:
                raise ScenarioError(f"{where}.max_failure_rate: a distribution case needs it (the largest failure "
                                    f"rate its upper bound may show)")  # fmt: skip
            if entry.tolerance is not None or entry.outcome is not None:
                key = "tolerance" if entry.tolerance is not None else "outcome"
                raise ScenarioError(f"{where}.{key}: a distribution case is judged by its failure rate and "
                                    f"clearance quantile")  # fmt: skip
        else:
            if seeds is not None:
                raise ScenarioError(f"{where}.seeds: a {kind} case flies one seed (seed = S); several: kind = "
                                    f"\"distribution\"")  # fmt: skip
            for key in ("max_failure_rate", "confidence", "quantile", "min_quantile_clearance"):
                if getattr(entry, key) is not None:
                    raise ScenarioError(f"{where}.{key}: only a distribution case takes it")
        files = _scenario_files(entry, here, where)
        for file in files:
            if _is_glob(entry.scenario):
                name = f"{entry.name}-{file.stem}" if entry.name else file.stem
            else:
                name = entry.name or file.stem
            if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
                raise ScenarioError(f"{where}.name: {name!r}: use letters, digits, '-', '_' or '.'")
            if name in names:
                raise ScenarioError(f"{where}.name: {name!r} is already the name of {names[name]}")
            names[name] = f"case.{i}"
            base = None
            run_seeds = tuple(seeds) if seeds is not None else (seed,)
            if scenarios:
                base = _validated(file, config, run_seeds, f"{where} ({name})")
                run_seeds = tuple(base.noise.seed if s is None else s for s in run_seeds)
            min_clearance = data.min_clearance if entry.min_clearance is None else entry.min_clearance
            cases.append(
                Case(
                    name=name,
                    kind=kind,
                    scenario=file,
                    config=config,
                    seeds=run_seeds,  # type: ignore[arg-type]  # None only without scenarios (not flown)
                    slow=entry.slow,
                    tolerance=data.tolerance if entry.tolerance is None else entry.tolerance,
                    min_clearance=min_clearance,
                    outcome=entry.outcome,
                    max_failure_rate=entry.max_failure_rate,
                    confidence=entry.confidence or data.confidence,
                    quantile=data.quantile if entry.quantile is None else entry.quantile,
                    min_quantile_clearance=(
                        min_clearance if entry.min_quantile_clearance is None else entry.min_quantile_clearance
                    ),
                    base=base,
                )
            )
    return Suite(path, goldens, cases)


def _validated(file: Path, config: dict[str, Any], seeds: tuple[int | None, ...], where: str) -> Scenario:
    try:
        base = load_scenario(file)
    except ScenarioError as err:
        raise ScenarioError(f"{where}.scenario: {err}") from None
    seed = seeds[0]  # (the seeds are in range: one of them validates the others' scenarios too)
    try:
        sc = sweep.scenario_for(base, config, base.noise.seed if seed is None else seed)
    except ScenarioError as err:
        raise ScenarioError(f"{where}: {str(err).removeprefix('--grid: ')}") from None
    if why := untrusted_module(sc):
        raise ScenarioError(f"{where}: {why}")
    return base


# -- flying ------------------------------------------------------------------------------------------


def log_of(logs: Path, case: Case, seed: int) -> Path:
    """Where a case's run of ``seed`` records its ``run.mcap``: ``LOGS/CASE/TASK/run.mcap``."""
    return logs / case.name / sweep.task_id(case.config, seed) / "run.mcap"


def logs_of(case: Case, rows: list[dict[str, Any]], logs: Path | None) -> list[Path]:
    """The logs a case's runs recorded (its rows in seed order), the worst run's first (the lowest clearance)."""
    if logs is None:
        return []
    ranked = sorted(zip(case.seeds, rows), key=lambda sr: clearance(sr[1]))
    return [p for seed, _ in ranked if (p := log_of(logs, case, seed)).exists()]


def task_args(case: Case, seed: int, logs: Path | None) -> tuple:
    """The arguments of :func:`vtol_mj.studies.sweep.run_task` for one run of a case."""
    assert case.base is not None, "a case loaded without its scenario does not fly"
    log_dir = str(logs / case.name) if logs is not None else None
    return (case.base.model_dump(mode="json"), case.base.source_text, case.base.source_dir, case.config, seed,
            log_dir)  # fmt: skip


def fly(
    cases: list[Case],
    *,
    logs: Path | None,
    workers: int,
    dask: str | None = None,
    stop: Callable[[], bool] = lambda: False,
    on_case: Callable[[Case, list[dict[str, Any]]], None] | None = None,
    on_run: Callable[[], None] = lambda: None,
) -> tuple[dict[str, list[dict[str, Any]]], bool]:
    """Every run of ``cases`` on the sweep's executor; each case's rows (seed order) and whether every run ran.
    ``on_case(case, rows)`` as each case's last run finishes, ``on_run()`` after every run."""
    tasks = [(case, seed) for case in cases for seed in case.seeds]
    args = [task_args(case, seed, logs) for case, seed in tasks]
    got: dict[int, dict[str, Any]] = {}
    left = {case.name: len(case.seeds) for case in cases}

    def arrived(i: int, row: dict[str, Any]) -> None:
        got[i] = row
        on_run()
        case = tasks[i][0]
        left[case.name] -= 1
        if not left[case.name] and on_case is not None:
            on_case(case, _rows_of(case, tasks, got))

    def done(i: int, result: sweep.TaskResult) -> None:
        arrived(i, result.row())

    def died(i: int, reason: str) -> None:
        case, seed = tasks[i]
        arrived(i, sweep.lost_row(case.config, seed, reason))

    complete = executor.execute(sweep.run_task, args, workers=workers, dask=dask, on_result=done, on_lost=died,
                                stop=stop)  # fmt: skip
    rows = {case.name: _rows_of(case, tasks, got) for case in cases if not left[case.name]}
    return rows, complete


def _rows_of(case: Case, tasks: list[tuple[Case, int]], got: dict[int, dict[str, Any]]) -> list[dict[str, Any]]:
    return [got[i] for i, (c, _) in enumerate(tasks) if c.name == case.name and i in got]


def fly_here(case: Case, logs: Path | None) -> list[dict[str, Any]]:
    """A case's runs in this process, one after the other (the pytest plugin's), through the same task."""
    return [sweep.run_task(*task_args(case, seed, logs)).row() for seed in case.seeds]


# -- judging -----------------------------------------------------------------------------------------


@dataclass
class Result:
    """A case judged: ``failures`` (one line each; none: it holds), what was measured (the golden's fields), the
    golden it was compared with, and its runs' logs."""

    case: Case
    measured: dict[str, Any]
    golden: dict[str, Any] | None
    failures: list[str]
    rows: list[dict[str, Any]]
    logs: list[Path] = field(default_factory=list)
    #: A run that could not fly (an invalid scenario, a lost worker): JUnit's ``error`` rather than ``failure``.
    error: bool = False

    @property
    def passed(self) -> bool:
        return not self.failures

    @property
    def seconds(self) -> float:
        return sum(_float(r.get("wall_time_s")) + _float(r.get("setup_time_s")) for r in self.rows if sweep.measured(r))

    def line(self, width: int = 0) -> str:
        """The case's line: ``PASS name  what`` or ``FAIL name  why; log: PATH`` (the name padded to ``width``)."""
        name = self.case.name.ljust(width)
        if self.passed:
            return f"PASS {name}  {describe(self.case, self.measured, self.golden)}"
        log = f"; log: {self.logs[0]}" if self.logs else ""
        return f"FAIL {name}  {'; '.join(self.failures)}{log}"

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.case.name, "kind": self.case.kind, "passed": self.passed, "failures": self.failures,
                "measured": self.measured, "golden": self.golden, "logs": [str(p) for p in self.logs],
                "seeds": list(self.case.seeds)}  # fmt: skip


def _float(v: Any) -> float:
    try:
        return float(v) if v is not None and v != "" else math.nan
    except (TypeError, ValueError):
        return math.nan


def _m(v: Any) -> str:
    return "n/a" if v is None or not math.isfinite(_float(v)) else f"{float(v):.4f} m"


def clearance(row: dict[str, Any]) -> float:
    """A run's minimum geometric clearance (-inf where none was measured: an abort, a lost worker)."""
    v = _float(row.get("min_geometric_clearance"))
    return v if math.isfinite(v) else -math.inf


def failed(row: dict[str, Any]) -> bool:
    """A failed run: collided, aborted, a controller error, any contact, or not measured (lost, invalid)."""
    return Verdict.of(row) in FAILED or _float(row.get("contacts")) > 0 or not sweep.measured(row)


def fingerprint(case: Case) -> str | None:
    """What a case flies, as a short SHA-256: its scenario's fields that differ from the defaults (the text's
    comments and layout aside), its overrides and seeds; None for a case loaded without its scenario. A golden
    records it (``scenario``), so that a check can tell a golden recorded for another scenario from a regression.
    The vehicle's files and a controller's code are not in it: a change to them is what the suite is there to
    judge."""
    if case.base is None:
        return None
    import hashlib
    import json

    what = {"scenario": case.base.model_dump(mode="json", exclude_defaults=True), "set": case.config,
            "seeds": list(case.seeds), "kind": case.kind}  # fmt: skip
    return hashlib.sha256(json.dumps(what, sort_keys=True, allow_nan=True).encode()).hexdigest()[:16]


def measure(case: Case, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """What a case's golden holds, from its rows (and the case's :func:`fingerprint`, ``scenario``)."""
    mark = {} if (print_ := fingerprint(case)) is None else {"scenario": print_}
    if case.kind != "distribution":
        (row,) = rows
        return {**{k: row.get(k) for k in GOLDEN_FIELDS}, **mark}
    n, k = len(rows), sum(failed(r) for r in rows)
    import numpy as np

    q = float(np.quantile([clearance(r) for r in rows], case.quantile, method="inverted_cdf"))
    return {"runs": n, "failed": k, "failure_rate_upper": sweep.upper_bound(k, n, case.confidence),
            "clearance_quantile": q, **mark}  # fmt: skip


def stale(measured: dict[str, Any], golden: dict[str, Any] | None) -> str | None:
    """Why ``golden`` was recorded for another case than the one flown (its ``scenario`` fingerprint differs), or
    None (the same, or a golden recorded before fingerprints were)."""
    then, now = (golden or {}).get("scenario"), measured.get("scenario")
    if then is None or now is None or then == now:
        return None
    return ("stale golden: recorded for another scenario (its fields, overrides or seeds changed since); "
            "re-record it with --record if the change is meant")  # fmt: skip


def judge(case: Case, rows: list[dict[str, Any]], golden: dict[str, Any] | None) -> Result:
    """A case's rows against its rules and golden (the module docstring's rules)."""
    failures: list[str] = []
    invalid = [r for r in rows if Verdict.of(r) is Verdict.INVALID]
    if invalid:
        return Result(case, {}, golden, [f"could not fly: {invalid[0].get('reason')}"], rows, error=True)
    measured = measure(case, rows)
    if case.kind != "distribution" and (why := stale(measured, golden)):  # (a distribution's is not compared)
        failures.append(why)
    if case.kind == "distribution":
        n, k, upper = measured["runs"], measured["failed"], measured["failure_rate_upper"]
        pct = f"{case.confidence:.0%}"
        if upper > case.max_failure_rate:
            failures.append(f"{k} of {n} runs failed: failure rate {pct} upper bound {upper:.3f} > "
                            f"max_failure_rate {case.max_failure_rate:g}")  # fmt: skip
        q = measured["clearance_quantile"]
        if not q > case.min_quantile_clearance:
            failures.append(f"clearance q{_pct(case.quantile)} {_m(q)} <= min_quantile_clearance "
                            f"{case.min_quantile_clearance:g} m")  # fmt: skip
        return Result(case, measured, golden, failures, rows)
    (row,) = rows
    if sweep.lost(row):
        return Result(case, measured, golden, [f"aborted: {row.get('reason')}"], rows, error=True)
    contacts = int(_float(row.get("contacts")) or 0) if sweep.measured(row) else 0
    if contacts:
        failures.append(f"{contacts} contact steps (golden {golden.get('contacts') if golden else 'none'})")
    geometric = _float(row.get("min_geometric_clearance"))
    if not geometric > case.min_clearance:
        failures.append(f"min_geometric_clearance {_m(geometric)} <= min_clearance {case.min_clearance:g} m")
    expected = case.outcome or (golden or {}).get("outcome")
    if expected is None:
        failures.append("no golden: record it with vtol-mj check SUITE --record (pytest: --vtol-record)")
    elif row.get("outcome") != expected:
        why = f" ({row['reason']})" if row.get("reason") else ""
        failures.append(f"outcome {row.get('outcome')}{why}, expected {expected}")
    if case.kind == "golden" and golden is not None:
        for metric in METRICS:
            got, want = _float(row.get(metric)), _float(golden.get(metric))
            if not abs(got - want) <= case.tolerance:
                failures.append(f"{metric} {_m(got)}, golden {_m(want)}: off by {abs(got - want):.4f} > tolerance "
                                f"{case.tolerance:g}")  # fmt: skip
    return Result(case, measured, golden, failures, rows)


def _pct(q: float) -> str:
    return f"{100 * q:02.0f}" if float(100 * q).is_integer() else f"{100 * q:g}"


def describe(case: Case, measured: dict[str, Any], golden: dict[str, Any] | None) -> str:
    """What a passing case measured, beside its golden."""
    if case.kind == "distribution":
        return (f"{measured['runs']} runs, {measured['failed']} failed (rate {case.confidence:.0%} upper "
                f"{measured['failure_rate_upper']:.3f} <= {case.max_failure_rate:g}), clearance "
                f"q{_pct(case.quantile)} {_m(measured['clearance_quantile'])} > "
                f"{case.min_quantile_clearance:g} m")  # fmt: skip
    g = golden or {}
    parts = [f"{measured['outcome']}, {measured['contacts']} contacts"]
    for metric, label in zip(METRICS, ("centre", "geometric")):
        parts.append(f"{label} {_m(measured[metric])} (golden {_m(g.get(metric))})")
    if case.kind == "sample-path":
        parts.append("a sample path: safety only")
    return ", ".join(parts)


# -- goldens -----------------------------------------------------------------------------------------


def load_goldens(path: Path) -> dict[str, dict[str, Any]]:
    """The goldens file (``{}`` if there is none); :class:`ScenarioError` if it is not one."""
    import json

    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ScenarioError(f"{path}: not a goldens file ({getattr(err, 'strerror', None) or err})") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise ScenarioError(f"{path}: not a goldens file (expected {{case: {{field: value}}}})")
    return data


def refusal(case: Case, rows: list[dict[str, Any]]) -> str | None:
    """Why a case's runs are not recorded as its golden without ``--record-failures``: a run that could not fly,
    or (a one-run case) one that collided, aborted, had a controller error or any contact."""
    for r in rows:
        if Verdict.of(r) is Verdict.INVALID:
            return f"could not fly: {r.get('reason')}"
        if case.kind != "distribution" and failed(r):
            contacts = _float(r.get("contacts"))
            what = r["outcome"] if Verdict.of(r) in FAILED else f"{int(contacts)} contact steps"
            return f"the run {what}" + (f" ({r['reason']})" if r.get("reason") else "")
    return None


def merged(old: dict[str, dict[str, Any]], new: dict[str, dict[str, Any]], order: list[str],
           drop: Iterable[str] = ()) -> dict[str, dict[str, Any]]:  # fmt: skip
    """The goldens to write: ``old`` updated with ``new``, in the suite's ``order`` (others after, as they were),
    without the names in ``drop``."""
    both = {**old, **new}
    names = [n for n in order if n in both] + [n for n in both if n not in order]
    dropped = set(drop)
    return {n: both[n] for n in names if n not in dropped}


def write_goldens(path: Path, goldens: dict[str, dict[str, Any]]) -> None:
    """The goldens file, atomically, under an exclusive lock on its folder (pytest workers may record at once)."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        write_json(path, goldens)
    finally:
        os.close(fd)


def record_one(path: Path, name: str, golden: dict[str, Any], order: list[str]) -> dict[str, Any] | None:
    """Record one case's golden into the file at ``path`` (read, updated and written under the lock); the old one."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        old = load_goldens(path)
        write_json(path, merged(old, {name: golden}, order))
    finally:
        os.close(fd)
    return old.get(name)


def side_by_side(case: Case, old: dict[str, Any] | None, new: dict[str, Any]) -> list[str]:
    """``old`` and ``new`` goldens of a case, one line per field: ``case field old new change``."""
    lines = []
    for key, value in new.items():
        o = (old or {}).get(key)
        if isinstance(value, float) or isinstance(o, float):
            change = "" if o is None or value is None else f"{_float(value) - _float(o):+.4f}"
            ov = "-" if o is None else f"{_float(o):.4f}"
            nv = "-" if value is None else f"{_float(value):.4f}"
        else:
            ov, nv = ("-" if o is None else str(o)), str(value)
            change = "" if o is None or o == value else "changed"
        lines.append(f"  {case.name:28s} {key:24s} {ov:>10s} {nv:>10s} {change:>9s}".rstrip())
    return lines


def report(suite: Suite, results: list[Result]) -> dict[str, Any]:
    """What ``check.json`` and ``--json`` hold."""
    return {"suite": str(suite.path), "goldens": str(suite.goldens), "passed": all(r.passed for r in results),
            "cases": [r.as_dict() for r in results]}  # fmt: skip


# -- adding a case -----------------------------------------------------------------------------------


def add_case_text(suite_path: Path, scenario: Path, name: str, kind: str, note: str) -> str:
    """The suite file's text with a ``[[case]]`` for ``scenario`` appended (the user's text, comments included,
    kept as it was); validated as a suite before it is returned."""
    import json

    text = suite_path.read_text(encoding="utf-8-sig")
    rel = os.path.relpath(scenario.resolve(), suite_path.resolve().parent)
    block = (f"\n# {note}\n[[case]]\nname = {json.dumps(name)}\nscenario = {json.dumps(rel)}\n"
             + (f"kind = {json.dumps(kind)}\n" if kind != "golden" else ""))  # fmt: skip
    new = text + ("" if text.endswith("\n") or not text else "\n") + block
    parse_suite(new, str(suite_path))
    return new


def write_text(path: Path, text: str) -> None:
    """``text`` into ``path`` atomically (a temporary beside it renamed over it), the file's mode kept."""
    import tempfile

    mode = path.stat().st_mode & 0o777 if path.exists() else 0o644
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def kind_for(sc: Scenario) -> str:
    """The kind of a case added from a scenario: a sample path if its loop is noisy (noise or gusts), else golden."""
    noisy = bool(sc.noise.variances().any()) or sc.disturbance.gust_amplitude > 0
    return "sample-path" if noisy else "golden"


def plain_name(text: str) -> str:
    """A case name made of ``text`` (a file's stem): other characters than letters, digits, ``-_.`` as ``-``."""
    return re.sub(r"[^A-Za-z0-9_.-]", "-", text)[:100] or "case"


# -- a check, start to end ---------------------------------------------------------------------------


@dataclass
class CaseReport:
    """What ``vtol-mj check`` says of one case: ``status`` (``passed``, ``failure``, ``error``; with ``--record``:
    ``recorded`` or ``refused``), its line, and (recording) the old and new goldens side by side."""

    result: Result
    status: str
    line: str
    table: list[str] = field(default_factory=list)


@dataclass
class CheckRun:
    outcomes: list[CaseReport]
    complete: bool
    total: int
    goldens_written: Path | None = None
    dropped: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.complete and all(o.status in ("passed", "recorded") for o in self.outcomes)


def run(
    suite: Suite,
    cases: list[Case],
    *,
    logs: Path,
    workers: int,
    dask: str | None = None,
    record: bool = False,
    record_failures: bool = False,
    keep_logs: bool = False,
    stop: Callable[[], bool] = lambda: False,
    on_outcome: Callable[[CaseReport], None] = lambda o: None,
    progress: Callable[[], None] = lambda: None,
) -> CheckRun:
    """Fly ``cases`` (each run's log under ``logs/CASE/``), judge each against the goldens (or, ``record``, record
    them: :func:`refusal`), keep the logs of the cases that did not hold (all with ``keep_logs``), and with
    ``record`` write the goldens file: the selected cases' new goldens merged into the old ones, those of cases no
    longer in the suite dropped when the whole suite was recorded. ``on_outcome`` as each case finishes."""
    import shutil

    old = load_goldens(suite.goldens)
    width = max((len(c.name) for c in cases), default=0)
    outcomes: list[CaseReport] = []
    new: dict[str, dict[str, Any]] = {}
    for case in cases:
        shutil.rmtree(logs / case.name, ignore_errors=True)  # a previous check's, in this check's own folder

    def finished(case: Case, rows: list[dict[str, Any]]) -> None:
        result = judge(case, rows, old.get(case.name))
        result.logs = logs_of(case, rows, logs)
        if record:
            why = refusal(case, rows)
            name = case.name.ljust(width)
            if why and not record_failures:
                log = f"; log: {result.logs[0]}" if result.logs else ""
                o = CaseReport(result, "refused", f"NOT RECORDED {name}  {why}: --record-failures records it{log}")
            else:
                new[case.name] = result.measured
                table = side_by_side(case, old.get(case.name), result.measured)
                o = CaseReport(result, "recorded", f"RECORDED {case.name}", table)
        else:
            status = "passed" if result.passed else ("error" if result.error else "failure")
            o = CaseReport(result, status, result.line(width))
        if o.status in ("passed", "recorded") and not keep_logs:
            shutil.rmtree(logs / case.name, ignore_errors=True)
            result.logs = []
        outcomes.append(o)
        on_outcome(o)

    _, complete = fly(cases, logs=logs, workers=workers, dask=dask, stop=stop, on_case=finished, on_run=progress)
    order = {c.name: i for i, c in enumerate(cases)}
    outcomes.sort(key=lambda o: order[o.result.case.name])
    out = CheckRun(outcomes, complete, len(cases))
    if record and new:
        whole = complete and [c.name for c in cases] == [c.name for c in suite.cases]
        names = [c.name for c in suite.cases]
        out.dropped = [n for n in old if n not in names] if whole else []
        write_goldens(suite.goldens, merged(old, new, names, out.dropped))
        out.goldens_written = suite.goldens
    if logs.is_dir() and not any(logs.iterdir()):
        logs.rmdir()
    return out
