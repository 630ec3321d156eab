"""``vtol-mj bench``: the controllers side by side on the same scenarios, in one process.

Methods (``controller.solver``): ``rti`` (the checked fast path of MPC-CBF on the
linear-equivalent model), ``qcqp`` (the same MPC as an exact QCQP), ``nmpc`` (nonlinear MPC
with the same discrete-time CBF on the 12-state rigid body) and ``cbf-qp`` (an LQR filtered by
a high-order CBF QP; it has no horizon, so it runs once per obstacle count). Every row is a
closed-loop run of the base scenario in MuJoCo with ``N`` in :data:`HORIZONS` and the obstacle
fields of :func:`obstacle_field`; runs go one after another in this process (no parallel
runs: they would share the cores they are timed on), timed as :mod:`vtol_mj.studies.timing` says: each row
once untimed (a short warm-up), then ``repeat`` interleaved repetitions of every row; a row's timing is the
median across its repetitions with its spread. Ratios are taken within each repetition
(``speedup_vs_qcqp = qcqp median step / this median step`` at the same N and obstacle count), their median
across repetitions reported.
"""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Callable, Sequence
from dataclasses import asdict
from typing import Any, NamedTuple

import numpy as np

from ..control.options import NLP_SOLVERS, QP_SOLVERS, Method
from ..io.channels import versions
from ..sim.scenario import Scenario, from_dict, with_overrides
from . import timing

METHODS = (Method.RTI, Method.QCQP, Method.NMPC, Method.CBF_QP)
HORIZONS = (10, 20, 40)
OBSTACLE_COUNTS = (1, 4, 16)
#: The inner solvers a method may run on, the scenario's default first: the fast path's QP solver
#: (``controller.qp_solver``) and the NMPC's NLP solver (``controller.nlp_solver``). The default runs
#: in every row of its method, the others beside it at N = 20.
INNER: dict[str, tuple[str, tuple[str, ...]]] = {
    Method.RTI: ("qp_solver", QP_SOLVERS),
    Method.NMPC: ("nlp_solver", NLP_SOLVERS),
}


class Row(NamedTuple):
    """One bench run: a method (``controller.solver``), N, the obstacle count, and optionally another
    inner solver than the scenario's (:data:`INNER`)."""

    method: str
    horizon: int
    obstacles: int
    inner: str | None = None

    @property
    def label(self) -> str:
        if self.inner is None:
            return self.method
        kind = "QP" if INNER[self.method][0] == "qp_solver" else "NLP"
        return f"{self.method} ({kind} {self.inner})"


#: ``--quick``: the fast path against both baselines and each with its other inner solver at N = 20
#: with one obstacle, and the two growth ratios of the fast path.
QUICK = (Row(Method.RTI, 20, 1), Row(Method.RTI, 20, 1, "osqp"), Row(Method.QCQP, 20, 1), Row(Method.NMPC, 20, 1),
         Row(Method.NMPC, 20, 1, "ipopt"), Row(Method.CBF_QP, 20, 1), Row(Method.RTI, 40, 1),
         Row(Method.RTI, 20, 16))  # fmt: skip


def obstacle_field(base: Scenario, count: int) -> Scenario:
    """``base`` with ``count`` obstacles: its own first, plus smaller spheres beside the way.

    The extra spheres (radius 0.3 m) sit at evenly spaced fractions of the start-goal line,
    2 m off it, turning around the line from one to the next (golden angle), so that they
    constrain the plans without closing the way.
    """
    data = base.model_dump(mode="json")
    start, goal = np.array(base.start.position), np.array(base.goal.position)
    axis = (goal - start) / np.linalg.norm(goal - start)
    e1 = np.cross(axis, [0.0, 0.0, 1.0])
    e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-9 else np.array([1.0, 0.0, 0.0])
    e2 = np.cross(axis, e1)
    extra = []
    for i in range(count - 1):
        s = (i + 1) / count
        a = i * math.pi * (3.0 - math.sqrt(5.0))
        c = start + s * (goal - start) + 2.0 * (math.cos(a) * e1 + math.sin(a) * e2)
        extra.append({"center": c.round(6).tolist(), "radius": 0.3})
    data["obstacles"] = data["obstacles"][:1] + extra
    data["name"] = f"{base.name}-{count}obs"
    return from_dict(data, f"{base.name} with {count} obstacles", base.source_text, base.source_dir)


