"""``REPORT.md``: the report in words and tables."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .runs import DEVIATION, by_variant

if TYPE_CHECKING:
    from . import Report


def text(report: Report, inflation: float) -> str:
    """``REPORT.md``: the claims per backend (and where physics disagrees), the noise campaign, whether the
    backends agree, and a table of the runs (``inflation``: what the
    obstacles are grown by [m], the vehicle's bounding radius plus the noise margin)."""
    solvers = report.solvers
    lines = [
        f"# MPC-CBF-DFL in MuJoCo: the paper's Fig. 1 claims, checked ({report.scenario})",
        "",
        "Each run flies the base scenario in MuJoCo (RK4, 2 ms) with the DFL law at the physics rate; "
        f"the obstacles it constrains are grown by {inflation:.2f} m (the vehicle's bounding radius, plus "
        "controller.noise_margin times the position noise's sigma). "
        "Clearances are measured at every physics step against the real radius. "
        f"Deviation onset: first time the vehicle is {DEVIATION} m from the straight start-goal line.",
        "",
    ]
    for solver in solvers:
        lines += [f"## Claims ({solver})", "", "| claim | reproduced | evidence |", "| --- | --- | --- |"]
        for claim in report.claims[solver]:
            lines.append(f"| {claim.claim} | {'yes' if claim.reproduced else '**no**'} | {claim.evidence} |")
        lines.append("")
        misses = [claim for claim in report.claims[solver] if not claim.reproduced]
        if misses:
            lines += [f"Where physics disagrees ({solver}):", ""]
            lines += [f"- *{claim.claim}*: {claim.why_not}" for claim in misses]
            lines.append("")
    c = report.noise_campaign
    if c:
        lines += [
            f"## Noise campaign ({c['solver']}, variance {c['noise_variance']})",
            "",
            "| seeds | collided | aborted | failure rate (95 % upper) | geometric clearance min / 1 % / 5 % / "
            "median [m] | final error median / 95 % [m] | near goal (<= 0.5 m) | runs/min |",
            "|" + " --- |" * 8,
            f"| {c['seeds'][0]}:{c['seeds'][1]} | {c['collided']} | {c['aborted']} | {c['failure_rate']:.4f} "
            f"({c['failure_rate_upper95']:.4f}) | {c['min_geometric_clearance.min']:.3f} / "
            f"{c['min_geometric_clearance.q01']:.3f} / {c['min_geometric_clearance.q05']:.3f} / "
            f"{c['min_geometric_clearance.median']:.3f} | {c['final_position_error.median']:.3f} / "
            f"{c['final_position_error.q95']:.3f} | {c['near_goal_rate']:.3f} | {c['runs_per_minute']:.0f} |",
            "",
            f"Robust means: the failure rate's exact (Clopper-Pearson) 95 % upper bound is at most "
            f"{c['failure_bound']}. Worst run: seed {c['worst_seed']} (campaign_worst.png).",
            "",
        ]
    agree = report.agreement
    if agree:
        worst = sorted(agree.gaps.items(), key=lambda kv: -kv[1])[:5]
        lines += [
            "## Backends agree",
            "",
            f"Largest gap between the minimum centre clearances of {solvers[0]} and {solvers[1]} over all "
            f"runs: {agree.max_gap:.4f} m (tolerance {agree.tolerance} m): "
            f"{'within' if agree.ok else '**outside**'} tolerance. Over the noise-free runs without "
            f"contact whose constraints needed slack at no more than 20 samples "
            f"({', '.join(v.name for v in agree.regular)}): {agree.max_gap_regular:.4f} m, "
            f"{'within' if agree.ok_regular else '**outside**'} tolerance.",
            "",
            "Largest gaps: " + ", ".join(f"{v.name} {g:.3f} m" for v, g in worst) + ".",
            "",
        ]
        if not agree.ok:
            lines += [
                "Why the others differ: with feedback noise a run is a chaotic sample path — the two "
                "backends' plans differ at solver tolerance, the trajectories then meet the same noise "
                "sequence at different states, and the clearances are different draws of one "
                "distribution (compare their spread across seeds in the table). Where the constraints "
                "cannot be met (slack at tens of samples, or contact) both backends relax them the same "
                "way (hard first, then slack under slack_penalty/2 |s|^2), but the fast path relaxes "
                "its linearized rows and the exact QCQP the exact ones, and after a contact MuJoCo's contact forces "
                "amplify any difference.",
                "",
            ]
    header = ["variant"] + [f"{s} {k}" for s in solvers for k in ("clearance [m]", "onset [s]", "solve median [ms]")]
    lines += ["## Runs", "", "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for v, r in by_variant(report.runs).items():
        cells = [v.name]
        for s in solvers:
            run = r.get(s)
            if run is None:
                cells += ["-"] * 3
                continue
            onset = "-" if run.deviation_onset_s is None else f"{run.deviation_onset_s:.2f}"
            cells += [f"{run.summary.min_center_clearance:.3f}", onset, f"{run.summary.solve_time_ms.median:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Figures: fig1a.png (N, gamma pairs), fig1b.png (CBF vs ED), fig1c.png (noise), "
        "fig1d.png (x, y errors), fig1e.png (distance to the obstacle); campaign_clearance.png (the noise "
        "campaign's clearance histogram), campaign_worst.png (its worst run).",
        "",
    ]
    return "\n".join(lines)
