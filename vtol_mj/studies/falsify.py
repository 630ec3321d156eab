"""Falsification (``vtol-mj falsify``): an optimizer drives a scenario's fields toward negative robustness.

The scenario's ``[falsify]`` table (or a ``--space FILE`` with the same keys) names the requirement, ``spec``,
a signal temporal logic formula over a run's signals (:mod:`vtol_mj.studies.spec`), and the search space,
``[falsify.space]`` (:mod:`vtol_mj.studies.space`). The optimizer (:mod:`vtol_mj.studies.optimizers`) is asked
for a batch of points; each point is validated as a scenario (one that cannot fly is a row ``invalid``, never a
robustness), the valid ones fly in parallel on the sweep's executor (:func:`vtol_mj.studies.executor.execute`:
a process pool or Dask), each worker computing its run's robustness, and the batch's values are told back in
index order. Every simulation is a row of the journal ``runs.jsonl`` (the sweep's :class:`~vtol_mj.studies.
sweep.Journal`), appended and flushed as it finishes; ``--resume`` replays the journal's values into the
optimizer, which asks the same points again, and flies only the points the journal lacks.

Outputs in the folder (owned and locked: :data:`vtol_mj.io.outdir.FALSIFY`): ``falsify.json`` (what the
falsification is: spec, space, optimizer, seed, batch, the inputs' hashes), ``runs.jsonl`` and ``runs.csv``,
``best.toml`` (the worst point as a standalone scenario file), ``counterexamples/`` (every point of negative
robustness as a scenario file, smallest robustness first), ``convergence.png``, ``result.json``.
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..io.channels import write_json
from ..io.outdir import FALSIFY, Folder
from ..sim.scenario import Scenario, ScenarioError, load_scenario, scenario_path
from . import executor, optimizers, sweep
from .space import Space, parse_space, scenario_at
from .spec import Spec, parse_spec, signals
from .sweep import Verdict
from .sweep_run import claimed

#: Points asked (and flown in parallel) at a time unless ``--batch`` says otherwise: fixed, so that the points
#: do not depend on the number of workers.
DEFAULT_BATCH = 8
#: The keys of a ``[falsify]`` table (or of a ``--space`` file).
KEYS = ("spec", "space")
#: Summary fields kept in a row besides the robustness.
ROW_FIELDS = ("min_geometric_clearance", "min_center_clearance", "contacts", "final_position_error",
              "time_to_goal", "max_slack", "fallbacks", "reason")  # fmt: skip
#: A counterexample's file name: its rank (smallest robustness first) and its point's index.
COUNTEREXAMPLE = re.compile(r"\d{4}-p\d+\.toml")


class FalsifyRefused(Exception):
    """A falsification refused before any run: its input or its folder (one line, naming the option)."""


@dataclass(frozen=True)
class Problem:
    """What a falsification searches: the base scenario, the space, the requirement."""

    base: Scenario
    space: Space
    spec: Spec
    scenario_file: str


def load_problem(scenario: str | Path, space_file: str | Path | None = None) -> Problem:
    """The scenario and its ``[falsify]`` table (or ``space_file``'s keys), checked (:class:`ScenarioError`)."""
    base = load_scenario(scenario)
    where = "falsify"
    table = base.falsify
    if space_file is not None:
        path = Path(space_file)
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8-sig"))
        except (OSError, UnicodeDecodeError) as err:
            raise ScenarioError(f"--space: {path}: cannot read: {getattr(err, 'strerror', None) or err}") from None
        except tomllib.TOMLDecodeError as err:
            raise ScenarioError(f"--space: {path}: invalid TOML: {err}") from None
        table = table.get("falsify", table)
        where = f"{path}"
    if not table:
        raise ScenarioError(f"{scenario}: falsify: no [falsify] table (spec and space) and no --space FILE")
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: expected a table with spec and space")
    for key in table:
        if key not in KEYS:
            raise ScenarioError(f"{where}.{key}: unknown key (allowed: {', '.join(KEYS)})")
    if "spec" not in table:
        raise ScenarioError(f"{where}.spec: required field is missing")
    if "space" not in table:
        raise ScenarioError(f"{where}.space: required field is missing")
    spec = parse_spec(table["spec"], f"{where}.spec")
    space = parse_space(table["space"], base, f"{where}.space")
    return Problem(base, space, spec, scenario_path(scenario).name)


def identity(problem: Problem, optimizer: str, seed: int, batch: int) -> dict[str, Any]:
    """What a falsification is, as ``falsify.json`` records it and ``--resume`` compares it (the budget aside:
    a resume may extend it)."""
    inputs = sweep.identity(problem.base, [{}], {}, range(0, 1), problem.scenario_file)["inputs"]
    return {
        "version": __version__,
        "spec": problem.spec.text,
        "space": problem.space.describe(),
        "optimizer": optimizer,
        "seed": seed,
        "batch": batch,
        "inputs": inputs,
    }


def difference(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """The first thing in which falsification ``new`` differs from ``old``, in words; None if the same."""
    for key in ("spec", "space", "optimizer", "seed", "batch"):
        if old.get(key) != new[key]:
            return f"a different falsification (the {key} differs)"
    return sweep.difference({**old, "seeds": [0, 1], "grid": {}}, {**new, "seeds": [0, 1], "grid": {}})


# -- one point in a worker -----------------------------------------------------------------------


@dataclass(frozen=True)
class Evaluation:
    """What a worker sends back for a point: the robustness and a few summary fields, or why it could not fly."""

    robustness: float | None
    outcome: str
    fields: dict[str, Any]


def evaluate(base_data: dict[str, Any], source_text: str, source_dir: str, values: dict[str, Any],
             spec_text: str) -> Evaluation:  # fmt: skip
    """Fly one point (plain data: picklable for any executor) and measure its robustness."""
    from ..sim.plant import Plant
    from ..sim.runner import run
    from ..sim.scenario import from_dict
    from ..sim.trace import Recorder

    class _Scene(Recorder):
        scene: Any = None

        def begin(self, info: dict[str, Any]) -> None:
            self.scene = info["scene"]

    base = from_dict(base_data, origin="falsify", source_text=source_text, source_dir=source_dir)
    try:
        sc = scenario_at(base, values)
        grab = _Scene()
        result = run(sc, recorder=grab)
    except ScenarioError as err:
        return Evaluation(None, Verdict.INVALID.value, {"reason": str(err)})
    spec = parse_spec(spec_text)
    times, sig = signals(Plant(grab.scene), result.trace, np.array(sc.goal.position))
    rho = spec.robustness(times, sig, sc.physics.timestep)
    summary = result.summary.as_dict()
    return Evaluation(rho, summary["outcome"], {k: summary[k] for k in ROW_FIELDS})


def robustness_of(sc: Scenario, spec: Spec) -> Evaluation:
    """Fly ``sc`` in this process: its robustness under ``spec`` and the row fields, as a worker measures them."""
    return evaluate(sc.model_dump(mode="python"), sc.source_text, sc.source_dir, {}, spec.text)


# -- the search ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FalsifyResult:
    """What a falsification wrote: its folder, every row (in index order), whether the budget was spent, and why the
    executor could not run (``error``) if so."""

    out: Path
    rows: list[dict[str, Any]]
    budget: int
    complete: bool
    error: str | None = None

    @property
    def valid(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("robustness") is not None]

    @property
    def best(self) -> dict[str, Any] | None:
        return min(self.valid, key=lambda r: (r["robustness"], r["index"]), default=None)

    @property
    def first_falsified(self) -> int | None:
        """Simulations to the first falsification (1-based: the index of the first negative row, plus one)."""
        hits = [r["index"] for r in self.valid if r["robustness"] < 0]
        return min(hits) + 1 if hits else None

    def line(self) -> str:
        best, first = self.best, self.first_falsified
        invalid = sum(r["outcome"] == Verdict.INVALID.value for r in self.rows)
        lost = sum(r.get("robustness") is None and r["outcome"] != Verdict.INVALID.value for r in self.rows)
        what = f"falsified after {first} simulations" if first else "not falsified"
        worst = f"best robustness {best['robustness']:.6g} (point {best['index']})" if best else "no valid point"
        extra = f", {invalid} invalid" + (f", {lost} lost" if lost else "")
        return f"{what}; {worst}; {len(self.rows)} of {self.budget} simulations{extra}"


def run_falsify(
    problem: Problem,
    *,
    budget: int,
    optimizer: str,
    seed: int,
    batch: int,
    out: Path,
    resume: bool,
    workers: int,
    dask: str | None,
    stop: Callable[[], bool],
    progress: Callable[[int, int, float | None], None],
    until_falsified: bool = False,
) -> FalsifyResult:
    """The falsification into ``out``: :class:`FalsifyRefused` (the folder left as it was) if the folder cannot
    be claimed or holds another falsification. ``progress(done, budget, best)`` after each row.
    ``until_falsified``: end after the batch that falsified (the measurement's runs: simulations to the first
    falsification)."""
    definition = identity(problem, optimizer, seed, batch)
    folder = Folder(out, FALSIFY, replace=True, scenario_dir=problem.base.source_dir)
    with claimed(folder, "falsify.json", definition, resume, what="falsification", difference=difference,
                 refused=FalsifyRefused) as out:  # fmt: skip
        return _search(problem, out, budget=budget, optimizer=optimizer, seed=seed, batch=batch, workers=workers,
                       dask=dask, stop=stop, progress=progress, until_falsified=until_falsified)  # fmt: skip


def _row(index: int, batch: int, optimizer: str, u: np.ndarray, values: dict[str, Any], ev: Evaluation | None,
         reason: str | None = None) -> dict[str, Any]:  # fmt: skip
    row: dict[str, Any] = {"task": f"p{index}", "index": index, "batch": batch, "optimizer": optimizer,
                           "unit": [float(x) for x in u], **{f"point.{k}": v for k, v in values.items()}}  # fmt: skip
    if ev is None:  # its worker died
        return {**row, "robustness": None, "outcome": Verdict.ABORTED.value, "reason": reason}
    return {**row, "robustness": ev.robustness, "outcome": ev.outcome, **ev.fields}


def journaled(row: dict[str, Any]) -> dict[str, Any]:
    """A row as the journal holds it: a robustness of +-inf (``always (clearance > 0)`` with no obstacle in reach of
    the signal) as the text ``"inf"`` / ``"-inf"``, which strict JSON would turn into null, a lost run's mark."""
    rho = row.get("robustness")
    return {**row, "robustness": repr(rho)} if isinstance(rho, float) and math.isinf(rho) else row


def unjournaled(row: dict[str, Any]) -> dict[str, Any]:
    """A journal's row back as :func:`journaled` wrote it: ``"inf"`` / ``"-inf"`` as the float."""
    rho = row.get("robustness")
    return {**row, "robustness": float(rho)} if rho in ("inf", "-inf") else row


def _search(problem: Problem, out: Path, *, budget: int, optimizer: str, seed: int, batch: int, workers: int,
            dask: str | None, stop: Callable[[], bool], progress: Callable[[int, int, float | None], None],
            until_falsified: bool = False) -> FalsifyResult:  # fmt: skip
    base, space = problem.base, problem.space
    journal_path = out / "runs.jsonl"
    rows: dict[int, dict[str, Any]] = {}
    for r in sweep.Journal.read(journal_path):
        if isinstance(r.get("index"), int) and r["index"] < budget:
            rows.setdefault(r["index"], unjournaled(r))
    opt = optimizers.make(optimizer, len(space.dims), seed, batch)
    base_data = base.model_dump(mode="python")

    def best() -> float | None:
        vals = [r["robustness"] for r in rows.values() if r.get("robustness") is not None]
        return min(vals) if vals else None

    progress(len(rows), budget, best())
    journal = sweep.Journal(journal_path)

    def keep(row: dict[str, Any]) -> None:
        journal.append(journaled(row))
        rows[row["index"]] = row
        progress(len(rows), budget, best())

    complete, error = True, None
    cluster = None
    try:
        if dask == "local":  # one cluster for every batch (the executor would start one per call)
            from dask.distributed import LocalCluster

            with executor._quiet("distributed"):
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                       dashboard_address=None)  # fmt: skip
            dask = cluster.scheduler_address
        start = 0
        while start < budget:
            n = min(batch, budget - start)
            b = start // batch
            points = opt.ask(n)
            for j, u in enumerate(points):
                old = rows.get(start + j)
                if old is not None and old.get("unit") != [float(x) for x in u]:
                    raise FalsifyRefused(f"--resume: {out}: point {start + j} of the journal is not the one the "
                                         f"optimizer asks now (a different library version?)")  # fmt: skip
            todo: list[tuple[int, np.ndarray, dict[str, Any]]] = []
            for j, u in enumerate(points):
                i = start + j
                if i in rows:
                    continue
                values = space.values(u)
                try:
                    scenario_at(base, values)
                except ScenarioError as err:
                    keep(
                        _row(i, b, optimizer, u, values, Evaluation(None, Verdict.INVALID.value, {"reason": str(err)}))
                    )
                    continue
                todo.append((i, u, values))
            args = [(base_data, base.source_text, base.source_dir, values, problem.spec.text) for _, _, values in todo]

            def done(k: int, ev: Evaluation, todo=todo, b=b) -> None:
                i, u, values = todo[k]
                keep(_row(i, b, optimizer, u, values, ev))

            def died(k: int, reason: str, todo=todo, b=b) -> None:
                i, u, values = todo[k]
                keep(_row(i, b, optimizer, u, values, None, reason))

            if todo and stop():
                complete = False
                break
            try:
                ran = executor.execute(evaluate, args, workers=workers, dask=dask, on_result=done, on_lost=died,
                                       stop=stop)  # fmt: skip
            except OSError as err:
                complete, error = False, f"--dask: cannot reach {dask}: {err}"
                break
            progress(len(rows), budget, best())
            if not ran or any(start + j not in rows for j in range(n)):
                complete = False
                break
            opt.tell([rows[start + j].get("robustness") for j in range(n)])
            start += n
            if until_falsified and (lowest := best()) is not None and lowest < 0:
                break
    finally:
        journal.close()
        if cluster is not None:
            with executor._quiet("distributed"):
                cluster.close()
    ordered = [rows[i] for i in sorted(rows)]
    result = FalsifyResult(out, ordered, budget, complete, error)
    write_outputs(problem, result)
    return result


# -- the outputs ---------------------------------------------------------------------------------


def write_outputs(problem: Problem, result: FalsifyResult) -> None:
    """``runs.csv``, ``best.toml``, ``counterexamples/``, ``convergence.png`` and ``result.json``."""
    out, rows = result.out, result.rows
    sweep.write_table(out / "runs.csv", [{k: (json.dumps(v) if isinstance(v, list) else v) for k, v in r.items()}
                                         for r in rows])  # fmt: skip
    best = result.best
    if best is not None:
        _write_atomic(out / "best.toml", scenario_toml(problem, best))
    folder = out / "counterexamples"
    hits = sorted((r for r in result.valid if r["robustness"] < 0), key=lambda r: (r["robustness"], r["index"]))
    if hits or folder.exists():
        folder.mkdir(exist_ok=True)
        for old in folder.iterdir():  # only the files an earlier writing put there
            if COUNTEREXAMPLE.fullmatch(old.name) and old.is_file():
                old.unlink()
        for rank, r in enumerate(hits, 1):
            _write_atomic(folder / f"{rank:04d}-p{r['index']}.toml", scenario_toml(problem, r))
    plot_convergence({result.rows[0]["optimizer"] if rows else "": curve(rows)}, out / "convergence.png",
                     f"{problem.base.name}: {problem.spec.text}")  # fmt: skip
    write_json(out / "result.json", {
        "falsified": result.first_falsified is not None,
        "simulations": len(rows),
        "budget": result.budget,
        "first_falsification": result.first_falsified,
        "best_robustness": None if best is None else best["robustness"],
        "best_index": None if best is None else best["index"],
        "counterexamples": len(hits),
        "invalid": sum(r["outcome"] == Verdict.INVALID.value for r in rows),
        "complete": result.complete,
    })  # fmt: skip


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.chmod(tmp, 0o644)
    tmp.replace(path)


def point_values(row: dict[str, Any]) -> dict[str, Any]:
    """The scenario fields a row's point set (its ``point.FIELD`` columns)."""
    return {k.removeprefix("point."): v for k, v in row.items() if k.startswith("point.")}


def scenario_toml(problem: Problem, row: dict[str, Any]) -> str:
    """A row's point as a standalone scenario file: every field of the base scenario with the point applied (a
    vehicle MJCF and a controller module's folder named by their absolute paths), so that ``vtol-mj run FILE``
    flies the same run wherever the file is."""
    base = problem.base
    sc = scenario_at(base, point_values(row))
    data = sc.model_dump(mode="python")
    vehicle = data.get("vehicle", {})
    if vehicle.get("mjcf") is not None and not os.path.isabs(vehicle["mjcf"]):
        vehicle["mjcf"] = os.path.normpath(os.path.join(base.source_dir, vehicle["mjcf"]))
    if ":" in sc.controller.solver and sc.controller_dir:  # a user's "module:Class", looked for in its folder
        data["controller"]["module_dir"] = os.path.abspath(sc.controller_dir)
    point = ", ".join(f"{k} = {_toml_value(v)}" for k, v in point_values(row).items())
    head = [
        f"# A point of `vtol-mj falsify {problem.scenario_file}` (point {row['index']}, optimizer {row['optimizer']}):",
        f"# {point}",
        f"# spec: {problem.spec.text}",
        f"# robustness {row['robustness']!r} (outcome {row['outcome']}); `vtol-mj run` on this file flies this run.",
        "# Keep it as a regression case: vtol-mj check SUITE --add THIS_FILE",
        "",
    ]
    return "\n".join(head) + to_toml(data)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {type(v).__name__}")


def to_toml(data: dict[str, Any]) -> str:
    """A scenario's data as TOML: top-level values, then each section, then ``[[obstacles]]`` (None: left out)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, (dict, list)) and v is not None]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items() if vv is not None]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines += ["", f"[[{k}]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in item.items() if vv is not None]
        elif isinstance(v, list):
            lines.insert(0, f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def curve(rows: list[dict[str, Any]]) -> list[tuple[int, float]]:
    """The best robustness so far after each simulation (1-based counts; invalid rows count as simulations)."""
    out, best = [], math.inf
    for r in sorted(rows, key=lambda r: r["index"]):
        if r.get("robustness") is not None:
            best = min(best, r["robustness"])
        if math.isfinite(best):
            out.append((r["index"] + 1, best))
    return out


def plot_convergence(curves: dict[str, list[tuple[int, float]]], path: Path, title: str) -> None:
    """Best robustness against simulations, one line per curve (label: optimizer and repetition), to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    colors: dict[str, str] = {}
    for label, pts in curves.items():
        if not pts:
            continue
        name = label.split(" ")[0]
        first = name not in colors
        color = colors.setdefault(name, f"C{len(colors)}")
        x, y = zip(*pts)
        ax.step(x, y, where="post", color=color, alpha=0.6, lw=1, label=(name or None) if first else None)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("simulations")
    ax.set_ylabel("best robustness so far")
    ax.set_title(title, fontsize=8)
    if any(colors):
        ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp")
    fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    tmp.replace(path)