#: Methods without a horizon of their own: one row per obstacle count (at the nominal N = 20).
SINGLE_STEP = ("cbf-qp",)


def rows_to_run(quick: bool, extra: tuple[str, ...] = ()) -> list[Row]:
    """The rows in run order; ``cbf-qp`` and the ``extra`` methods (a user's controllers, by name)
    once per obstacle count (N = 20 nominal; with ``quick``, one obstacle); the fast path with the
    non-default QP solver at N = 20 beside each obstacle count."""
    if quick:
        return list(QUICK) + [Row(m, 20, 1) for m in extra]
    rows = []
    for o in OBSTACLE_COUNTS:
        for n in HORIZONS:
            rows += [Row(m, n, o) for m in METHODS if m not in SINGLE_STEP]
        rows += [Row(m, 20, o, inner) for m, (_, solvers) in INNER.items() for inner in solvers[1:]]
        rows += [Row(m, 20, o) for m in (*SINGLE_STEP, *extra)]
    return rows


def path_length(positions: np.ndarray) -> float:
    """Length of the flown path [m], from the physics-rate positions."""
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


#: A row's figures that do not depend on the machine: identical in every repetition of a deterministic run.
FIGURES = ("qp_solver", "nlp_solver", "outcome", "path_length", "min_center_clearance", "fallbacks", "slack_steps",
           "time_to_goal")  # fmt: skip
#: Simulated seconds of each row's untimed warm-up run.
WARMUP_S = 1.0
#: The row that is run a second time in each repetition with recording on (MCAP + RRD), its pair.
RECORDED = Row(Method.RTI, 20, 1)


class Job(NamedTuple):
    """One run of the bench: its repetition (:data:`~vtol_mj.studies.timing.WARMUP`: the untimed warm-up),
    its row, and whether it records."""

    repetition: int
    row: Row
    recording: bool = False


def schedule(rows: Sequence[Row], repeat: int, warmup: bool = True) -> list[Job]:
    """The bench's runs in order: the rows and the recorded run (:data:`RECORDED`), interleaved
    (:func:`~vtol_mj.studies.timing.interleaved`)."""
    items = [(row, False) for row in rows] + [(RECORDED, True)]
    return [Job(r, row, rec) for r, (row, rec) in timing.interleaved(items, repeat, warmup)]


def split(trace, wall_time: float) -> dict[str, float] | None:
    """Where a sample's time goes, as means per sample [ms] that add up to the loop's wall time per sample:
    ``qp_solves`` (``qp_time``), ``linearization_and_checks`` (the rest of ``solve_time``: the linearization,
    the predictions, the exact checks), ``dfl_law`` (``step_time - solve_time``: the DFL law, and reading the
    state), ``physics`` (``physics_time``: MuJoCo's steps), ``loop`` (the rest of the wall time: the
    clearances, the trace, the terminal-CBF check); None where the QP time was not measured at every sample
    (a method other than ``rti``)."""
    n = len(trace.step_time)
    if n == 0 or not np.all(np.isfinite(trace.qp_time)):
        return None
    qp, solve, step, physics = (1e3 * np.asarray(a) for a in (trace.qp_time, trace.solve_time, trace.step_time,
                                                               trace.physics_time))  # fmt: skip
    return {
        "qp_solves": float(qp.mean()),
        "linearization_and_checks": float((solve - qp).mean()),
        "dfl_law": float((step - solve).mean()),
        "physics": float(physics.mean()),
        "loop": float(1e3 * wall_time / n - step.mean() - physics.mean()),
    }


