"""``vtol-mj bench``: the controllers side by side on the same scenarios, in one process.

Methods (``controller.solver``): ``rti`` (the checked fast path of MPC-CBF on the
linear-equivalent model), ``qcqp`` (the same MPC as an exact QCQP), ``nmpc`` (nonlinear MPC
with the same discrete-time CBF on the 12-state rigid body) and ``cbf-qp`` (an LQR filtered by
a high-order CBF QP; it has no horizon, so it runs once per obstacle count). Every row is one
closed-loop run of the base scenario in MuJoCo with ``N`` in :data:`HORIZONS` and the obstacle
fields of :func:`obstacle_field`; rows run one after another in this process (no parallel
runs: they would share the cores they are timed on). Ratios are taken within the one run:
``speedup_vs_qcqp = qcqp median step / this median step`` at the same N and obstacle count.
"""

from __future__ import annotations

import math
import os
import platform
from collections.abc import Callable
from dataclasses import asdict
from typing import Any, NamedTuple

import numpy as np

from ..control.options import NLP_SOLVERS, QP_SOLVERS, Method
from ..io.channels import versions
from ..sim.scenario import Scenario, from_dict, with_overrides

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


def measure(base: Scenario, row: Row) -> dict[str, Any]:
    """One bench row: a closed-loop run and its timing and safety figures."""
    from ..sim.runner import run

    method, horizon, obstacles, inner = row
    sc = with_overrides(obstacle_field(base, obstacles), solver=method, horizon=horizon)
    if inner is not None:
        field = INNER[method][0]
        data = sc.model_dump(mode="python")
        data["controller"][field] = inner
        sc = from_dict(data, f"{sc.name} with {field} {inner}", sc.source_text, sc.source_dir)
    result = run(sc)
    s, tr = result.summary, result.trace
    positions = np.vstack([tr.start_pose[:3], tr.position])
    return {
        "method": row.label,
        "qp_solver": s.qp_solver,
        "nlp_solver": s.nlp_solver,
        "horizon": horizon if method in METHODS and method not in SINGLE_STEP else None,
        "obstacles": obstacles,
        "outcome": s.outcome.value,
        "step_ms": asdict(s.step_time_ms),
        "solve_ms": asdict(s.solve_time_ms),
        "real_time_factor": s.real_time_factor,
        "path_length": path_length(positions),
        "min_center_clearance": s.min_center_clearance,
        "fallbacks": s.fallbacks,
        "deadline_misses": s.deadline_misses,
        "slack_steps": s.slack_steps,
        "time_to_goal": s.time_to_goal,
    }


def add_ratios(rows: list[dict[str, Any]]) -> None:
    """``ratios`` of each row against ``qcqp`` and ``nmpc`` at the same N and obstacle count.

    ``speedup_vs_X``: X's median step time over this row's (``speedup_p99_vs_X``: the same of the
    99th percentiles); ``clearance_minus_X`` [m]. For ``cbf-qp`` (no horizon) the N = 20 rows are
    the reference.
    """
    index = {(r["method"], r["horizon"], r["obstacles"]): r for r in rows}
    for r in rows:
        ratios = {}
        n = r["horizon"] if r["horizon"] is not None else 20
        for ref in (Method.QCQP, Method.NMPC):
            other = index.get((ref, n, r["obstacles"]))
            if other is None or other is r:
                continue
            ratios[f"speedup_vs_{ref}"] = other["step_ms"]["median"] / r["step_ms"]["median"]
            ratios[f"speedup_p99_vs_{ref}"] = other["step_ms"]["p99"] / r["step_ms"]["p99"]
            if r["min_center_clearance"] is not None and other["min_center_clearance"] is not None:
                ratios[f"clearance_minus_{ref}"] = r["min_center_clearance"] - other["min_center_clearance"]
        r["ratios"] = ratios


