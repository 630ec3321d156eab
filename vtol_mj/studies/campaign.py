"""Monte Carlo campaigns: one configuration over many noise seeds, its safety as a rate.

A campaign runs the seeds through the sweep machinery (:func:`vtol_mj.studies.sweep.execute`: all
cores, or Dask) and reduces the rows with :func:`vtol_mj.studies.sweep.aggregate`: collisions and
aborts (a crash: the vehicle flown into the singularity), their rates with exact 95 % upper bounds
(Clopper-Pearson), the clearance distribution, and the final errors. A safety claim holds when the
failure rate's upper bound is at most :data:`FAILURE_BOUND` — not when a few seeds came out clean.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..sim.scenario import Scenario
from . import sweep
from .sweep import Verdict

#: Seeds of a full campaign, and of a ``--quick`` one.
DEFAULT_SEEDS, QUICK_SEEDS = 1000, 100
#: A configuration is called robust when its failure rate's exact 95 % upper bound is at most this.
FAILURE_BOUND = 0.01
#: A run ends "near the goal" when its final position error is at most this [m].
NEIGHBOURHOOD = 0.5


def run(base: Scenario, seeds: range, *, workers: int, config: dict[str, Any] | None = None,
        on_row: Callable[[dict[str, Any]], None] | None = None) -> tuple[list[dict[str, Any]], float]:  # fmt: skip
    """The rows of ``base`` (with the sweep ``config`` fields) over ``seeds``, and the wall time [s]."""
    config = config or {}
    rows: list[dict[str, Any]] = []

    def keep(row: dict[str, Any]) -> None:
        rows.append(row)
        if on_row is not None:
            on_row(row)

    t0 = time.perf_counter()
    sweep.execute([(config, s) for s in seeds], base, workers=workers, dask=None, log_dir=None, on_row=keep)
    rows.sort(key=lambda r: int(r["seed"]))
    return rows, time.perf_counter() - t0


def summarize(rows: list[dict[str, Any]], wall_time: float, config: dict[str, Any] | None = None) -> dict[str, Any]:
    """The campaign's figures: :func:`~vtol_mj.studies.sweep.aggregate`'s, the failed seeds, the worst run,
    the final errors and the runs per minute; ``robust`` against :data:`FAILURE_BOUND`."""
    config = config or {}
    (agg,) = sweep.aggregate(rows, [config])
    ran = [r for r in rows if sweep.measured(r)]  # not invalid, and its worker lived to report it
    final = np.array([float(r["final_position_error"]) for r in ran])
    geometric = np.array([_clearance(r) for r in ran])
    worst = ran[int(np.argmin(geometric))]
    agg.update(
        {
            "seeds": [int(rows[0]["seed"]), int(rows[-1]["seed"]) + 1],
            "collided_seeds": [int(r["seed"]) for r in ran if Verdict.of(r) is Verdict.COLLIDED or r["contacts"]],
            "aborted_seeds": [int(r["seed"]) for r in rows if Verdict.of(r) is Verdict.ABORTED],
            "worst_seed": int(worst["seed"]),
            "final_position_error.median": float(np.median(final)),
            "final_position_error.q95": float(np.quantile(final, 0.95)),
            "near_goal_rate": float(np.mean(final <= NEIGHBOURHOOD)),
            "wall_time_s": wall_time,
            "runs_per_minute": 60.0 * len(rows) / wall_time if wall_time > 0 else None,
            "failure_bound": FAILURE_BOUND,
            "robust": agg["failure_rate_upper95"] <= FAILURE_BOUND,
        }
    )
    return agg


def _clearance(row: dict[str, Any]) -> float:
    """A run's minimum geometric clearance (an aborted run without one counts as -inf: it crashed)."""
    value = row.get("min_geometric_clearance")
    return float(value) if value not in (None, "") else -np.inf


def figures(rows: list[dict[str, Any]], worst, scenario: Scenario, out: Path, label: str) -> list[Path]:
    """``campaign_clearance.png`` (the histogram of the runs' minimum geometric clearances) and
    ``campaign_worst.png`` (the worst run's path and clearance over time; ``worst`` its RunResult)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ran = [r for r in rows if Verdict.of(r) is not Verdict.INVALID]
    clearance = np.array([_clearance(r) for r in ran])
    finite = clearance[np.isfinite(clearance)]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.hist(finite, bins=60, color="tab:blue", alpha=0.8)
    ax.axvline(0.0, color="k", lw=1)
    ax.set_xlabel("minimum geometric clearance of a run [m] (MuJoCo, every physics step)")
    ax.set_ylabel("runs")
    aborted = sum(Verdict.of(r) is Verdict.ABORTED for r in ran)
    ax.set_title(f"{label}: {len(clearance)} seeds, {int(np.sum(finite < 0))} below 0, {aborted} aborted", fontsize=9)
    fig.tight_layout()
    paths = [out / "campaign_clearance.png"]
    fig.savefig(paths[0], dpi=120)
    plt.close(fig)

    tr = worst.trace
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for c, r in zip(scenario.spheres.centers, scenario.spheres.radii):
        ax1.add_patch(plt.Circle(c[:2], r, color="0.6", alpha=0.6))
    ax1.plot(tr.position[:, 0], tr.position[:, 1], lw=1, color="tab:red")
    ax1.plot(*scenario.start.position[:2], "go", label="start")
    ax1.plot(*scenario.goal.position[:2], "k*", ms=10, label="goal")
    ax1.set_aspect("equal")
    ax1.set_xlabel("x [m]")
    ax1.set_ylabel("y [m]")
    ax1.legend(fontsize=8)
    ax1.set_title(f"worst run: seed {worst.scenario.noise.seed}, {worst.summary.outcome.value}", fontsize=9)
    ax2.plot(tr.t, tr.geometric_clearance.min(axis=1))
    ax2.axhline(0.0, color="k", lw=1)
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("geometric clearance at the samples [m]")
    fig.tight_layout()
    paths.append(out / "campaign_worst.png")
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)
    return paths