def measure(
    base: Scenario, row: Row, *, recording_dir: str | None = None, duration: float | None = None
) -> dict[str, Any]:
    """One run of a row (recorded to MCAP + RRD in ``recording_dir`` if given; ``duration`` overrides the
    scenario's): its :data:`FIGURES` and its ``timing``."""
    from ..io.writer import McapRecorder
    from ..sim.runner import run

    method, horizon, obstacles, inner = row
    sc = with_overrides(obstacle_field(base, obstacles), solver=method, horizon=horizon, duration=duration)
    if inner is not None:
        field = INNER[method][0]
        data = sc.model_dump(mode="python")
        data["controller"][field] = inner
        sc = from_dict(data, f"{sc.name} with {field} {inner}", sc.source_text, sc.source_dir)
    recorder = McapRecorder(recording_dir, rrd=True) if recording_dir is not None else None
    result = run(sc, recorder=recorder)
    s, tr = result.summary, result.trace
    positions = np.vstack([tr.start_pose[:3], tr.position])
    return {
        "method": row.label,
        "horizon": horizon if method in METHODS and method not in SINGLE_STEP else None,
        "obstacles": obstacles,
        "qp_solver": s.qp_solver,
        "nlp_solver": s.nlp_solver,
        "outcome": s.outcome.value,
        "path_length": path_length(positions),
        "min_center_clearance": s.min_center_clearance,
        "fallbacks": s.fallbacks,
        "slack_steps": s.slack_steps,
        "time_to_goal": s.time_to_goal,
        "timing": {
            "step_ms": asdict(s.step_time_ms),
            "solve_ms": asdict(s.solve_time_ms),
            "real_time_factor": s.real_time_factor,
            "wall_time_s": s.wall_time_s,
            "simulated_time_s": s.simulated_time_s,
            "samples": s.samples,
            "deadline_misses": s.deadline_misses,
            "time_budget_cuts": s.time_budget_cuts,
            "split_ms": split(tr, s.wall_time_s),
        },
    }


def combine(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A row from its repetitions' runs (:func:`measure`, in repetition order).

    Its :data:`FIGURES` are the first run's; ``repeatable`` says whether every run gave the same (else
    ``differs`` names those that moved). ``step_ms`` and ``solve_ms`` hold, for each statistic, its median
    across the repetitions; ``best_ms`` the best (least) median and p99 step of any repetition
    (:func:`~vtol_mj.studies.timing.best`); ``real_time_factor`` and ``split_ms`` the same; ``spread`` the
    relative spread (:func:`~vtol_mj.studies.timing.spread`) of the median step and solve, the p99 step and the
    real-time factor; ``deadline_misses`` and ``time_budget_cuts`` are totals over the repetitions; ``repetitions`` each
    run's ``timing``.
    """
    first, reps = runs[0], [r["timing"] for r in runs]
    differs = [k for k in FIGURES if any(r[k] != first[k] for r in runs[1:])]
    row = {k: v for k, v in first.items() if k != "timing"}
    row.update(repeatable=not differs, differs=differs, repetitions=reps)
    for name in ("step_ms", "solve_ms"):
        row[name] = {stat: timing.across([t[name][stat] for t in reps])[0] for stat in first["timing"][name]}
    row["real_time_factor"] = timing.across([t["real_time_factor"] for t in reps])[0]
    splits = [t["split_ms"] for t in reps]
    row["split_ms"] = (None if any(sp is None for sp in splits)
                       else {k: timing.across([sp[k] for sp in splits])[0] for k in splits[0]})  # fmt: skip
    row["best_ms"] = {stat: timing.best([t["step_ms"][stat] for t in reps]) for stat in ("median", "p99")}
    row["spread"] = {
        "step_median": timing.across([t["step_ms"]["median"] for t in reps])[1],
        "step_p99": timing.across([t["step_ms"]["p99"] for t in reps])[1],
        "solve_median": timing.across([t["solve_ms"]["median"] for t in reps])[1],
        "real_time_factor": timing.across([t["real_time_factor"] for t in reps])[1],
    }
    row["deadline_misses"] = sum(t["deadline_misses"] for t in reps)
    row["time_budget_cuts"] = sum(t["time_budget_cuts"] for t in reps)
    return row


def key(r: dict[str, Any]) -> tuple[str, int | None, int]:
    """A result row's method (its label), N (None: no horizon) and obstacle count."""
    return r["method"], r["horizon"], r["obstacles"]


def describe(r: dict[str, Any]) -> str:
    """A result row in words: ``rti N=20 obstacles=1``."""
    return f"{r['method']} N={r['horizon'] or '-'} obstacles={r['obstacles']}"


def _per_repetition(row: dict[str, Any], stat: str) -> list[float | None]:
    """A row's step-time statistic ``stat`` in each repetition."""
    return [t["step_ms"][stat] for t in row["repetitions"]]