def growth(rows: list[dict[str, Any]]) -> dict[str, float]:
    """The fast path's cost growth: median step at N = 40 over N = 20, and 16 over 1 obstacle."""
    index = {(r["method"], r["horizon"], r["obstacles"]): r["step_ms"]["median"] for r in rows}
    out = {}
    rti = Method.RTI
    if (rti, 40, 1) in index and (rti, 20, 1) in index:
        out["rti_N40_over_N20"] = index[(rti, 40, 1)] / index[(rti, 20, 1)]
    if (rti, 20, 16) in index and (rti, 20, 1) in index:
        out["rti_16obs_over_1obs"] = index[(rti, 20, 16)] / index[(rti, 20, 1)]
    return out


def recording_row(base: Scenario, out_dir: str) -> dict[str, Any]:
    """The base scenario on the fast path with MCAP + RRD recording on (the CLI's default)."""
    from ..io.writer import McapRecorder
    from ..sim.runner import run

    sc = with_overrides(base, solver=Method.RTI.value)
    recorder = McapRecorder(out_dir, rrd=True)
    s = run(sc, recorder=recorder).summary
    return {
        "real_time_factor": s.real_time_factor,
        "wall_time_s": s.wall_time_s,
        "simulated_time_s": s.simulated_time_s,
    }


def machine() -> dict[str, Any]:
    """CPU model, core count, Python and package versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "packages": versions()}


def bench(
    base: Scenario,
    *,
    quick: bool,
    recording_dir: str,
    extra: tuple[str, ...] = (),
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every row of the bench, the ratios, the growth figures, the recording row and the machine;
    ``progress(label)`` after each run."""
    rows = []
    for row in rows_to_run(quick, extra):
        rows.append(measure(base, row))
        if progress is not None:
            progress(f"{row.label} N={row.horizon} obstacles={row.obstacles}: {rows[-1]['outcome']}")
    add_ratios(rows)
    recording = recording_row(base, recording_dir)
    if progress is not None:
        progress("rti with recording")
    return {
        "machine": machine(),
        "scenario": base.name,
        "quick": quick,
        "rows": rows,
        "growth": growth(rows),
        "recording": recording,
    }


def table(result: dict[str, Any]) -> str:
    """The bench as a Markdown table (what the README shows)."""
    head = (
        "| method | N | obstacles | step median / p95 / p99 / max [ms] | solve median [ms] | RTF | path [m] "
        "| min clearance [m] | deadline misses | x qcqp (p99) | x nmpc (p99) | outcome |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in result["rows"]:
        st, ra = r["step_ms"], r["ratios"]
        cc = "n/a" if r["min_center_clearance"] is None else f"{r['min_center_clearance']:.3f}"
        lines.append(
            f"| {r['method']} | {r['horizon'] if r['horizon'] is not None else '-'} | {r['obstacles']} | "
            f"{st['median']:.2f} / {st['p95']:.2f} / {st['p99']:.2f} / {st['max']:.1f} | "
            f"{r['solve_ms']['median']:.2f} | "
            f"{r['real_time_factor']:.1f} | {r['path_length']:.2f} | {cc} | {r['deadline_misses']} | "
            f"{_ratio(ra, 'speedup_vs_qcqp')} ({_ratio(ra, 'speedup_p99_vs_qcqp')}) | "
            f"{_ratio(ra, 'speedup_vs_nmpc')} ({_ratio(ra, 'speedup_p99_vs_nmpc')}) | {r['outcome']} |"
        )
    m = result["machine"]
    g = ", ".join(f"{k} {v:.2f}" for k, v in result["growth"].items())
    rec = result["recording"]
    lines += [
        "",
        f"growth: {g or 'n/a'}",
        f"recording on (MCAP + RRD), {result['scenario']} on rti: real-time factor {rec['real_time_factor']:.1f} "
        f"({rec['simulated_time_s']:.0f} s simulated in {rec['wall_time_s']:.2f} s)",
        f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}; "
        + ", ".join(f"{k} {v}" for k, v in m["packages"].items()),
    ]
    return "\n".join(lines)


def _ratio(ratios: dict[str, float], key: str) -> str:
    return f"{ratios[key]:.1f}" if key in ratios else "-"
