"""The report's runs: every variant on every backend in parallel processes, each a typed :class:`Run`, and the
noise claim's campaign."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ...control.options import Method
from ...sim.metrics import Summary
from .. import campaign, executor
from .variant import METHODS, NOISE_VARIANCE, Variant, variants

#: Distance from the straight start-goal line that counts as "deviating" [m].
DEVIATION = 0.1
#: The noise claim's campaign starts at this seed (its seeds are not the figure's).
CAMPAIGN_FIRST_SEED = 1000


@dataclass(frozen=True)
class Run:
    """One variant flown on one backend: its summary, what the claims measure of its path (the first time
    it is :data:`DEVIATION` off the start-goal line, its largest distance from it, the RMS position error
    over the last 5 s), and the decimated series the figures draw (time, position, centre clearance)."""

    variant: Variant
    solver: Method
    summary: Summary
    deviation_onset_s: float | None
    max_deviation: float | None
    rms_error_last_5s: float | None
    t: list[float]
    p: list[list[float]]
    clearance: list[float]

    def entry(self) -> dict[str, Any]:
        """The run's entry in ``report.json``."""
        s = self.summary
        return {
            "name": f"{self.variant.name}-{self.solver}",
            "variant": self.variant.name,
            "figures": list(self.variant.figures),
            "safety": s.safety,
            "solver": s.solver,
            "horizon": s.horizon,
            "gamma": s.gamma,
            "noise_variance": s.noise_variance,
            "seed": s.seed,
            "terminal_horizon": s.terminal_horizon,
            "outcome": s.outcome.value,
            "min_center_clearance": s.min_center_clearance,
            "min_geometric_clearance": s.min_geometric_clearance,
            "contacts": s.contacts,
            "deviation_onset_s": self.deviation_onset_s,
            "max_deviation": self.max_deviation,
            "time_to_goal": s.time_to_goal,
            "final_position_error": s.final_position_error,
            "rms_error_last_5s": self.rms_error_last_5s,
            "solve_time_ms": asdict(s.solve_time_ms),
            "step_time_ms": asdict(s.step_time_ms),
            "slack_steps": s.slack_steps,
            "failed_solves": s.failed_solves,
            "terminal_cbf_failures": s.terminal_cbf_failures,
            "max_prediction_error": s.max_prediction_error,
            "max_thrust": s.max_thrust,
            "max_torque": s.max_torque,
            "saturated_steps": s.saturated_steps,
        }


def by_variant(runs: list[Run]) -> dict[Variant, dict[Method, Run]]:
    """The runs by variant (in run order), then by backend."""
    by: dict[Variant, dict[Method, Run]] = {}
    for r in runs:
        by.setdefault(r.variant, {})[r.solver] = r
    return by


def _line_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points ``p`` (m, 3) from the segment a-b."""
    ab = b - a
    s = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


def fly(scenario, variant: Variant, solver: Method) -> Run:
    """Worker: one variant on one backend."""
    from ...sim.runner import run
    from ...sim.scenario import with_overrides

    result = run(with_overrides(scenario, solver=solver.value, **variant.overrides))
    sc, tr = result.scenario, result.trace
    start, goal = np.array(sc.start.position), np.array(sc.goal.position)
    off = _line_distance(tr.position, start, goal)
    onset = np.flatnonzero(off > DEVIATION)
    late = tr.t_physics >= max(0.0, tr.t_physics[-1] - 5.0) if len(tr.t_physics) else np.zeros(0, bool)
    decimate = slice(None, None, max(1, sc.substeps // 5))
    p = tr.position[decimate]
    clearance = np.linalg.norm(p[:, None] - sc.spheres.centers, axis=2) - sc.spheres.radii
    return Run(
        variant,
        solver,
        result.summary,
        deviation_onset_s=float(tr.t_physics[onset[0]]) if len(onset) else None,
        max_deviation=float(off.max()) if len(off) else None,
        rms_error_last_5s=float(np.sqrt(np.mean(np.sum((tr.position[late] - goal) ** 2, axis=1))))
        if late.any()
        else None,
        t=tr.t_physics[decimate].tolist(),
        p=p.tolist(),
        clearance=clearance.min(axis=1).tolist() if sc.spheres.count else [],
    )


def run_set(scenario, *, solvers: tuple[Method, ...] = METHODS, workers: int | None = None,
            progress: Callable[[], Any] | None = None) -> list[Run]:  # fmt: skip
    """Every variant on every backend, ``workers`` processes at a time (default: all cores)."""
    jobs = [(scenario, v, solver) for v in variants() for solver in solvers]
    runs: list[Run | None] = [None] * len(jobs)

    def keep(i: int, run: Run) -> None:
        runs[i] = run
        if progress is not None:
            progress()

    executor.execute(fly, jobs, workers=workers or os.cpu_count() or 1, on_result=keep)
    return [r for r in runs if r is not None]


def run_campaign(scenario, seeds: int, *, workers: int | None = None,
                 progress: Callable[[], Any] | None = None) -> tuple[dict[str, Any], list[dict[str, Any]]]:  # fmt: skip
    """The noise claim's campaign: the base scenario at :data:`NOISE_VARIANCE` on the fast path, seeds
    ``CAMPAIGN_FIRST_SEED`` onwards (disjoint from the figure's noise seeds); its summary and rows."""
    from ...sim.scenario import with_overrides

    base = with_overrides(scenario, solver=Method.RTI.value, noise_var=NOISE_VARIANCE)
    seed_range = range(CAMPAIGN_FIRST_SEED, CAMPAIGN_FIRST_SEED + seeds)
    rows, wall = campaign.run(base, seed_range, workers=workers or os.cpu_count() or 1,
                              on_row=(lambda _: progress()) if progress else None)  # fmt: skip
    summary = campaign.summarize(rows, wall)
    summary.update({"solver": Method.RTI.value, "noise_variance": NOISE_VARIANCE})
    return summary, rows