def add_ratios(rows: list[dict[str, Any]]) -> None:
    """``ratios`` of each row against ``qcqp`` and ``nmpc`` at the same N and obstacle count, and their
    ``ratio_spread``.

    ``speedup_vs_X``: X's median step time over this row's, taken within each repetition, the median across
    repetitions (``speedup_p99_vs_X``: the same of the 99th percentiles); ``best_speedup_vs_X``,
    ``best_speedup_p99_vs_X``: the ratio of the two rows' bests (``best_ms``); ``clearance_minus_X`` [m] (no
    spread: the clearances do not depend on the machine). For ``cbf-qp`` (no horizon) the N = 20 rows are
    the reference.
    """
    index = {key(r): r for r in rows}
    for r in rows:
        ratios: dict[str, float | None] = {}
        spread: dict[str, float | None] = {}
        n = r["horizon"] if r["horizon"] is not None else 20
        for ref in (Method.QCQP, Method.NMPC):
            other = index.get((ref, n, r["obstacles"]))
            if other is None or other is r:
                continue
            for name, stat in ((f"speedup_vs_{ref}", "median"), (f"speedup_p99_vs_{ref}", "p99")):
                ratios[name], spread[name] = timing.across(
                    timing.ratios(_per_repetition(other, stat), _per_repetition(r, stat))
                )
                ratios[f"best_{name}"] = timing.ratios([other["best_ms"][stat]], [r["best_ms"][stat]])[0]
            if r["min_center_clearance"] is not None and other["min_center_clearance"] is not None:
                ratios[f"clearance_minus_{ref}"] = r["min_center_clearance"] - other["min_center_clearance"]
        r["ratios"], r["ratio_spread"] = ratios, spread


def growth(rows: list[dict[str, Any]]) -> tuple[dict[str, float | None], dict[str, float | None]]:
    """The fast path's cost growth and its spread: median step at N = 40 over N = 20, and 16 over 1 obstacle,
    taken within each repetition, the median across repetitions; ``best_...``: the same of the rows' bests."""
    index = {key(r): r for r in rows}
    rti = Method.RTI
    out: dict[str, float | None] = {}
    spread: dict[str, float | None] = {}
    for name, num in (("rti_N40_over_N20", (rti, 40, 1)), ("rti_16obs_over_1obs", (rti, 20, 16))):
        if num in index and (rti, 20, 1) in index:
            a, b = index[num], index[(rti, 20, 1)]
            out[name], spread[name] = timing.across(timing.ratios(_per_repetition(a, "median"),
                                                                  _per_repetition(b, "median")))  # fmt: skip
            out[f"best_{name}"] = timing.ratios([a["best_ms"]["median"]], [b["best_ms"]["median"]])[0]
    return out, spread


def recording(runs: Sequence[dict[str, Any]], plain: dict[str, Any] | None) -> dict[str, Any]:
    """The recorded runs of :data:`RECORDED` against its row without recording (``plain``), repetition by
    repetition: the recorded run's real-time factor and wall time, ``overhead`` (its wall time over the
    plain run's) and ``ms_per_sample`` (the wall time recording adds per sample), each the median across
    repetitions, with ``spread``, and ``repeatable`` (it flew the plain row's run)."""
    wall = [r["timing"]["wall_time_s"] for r in runs]
    rtf = [r["timing"]["real_time_factor"] for r in runs]
    out: dict[str, Any] = {
        "row": describe(runs[0]),
        "real_time_factor": timing.across(rtf)[0],
        "wall_time_s": timing.across(wall)[0],
        "simulated_time_s": runs[0]["timing"]["simulated_time_s"],
        "overhead": None,
        "ms_per_sample": None,
        "spread": {"real_time_factor": timing.across(rtf)[1], "overhead": None, "ms_per_sample": None},
        "repeatable": plain is not None and all(all(r[k] == plain[k] for k in FIGURES) for r in runs),
    }
    if plain is not None:
        plain_wall = [t["wall_time_s"] for t in plain["repetitions"]]
        per_sample = [1e3 * (w - p) / r["timing"]["samples"] for w, p, r in zip(wall, plain_wall, runs, strict=True)]
        out["overhead"], out["spread"]["overhead"] = timing.across(timing.ratios(wall, plain_wall))
        out["ms_per_sample"], out["spread"]["ms_per_sample"] = timing.across(per_sample)
    return out


