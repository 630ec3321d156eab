"""``vtol-mj report``: the paper's Fig. 1 (a)-(e) reproduced in MuJoCo, with its claims checked.

Runs a set of variants of one base scenario (default ``scenarios/paper.toml``) on both MPC
backends, in parallel processes, and writes ``fig1a.png`` .. ``fig1e.png``, ``report.json`` (one
entry per run) and ``REPORT.md`` (each claim of the paper, the numbers, and whether physics
reproduced it).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io.channels import strict_json
from . import campaign, executor

#: Distance from the straight start-goal line that counts as "deviating" [m].
DEVIATION = 0.1
#: Largest allowed gap between the backends' minimum centre clearances [m].
BACKEND_TOLERANCE = 0.02
SOLVERS = ("osqp", "ipopt")
NOISE_VARIANCE = 0.05
#: Seeds of the noisy runs in the figures (c), (d).
NOISE_SEEDS = (0, 1, 2)
#: The noise claim's campaign starts at this seed (its seeds are not the figure's).
CAMPAIGN_FIRST_SEED = 1000


@dataclass(frozen=True)
class Variant:
    """One run of the report: a name, the figure(s) it belongs to, and scenario overrides."""

    name: str
    figures: tuple[str, ...]
    overrides: dict[str, Any] = field(default_factory=dict)


def variants() -> list[Variant]:
    """The Fig. 1 set: (N, gamma) pairs, CBF vs ED, noise, errors, distances, and Theorem 1."""
    out = []
    for N in (10, 20):
        for gamma in (0.05, 0.1, 0.3):
            out.append(
                Variant(
                    f"cbf-N{N}-g{gamma}",
                    ("a", "b", "d", "e") if (N, gamma) == (20, 0.1) else ("a",),
                    {"safety": "cbf", "horizon": N, "gamma": gamma},
                )
            )
        out.append(Variant(f"ed-N{N}", ("b", "e") if N == 20 else ("b",), {"safety": "ed", "horizon": N}))
    for seed in NOISE_SEEDS:
        out.append(
            Variant(
                f"cbf-N20-g0.1-noise-s{seed}",
                ("c", "d"),
                {"safety": "cbf", "horizon": 20, "gamma": 0.1, "noise_var": NOISE_VARIANCE, "seed": seed},
            )
        )
    out.append(
        Variant(
            "cbf-N20-g0.1-terminal10",
            ("theorem",),
            {"safety": "cbf", "horizon": 20, "gamma": 0.1, "terminal_horizon": 10},
        )
    )
    return out


def _line_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points ``p`` (m, 3) from the segment a-b."""
    ab = b - a
    s = np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