def machine() -> dict[str, Any]:
    """CPU model, core count, the CPUs this process may run on (``affinity``: what the kernel gave a
    ``--pin``), Python and package versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "affinity": timing.affinity(), "python": platform.python_version(),
            "packages": versions()}  # fmt: skip


def bench(
    base: Scenario,
    *,
    quick: bool,
    recording_dir: str,
    extra: tuple[str, ...] = (),
    repeat: int | None = None,
    warmup: float = WARMUP_S,
    pinned: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every row of the bench over ``repeat`` interleaved repetitions (by default
    :data:`~vtol_mj.studies.timing.REPEAT`) after a ``warmup`` [s simulated] untimed run of each (0: none), the
    ratios, the growth figures, the recording row, the machine and its load before and after (``pinned``: the
    CPU the caller pinned the process to, for the record); ``progress(label)`` after each run."""
    repeat = timing.REPEAT[quick] if repeat is None else repeat
    rows = rows_to_run(quick, extra)
    load_before = timing.load()
    runs: dict[tuple[Row, bool], list[dict[str, Any]]] = {}
    for job in schedule(rows, repeat, warmup > 0):
        warm = job.repetition == timing.WARMUP
        out = measure(base, job.row, recording_dir=recording_dir if job.recording else None,
                      duration=min(warmup, base.duration) if warm else None)  # fmt: skip
        if not warm:
            runs.setdefault((job.row, job.recording), []).append(out)
        if progress is not None:
            what = "warm-up" if warm else f"repetition {job.repetition + 1}/{repeat}"
            progress(f"{what}: {describe(out)}{' recorded' if job.recording else ''}: {out['outcome']}")
    combined = {row: combine(runs[(row, False)]) for row in rows}
    table_rows = list(combined.values())
    add_ratios(table_rows)
    grown, grown_spread = growth(table_rows)
    return {
        "machine": {**machine(), "load_before": load_before, "load_after": timing.load()},
        "scenario": base.name,
        "quick": quick,
        "repeat": repeat,
        "warmup_s": warmup,
        "pinned": pinned,
        "rows": table_rows,
        "growth": grown,
        "growth_spread": grown_spread,
        "recording": recording(runs[(RECORDED, True)], combined.get(RECORDED)),
    }


def _pm(value: float | None, spread: float | None, digits: int = 2, unit: str = "") -> str:
    """``value`` with its relative spread, ``1.23 ±4%`` ("-": no value)."""
    if value is None:
        return "-"
    return f"{value:.{digits}f}{unit}" + ("" if spread is None else f" ±{100 * spread:.0f}%")