def _run_one(args: tuple) -> dict[str, Any]:
    """Worker: one run; returns the report entry and the series the figures need."""
    from ..sim.runner import run
    from ..sim.scenario import with_overrides

    scenario, variant, solver = args
    result = run(with_overrides(scenario, solver=solver, **variant.overrides))
    sc = result.scenario
    s, tr = result.summary, result.trace
    start, goal = np.array(sc.start.position), np.array(sc.goal.position)
    off = _line_distance(tr.position, start, goal)
    onset = np.flatnonzero(off > DEVIATION)
    late = tr.t_physics >= max(0.0, tr.t_physics[-1] - 5.0) if len(tr.t_physics) else np.zeros(0, bool)
    entry = {
        "name": f"{variant.name}-{solver}",
        "variant": variant.name,
        "figures": list(variant.figures),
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
        "deviation_onset_s": float(tr.t_physics[onset[0]]) if len(onset) else None,
        "max_deviation": float(off.max()) if len(off) else None,
        "time_to_goal": s.time_to_goal,
        "final_position_error": s.final_position_error,
        "rms_error_last_5s": float(np.sqrt(np.mean(np.sum((tr.position[late] - goal) ** 2, axis=1))))
        if late.any()
        else None,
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
    decimate = slice(None, None, max(1, sc.substeps // 5))
    series = {
        "t": tr.t_physics[decimate].tolist(),
        "p": tr.position[decimate].tolist(),
        "clearance": (np.linalg.norm(tr.position[decimate][:, None] - sc.spheres.centers, axis=2) - sc.spheres.radii)
        .min(axis=1)
        .tolist()
        if sc.spheres.count
        else [],
    }
    return {"entry": entry, "series": series}


def run_set(scenario, *, solvers=SOLVERS, workers: int | None = None, progress=None) -> list[dict[str, Any]]:
    """Run every variant on every solver, ``workers`` processes at a time (default: all cores)."""
    jobs = [((scenario, v, solver),) for v in variants() for solver in solvers]
    results: list[dict[str, Any] | None] = [None] * len(jobs)

    def keep(i: int, result: dict[str, Any]) -> None:
        results[i] = result
        if progress is not None:
            progress()

    executor.execute(_run_one, jobs, workers=workers or os.cpu_count() or 1, on_result=keep)
    return results  # type: ignore[return-value]


# -- figures ------------------------------------------------------------------------------------
def _obstacles(ax, scenario, inflation: float | None) -> None:
    import matplotlib.patches as mpatches

    for c, r in zip(scenario.spheres.centers, scenario.spheres.radii):
        ax.add_patch(mpatches.Circle(c[:2], r, color="tab:red", alpha=0.35, lw=0, label="obstacle"))
        if inflation:
            ax.add_patch(
                mpatches.Circle(
                    c[:2], r + inflation, fill=False, ls=":", color="tab:red", label="obstacle + vehicle radius"
                )
            )


def _xy_axes(ax, scenario, inflation):
    _obstacles(ax, scenario, inflation)
    ax.plot(*scenario.start.position[:2], "o", color="tab:blue", ms=6, label="start")
    ax.plot(*scenario.goal.position[:2], "*", color="tab:green", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)


def _time_axes(ax, ylabel: str, title: str) -> None:
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=8)


def _dedup_legend(ax, **kw):
    handles, labels = ax.get_legend_handles_labels()
    seen = {}
    for h, l in zip(handles, labels):
        seen.setdefault(l, h)
    ax.legend(seen.values(), seen.keys(), **kw)


def figures(results: list[dict[str, Any]], scenario, inflation: float, out: Path, solver: str = "osqp") -> list[Path]:
    """Write fig1a.png .. fig1e.png (matplotlib, Agg) from the runs of one solver."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {r["entry"]["variant"]: r for r in results if r["entry"]["solver"] == solver}
    paths = []

    def save(fig, name):
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=130)
        plt.close(fig)
        paths.append(path)

    # (a) (N, gamma) pairs
    fig, ax = plt.subplots(figsize=(6.5, 6))
    _xy_axes(ax, scenario, inflation)
    styles = {10: "--", 20: "-"}
    colors = {0.05: "tab:purple", 0.1: "tab:blue", 0.3: "tab:orange"}
    for r in by.values():
        e = r["entry"]
        if "a" in e["figures"]:
            p = np.array(r["series"]["p"])
            ax.plot(
                p[:, 0],
                p[:, 1],
                styles[e["horizon"]],
                color=colors[e["gamma"]],
                label=f"N = {e['horizon']}, gamma = {e['gamma']} (clearance {e['min_center_clearance']:.2f} m)",
            )
    ax.set_title("(a) MPC-CBF-DFL for (N, gamma) pairs")
    _dedup_legend(ax, fontsize=7, loc="lower right")
    save(fig, "fig1a.png")

    # (b) CBF vs ED at the same N
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    for ax, N in zip(axes, (10, 20)):
        _xy_axes(ax, scenario, inflation)
        for name, color in ((f"cbf-N{N}-g0.1", "tab:blue"), (f"ed-N{N}", "tab:gray")):
            e, p = by[name]["entry"], np.array(by[name]["series"]["p"])
            onset = e["deviation_onset_s"]
            ax.plot(
                p[:, 0],
                p[:, 1],
                color=color,
                label=f"MPC-{e['safety'].upper()} (deviates at {onset:.2f} s)"
                if onset is not None
                else f"MPC-{e['safety'].upper()}",
            )
        ax.set_title(f"(b) MPC-CBF vs MPC-ED, N = {N}")
        _dedup_legend(ax, fontsize=7, loc="lower right")
    save(fig, "fig1b.png")

    # (c) noise
    fig, ax = plt.subplots(figsize=(6.5, 6))
    _xy_axes(ax, scenario, inflation)
    p = np.array(by["cbf-N20-g0.1"]["series"]["p"])
    ax.plot(p[:, 0], p[:, 1], color="k", lw=2, label="noise-free")
    for seed in NOISE_SEEDS:
        p = np.array(by[f"cbf-N20-g0.1-noise-s{seed}"]["series"]["p"])
        ax.plot(p[:, 0], p[:, 1], lw=0.8, alpha=0.8, label=f"noise variance {NOISE_VARIANCE}, seed {seed}")
    ax.set_title("(c) MPC-CBF-DFL with Gaussian feedback noise")
    _dedup_legend(ax, fontsize=7, loc="lower right")
    save(fig, "fig1c.png")

    # (d) x and y errors over time
    fig, ax = plt.subplots(figsize=(8, 4.5))
    goal = np.array(scenario.goal.position)
    for name, color, label in (
        ("cbf-N20-g0.1", "k", "noise-free"),
        (f"cbf-N20-g0.1-noise-s{NOISE_SEEDS[0]}", "tab:orange", f"noise {NOISE_VARIANCE}"),
    ):
        t, p = np.array(by[name]["series"]["t"]), np.array(by[name]["series"]["p"])
        ax.plot(t, p[:, 0] - goal[0], "--", color=color, label=f"x error, {label}")
        ax.plot(t, p[:, 1] - goal[1], "-", color=color, label=f"y error, {label}")
    _time_axes(ax, "error [m]", "(d) position errors (dashed: x, solid: y)")
    save(fig, "fig1d.png")

    # (e) distance to the obstacle over time
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name, color in (("cbf-N20-g0.1", "tab:blue"), ("ed-N20", "tab:gray")):
        r = by[name]
        ax.plot(
            r["series"]["t"],
            r["series"]["clearance"],
            color=color,
            label=f"MPC-{r['entry']['safety'].upper()}, N = 20 (min {r['entry']['min_center_clearance']:.3f} m)",
        )
    ax.axhline(0.0, color="tab:red", lw=1, label="obstacle surface")
    ax.axhline(inflation, color="tab:red", lw=1, ls=":", label="vehicle bounding radius")
    _time_axes(ax, "centre clearance |p - c| - r [m]", "(e) distance to the obstacle, MPC-CBF vs MPC-ED")
    save(fig, "fig1e.png")
    return paths


# -- claims -------------------------------------------------------------------------------------
def _robustness_claim(c: dict[str, Any]) -> tuple[str, bool, str, str]:
    """The noise claim from a Monte Carlo campaign (:mod:`vtol_mj.studies.campaign`): reproduced when the
    failure rate's (collision or abort) exact 95 % upper bound is at most the campaign's bound."""
    quick = " (a --quick campaign: fewer seeds than a claim needs)" if c["runs"] < campaign.DEFAULT_SEEDS else ""
    evidence = (
        f"{c['runs']} seeds {c['seeds'][0]}:{c['seeds'][1]}{quick}: {c['collided']} collided, {c['aborted']} aborted; "
        f"failure rate {c['failure_rate']:.4f} (95 % upper {c['failure_rate_upper95']:.4f}, bound "
        f"{c['failure_bound']}); geometric clearance min / 1 % / 5 % / median "
        f"{c['min_geometric_clearance.min']:.3f} / {c['min_geometric_clearance.q01']:.3f} / "
        f"{c['min_geometric_clearance.q05']:.3f} / {c['min_geometric_clearance.median']:.3f} m"
    )
    why = (
        ""
        if c["robust"]
        else f"collided seeds {c['collided_seeds'][:20]}, aborted seeds {c['aborted_seeds'][:20]}: the failure rate's "
        f"upper bound {c['failure_rate_upper95']:.4f} exceeds {c['failure_bound']} (campaign_clearance.png, "
        f"campaign_worst.png: seed {c['worst_seed']})"
    )
    return (f"Robust to Gaussian feedback noise of variance {c['noise_variance']}", bool(c["robust"]), evidence, why)


def _claims(
    entries: list[dict[str, Any]], solver: str, noise: dict[str, Any] | None = None
) -> list[tuple[str, bool, str, str]]:
    """(claim, reproduced, evidence, why not) for each claim of the paper, on one solver's runs; the noise
    claim from the ``noise`` campaign's summary when it ran on this solver."""
    by = {e["variant"]: e for e in entries if e["solver"] == solver}
    out = []

    def cc(name):
        return by[name]["min_center_clearance"]

    def onset(name):
        v = by[name]["deviation_onset_s"]
        return math.inf if v is None else v

    def fate(name):
        e = by[name]
        return f"{name}: {e['outcome']}, slack at {e['slack_steps']} samples, {e['contacts']} contact steps"

    for N in (10, 20):
        names = [f"cbf-N{N}-g{g}" for g in (0.05, 0.1, 0.3)]
        margins, onsets = [cc(n) for n in names], [onset(n) for n in names]
        margin_ok = all(a >= b - 1e-9 for a, b in zip(margins, margins[1:]))
        onset_ok = all(a <= b + 1e-9 for a, b in zip(onsets, onsets[1:]))
        why = ""
        if not (margin_ok and onset_ok):
            why = (
                "the margin "
                + ("does" if margin_ok else "does not")
                + " grow as gamma shrinks, the onset "
                + ("does" if onset_ok else "does not")
                + " come earlier. "
                + (
                    "At N = 10 the horizon (0.5 s) is shorter than the time the snap- and acceleration-bounded "
                    "position chain needs to turn away, so the linearized constraints become infeasible and the "
                    "slack, not gamma, shapes the path (" + "; ".join(fate(n) for n in names) + ")."
                    if N == 10
                    else "; ".join(fate(n) for n in names)
                )
            )
        out.append(
            (
                f"Smaller gamma gives earlier avoidance and a larger margin (N = {N})",
                margin_ok and onset_ok,
                "gamma 0.05 / 0.1 / 0.3: clearance "
                + " / ".join(f"{m:.3f} m" for m in margins)
                + "; deviation onset "
                + " / ".join(f"{o:.2f} s" for o in onsets),
                why,
            )
        )
    short, long_ = cc("cbf-N10-g0.05"), cc("cbf-N20-g0.3")
    ok = short >= long_ and by["cbf-N10-g0.05"]["contacts"] == 0
    out.append(
        (
            "Smaller gamma allows a shorter horizon",
            ok,
            f"N = 10 with gamma = 0.05 keeps {short:.3f} m ({by['cbf-N10-g0.05']['outcome']}); N = 20 with "
            f"gamma = 0.3 keeps {long_:.3f} m; N = 10 with gamma = 0.3: {by['cbf-N10-g0.3']['outcome']}",
            "" if ok else fate("cbf-N10-g0.05"),
        )
    )
    for N in (10, 20):
        c, e = f"cbf-N{N}-g0.1", f"ed-N{N}"
        ok = onset(c) < onset(e) and cc(c) > cc(e)
        why = (
            ""
            if ok
            else (
                f"CBF keeps the larger margin ({cc(c):.3f} vs {cc(e):.3f} m) but leaves the straight line later "
                f"({onset(c):.2f} vs {onset(e):.2f} s). Its constraints needed slack at {by[c]['slack_steps']} "
                "samples: the 0.5 s horizon cannot hold the avoidance manoeuvre of the snap-driven position chain, "
                "so the early, "
                f"gradual deviation the paper describes does not form; {fate(e)}"
                if cc(c) > cc(e)
                else "; ".join(fate(n) for n in (c, e))
            )
        )
        out.append(
            (
                f"MPC-CBF deviates earlier than MPC-ED at the same N (N = {N})",
                ok,
                f"onset CBF {onset(c):.2f} s vs ED {onset(e):.2f} s; clearance CBF {cc(c):.3f} m vs ED "
                f"{cc(e):.3f} m; ED outcome {by[e]['outcome']}",
                why,
            )
        )
    noisy = [by[f"cbf-N20-g0.1-noise-s{s}"] for s in NOISE_SEEDS]
    if noise is not None and noise["solver"] == solver:
        out.append(_robustness_claim(noise))
    free = by["cbf-N20-g0.1"]
    ok = free["final_position_error"] < 0.05 and free["time_to_goal"] is not None
    out.append(
        (
            "Asymptotic convergence (noise-free)",
            ok,
            f"final error {free['final_position_error']:.1e} m; within 0.05 m of the goal from "
            f"{free['time_to_goal']:.2f} s on"
            if ok
            else f"final error {free['final_position_error']:.3f} m",
            "" if ok else fate("cbf-N20-g0.1"),
        )
    )
    sigma = math.sqrt(NOISE_VARIANCE)
    rms = [e["rms_error_last_5s"] for e in noisy]
    ok = all(v is not None and v <= 10 * sigma for v in rms)
    out.append(
        (
            "With noise, convergence to a neighbourhood of the goal (RMS error over the last 5 s "
            f"within 10 noise standard deviations, {10 * sigma:.2f} m)",
            ok,
            "RMS error over the last 5 s: "
            + ", ".join(f"{v:.3f} m" for v in rms)
            + f" (noise standard deviation {sigma:.3f} per state)",
            "" if ok else "; ".join(fate(f"cbf-N20-g0.1-noise-s{s}") for s in NOISE_SEEDS),
        )
    )
    t = by["cbf-N20-g0.1-terminal10"]
    ok = t["failed_solves"] == 0 and t["slack_steps"] == 0
    out.append(
        (
            "Recursive feasibility (Theorem 1, terminal constraints over N_c = 10)",
            ok,
            f"samples needing slack: {t['slack_steps']} (without terminal constraints: "
            f"{free['slack_steps']}); failed solves {t['failed_solves']}; terminal CBF condition failed at "
            f"{t['terminal_cbf_failures']} samples",
            ""
            if ok
            else "Theorem 1 assumes the terminal set is safe-invariant (H((A_d + B_d K) z) >= "
            "(1 - gamma) H(z) on Z_f), but neither the paper's problem nor this one constrains the terminal "
            f"state to it: the condition failed at {t['terminal_cbf_failures']} terminal states. And the "
            "first-order expansion of the concave term -(1 - gamma) H(p_k) is not conservative, so a plan "
            "can violate the exact constraint slightly and the next linearized problem can be infeasible.",
        )
    )
    return out


def _backend_rows(entries):
    by = {}
    for e in entries:
        by.setdefault(e["variant"], {})[e["solver"]] = e
    return by


def run_campaign(scenario, seeds: int, *, workers: int | None = None, progress=None) -> tuple[dict[str, Any], list]:
    """The noise claim's campaign: the base scenario at :data:`NOISE_VARIANCE` on the fast path, seeds
    ``CAMPAIGN_FIRST_SEED`` onwards (disjoint from the figure's :data:`NOISE_SEEDS`); its summary and rows."""
    from ..sim.scenario import with_overrides

    base = with_overrides(scenario, solver="osqp", noise_var=NOISE_VARIANCE)
    seed_range = range(CAMPAIGN_FIRST_SEED, CAMPAIGN_FIRST_SEED + seeds)
    rows, wall = campaign.run(base, seed_range, workers=workers or os.cpu_count() or 1,
                              on_row=(lambda _: progress()) if progress else None)  # fmt: skip
    summary = campaign.summarize(rows, wall)
    summary.update({"solver": "osqp", "noise_variance": NOISE_VARIANCE})
    return summary, rows


def write(results: list[dict[str, Any]], scenario, inflation: float, out: Path, solvers=SOLVERS,
          noise_campaign: tuple[dict[str, Any], list] | None = None) -> dict[str, Any]:  # fmt: skip
    """Figures, report.json and REPORT.md from the runs (and the noise campaign's summary and rows)."""
    from ..sim.runner import run
    from ..sim.scenario import with_overrides

    out.mkdir(parents=True, exist_ok=True)
    entries = [r["entry"] for r in results]
    figures(results, scenario, inflation, out, solver=solvers[0])
    summary = None
    if noise_campaign is not None:
        summary, rows = noise_campaign
        worst = run(with_overrides(scenario, solver=summary["solver"], noise_var=NOISE_VARIANCE,
                                   seed=summary["worst_seed"]))  # fmt: skip
        campaign.figures(rows, worst, scenario, out, f"noise variance {NOISE_VARIANCE}, fast path")
    claims = {solver: _claims(entries, solver, summary) for solver in solvers}
    rows = _backend_rows(entries)
    agree = None
    if len(solvers) > 1:
        both = {v: r for v, r in rows.items() if all(s in r for s in solvers)}
        gaps = {
            v: abs(r[solvers[0]]["min_center_clearance"] - r[solvers[1]]["min_center_clearance"])
            for v, r in both.items()
        }
        # Runs whose constraints stayed (nearly) satisfiable: noise-free, no collision on either backend.
        regular = [
            v
            for v, r in both.items()
            if all(r[s]["noise_variance"] == 0 and r[s]["contacts"] == 0 for s in solvers)
            and all(r[s]["slack_steps"] <= 20 for s in solvers)
        ]
        agree = {
            "tolerance": BACKEND_TOLERANCE,
            "max_gap": max(gaps.values()),
            "gaps": gaps,
            "ok": all(g <= BACKEND_TOLERANCE for g in gaps.values()),
            "regular": regular,
            "max_gap_regular": max((gaps[v] for v in regular), default=0.0),
            "ok_regular": all(gaps[v] <= BACKEND_TOLERANCE for v in regular),
        }
    report = {
        "scenario": scenario.name,
        "solvers": list(solvers),
        "entries": entries,
        "claims": {
            s: [{"claim": c, "reproduced": ok, "evidence": ev, "why_not": why} for c, ok, ev, why in cl]
            for s, cl in claims.items()
        },
        "backends_agree": agree,
        "noise_campaign": summary,
    }
    (out / "report.json").write_text(strict_json(report, indent=2) + "\n")
    (out / "REPORT.md").write_text(_markdown(report, rows, solvers, inflation))
    return report


def _markdown(report, rows, solvers, inflation) -> str:
    lines = [
        f"# MPC-CBF-DFL in MuJoCo: the paper's Fig. 1 claims, checked ({report['scenario']})",
        "",
        "Each run flies the base scenario in MuJoCo (RK4, 2 ms) with the DFL law at the physics rate; "
        f"obstacles are constrained with the vehicle's bounding radius ({inflation:.2f} m) added. "
        "Clearances are measured at every physics step against the real radius. "
        f"Deviation onset: first time the vehicle is {DEVIATION} m from the straight start-goal line.",
        "",
    ]
    for solver in solvers:
        lines += [f"## Claims ({solver})", "", "| claim | reproduced | evidence |", "| --- | --- | --- |"]
        for c in report["claims"][solver]:
            lines.append(f"| {c['claim']} | {'yes' if c['reproduced'] else '**no**'} | {c['evidence']} |")
        lines.append("")
        misses = [c for c in report["claims"][solver] if not c["reproduced"]]
        if misses:
            lines += [f"Where physics disagrees ({solver}):", ""]
            lines += [f"- *{c['claim']}*: {c['why_not']}" for c in misses]
            lines.append("")
    c = report["noise_campaign"]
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
    agree = report["backends_agree"]
    if agree:
        worst = sorted(agree["gaps"].items(), key=lambda kv: -kv[1])[:5]
        lines += [
            "## Backends agree",
            "",
            f"Largest gap between the minimum centre clearances of {solvers[0]} and {solvers[1]} over all "
            f"runs: {agree['max_gap']:.4f} m (tolerance {agree['tolerance']} m): "
            f"{'within' if agree['ok'] else '**outside**'} tolerance. Over the noise-free runs without "
            f"contact whose constraints needed slack at no more than 20 samples "
            f"({', '.join(agree['regular'])}): {agree['max_gap_regular']:.4f} m, "
            f"{'within' if agree['ok_regular'] else '**outside**'} tolerance.",
            "",
            "Largest gaps: " + ", ".join(f"{v} {g:.3f} m" for v, g in worst) + ".",
            "",
        ]
        if not agree["ok"]:
            lines += [
                "Why the others differ: with feedback noise a run is a chaotic sample path — the two "
                "backends' plans differ at solver tolerance, the trajectories then meet the same noise "
                "sequence at different states, and the clearances are different draws of one "
                "distribution (compare their spread across seeds in the table). Where the constraints "
                "cannot be met (slack at tens of samples, or contact) both backends relax them the same "
                "way (hard first, then slack under slack_penalty/2 |s|^2), but OSQP relaxes its "
                "linearized rows and IPOPT the exact ones, and after a contact MuJoCo's contact forces "
                "amplify any difference.",
                "",
            ]
    header = ["variant"] + [f"{s} {k}" for s in solvers for k in ("clearance [m]", "onset [s]", "solve median [ms]")]
    lines += ["## Runs", "", "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for v, r in rows.items():
        cells = [v]
        for s in solvers:
            e = r.get(s)
            if e is None:
                cells += ["-"] * 3
                continue
            onset = "-" if e["deviation_onset_s"] is None else f"{e['deviation_onset_s']:.2f}"
            cells += [f"{e['min_center_clearance']:.3f}", onset, f"{e['solve_time_ms']['median']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Figures: fig1a.png (N, gamma pairs), fig1b.png (CBF vs ED), fig1c.png (noise), "
        "fig1d.png (x, y errors), fig1e.png (distance to the obstacle); campaign_clearance.png (the noise "
        "campaign's clearance histogram), campaign_worst.png (its worst run).",
        "",
    ]
    return "\n".join(lines)