def table(result: dict[str, Any]) -> str:
    """The bench as Markdown (what the README shows): the rows, where the fast path's time goes, the growth,
    the recording, the machine and its load."""
    k = result["repeat"]
    head = (
        "| method | N | obstacles | step median (spread) / p95 / p99 / max [ms] | best median [ms] "
        f"| solve median [ms] | RTF | path [m] | min clearance [m] | deadline misses ({k} runs) | x qcqp (p99) [best] "
        "| x nmpc (p99) [best] | outcome |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in result["rows"]:
        st, ra, rs = r["step_ms"], r["ratios"], r["ratio_spread"]
        cc = "n/a" if r["min_center_clearance"] is None else f"{r['min_center_clearance']:.3f}"
        x = {ref: f"{_pm(ra.get(f'speedup_vs_{ref}'), rs.get(f'speedup_vs_{ref}'), 1)} "
                  f"({_pm(ra.get(f'speedup_p99_vs_{ref}'), None, 1)}) "
                  f"[{_pm(ra.get(f'best_speedup_vs_{ref}'), None, 1)}]" for ref in ("qcqp", "nmpc")}  # fmt: skip
        lines.append(
            f"| {r['method']} | {r['horizon'] if r['horizon'] is not None else '-'} | {r['obstacles']} | "
            f"{_pm(st['median'], r['spread']['step_median'])} / {_pm(st['p95'], None)} / {_pm(st['p99'], None)} / "
            f"{_pm(st['max'], None, 1)} | {_pm(r['best_ms']['median'], None, 3)} | "
            f"{_pm(r['solve_ms']['median'], None)} | "
            f"{_pm(r['real_time_factor'], None, 1)} | {r['path_length']:.2f} | {cc} | {r['deadline_misses']} | "
            f"{x['qcqp']} | {x['nmpc']} | {r['outcome']} |"
        )
    rec = result["recording"]
    lines += ["", *split_table(result["rows"], rec), ""]
    g = ", ".join(f"{name} {_pm(v, result['growth_spread'].get(name))}" for name, v in result["growth"].items())
    lines.append(f"growth: {g or 'n/a'}")
    lines.append(
        f"recording on (MCAP + RRD), {result['scenario']} {rec['row']}: real-time factor "
        f"{_pm(rec['real_time_factor'], rec['spread']['real_time_factor'], 1)} ({rec['simulated_time_s']:g} s "
        f"simulated in {rec['wall_time_s']:.2f} s), {_pm(rec['overhead'], rec['spread']['overhead'], 2, 'x')} the "
        f"loop's wall time without it ({_pm(rec['ms_per_sample'], None, 3)} ms per sample)"
    )
    moved = [f"{describe(r)} ({', '.join(r['differs'])})" for r in result["rows"] if not r["repeatable"]]
    if not rec["repeatable"]:
        moved.append(f"the recorded run ({rec['row']})")
    if moved:
        lines.append(f"repeatable: NOT: {'; '.join(moved)} differed between repetitions")
    elif k > 1:
        lines.append(f"repeatable: every row's outcome, path, clearance, fallbacks and slack steps were the same in "
                     f"all {k} repetitions (and the recorded run's as its row's)")  # fmt: skip
    else:
        lines.append("repeatable: not checked (one repetition); the recorded run flew as its row did")
    m = result["machine"]
    pin = "not pinned" if result["pinned"] is None else f"pinned to CPU {result['pinned']}"
    lines += [
        f"timing: {k} interleaved repetition(s) after a {result['warmup_s']:g} s warm-up run of each row; each figure "
        "the median across repetitions, ± its largest relative distance from any repetition; ratios taken within a "
        "repetition; [best]: the ratio of the two rows' least medians (the repeatable cost: a busy machine only "
        "slows a repetition)",
        f"machine: {m['cpu']}, {m['cores']} cores, {pin} (allowed CPUs: {_cpus(m['affinity'])}); load average "
        f"(1/5/15 min) {_load(m['load_before'])} before, {_load(m['load_after'])} after; Python {m['python']}; "
        + ", ".join(f"{name} {v}" for name, v in m["packages"].items()),
    ]
    return "\n".join(lines)


#: The split's parts as :func:`split_table` heads them.
SPLIT_HEADS = {"qp_solves": "QP solves", "linearization_and_checks": "linearization and checks",
               "dfl_law": "DFL law", "physics": "physics", "loop": "loop (clearances, trace)"}  # fmt: skip


def split_table(rows: list[dict[str, Any]], rec: dict[str, Any]) -> list[str]:
    """Where the fast path's time goes: per ``rti`` row, the mean of a sample's wall time per part [ms] and its
    share (recording: the recorded run against its row)."""
    timed = [r for r in rows if r["split_ms"] is not None]
    if not timed:
        return []
    head = ("| where a sample's time goes [ms, mean] | N | obstacles | "
            + " | ".join(SPLIT_HEADS.values()) + " | recording | total |")  # fmt: skip
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in timed:
        parts = dict(r["split_ms"])
        if describe(r) == rec["row"] and rec["ms_per_sample"] is not None:
            parts["recording"] = rec["ms_per_sample"]
        total = sum(parts.values())
        cells = [f"{parts[part]:.3f} ({100 * parts[part] / total:.0f}%)" if part in parts else "-"
                 for part in (*SPLIT_HEADS, "recording")]  # fmt: skip
        lines.append(f"| {r['method']} | {r['horizon']} | {r['obstacles']} | {' | '.join(cells)} | {total:.3f} |")
    return lines


def _cpus(cpus: list[int] | None) -> str:
    return "unknown" if cpus is None else ", ".join(map(str, cpus))


def _load(avg: list[float] | None) -> str:
    return "unknown" if avg is None else " / ".join(f"{x:.2f}" for x in avg)
