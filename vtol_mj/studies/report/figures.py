"""The report's figures: Fig. 1 (a)-(e) drawn from the runs of one backend (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ...control.options import Method
from .runs import Run
from .variant import NOISE_VARIANCE, NOISY, NOMINAL, cbf, ed


def _obstacles(ax, scenario, inflation: float | None) -> None:
    import matplotlib.patches as mpatches

    for c, r in zip(scenario.spheres.centers, scenario.spheres.radii):
        ax.add_patch(mpatches.Circle(c[:2], r, color="tab:red", alpha=0.35, lw=0, label="obstacle"))
        if inflation:
            ax.add_patch(
                mpatches.Circle(c[:2], r + inflation, fill=False, ls=":", color="tab:red", label="obstacle + inflation")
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


def _dedup_legend(ax: Any, **kw: Any) -> None:
    handles, labels = ax.get_legend_handles_labels()
    seen: dict[str, Any] = {}
    for h, l in zip(handles, labels):
        seen.setdefault(l, h)
    ax.legend(seen.values(), seen.keys(), **kw)


def draw(runs: list[Run], scenario, inflation: float, out: Path, solver: Method = Method.RTI) -> list[Path]:
    """Write fig1a.png .. fig1e.png (matplotlib, Agg) from the runs of one backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = {r.variant: r for r in runs if r.solver == solver}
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
        s = r.summary
        if "a" in r.variant.figures:
            p = np.array(r.p)
            ax.plot(
                p[:, 0],
                p[:, 1],
                styles[s.horizon],
                color=colors[s.gamma],
                label=f"N = {s.horizon}, gamma = {s.gamma} (clearance {s.min_center_clearance:.2f} m)",
            )
    ax.set_title("(a) MPC-CBF-DFL for (N, gamma) pairs")
    _dedup_legend(ax, fontsize=7, loc="lower right")
    save(fig, "fig1a.png")

    # (b) CBF vs ED at the same N
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5))
    for ax, N in zip(axes, (10, 20)):
        _xy_axes(ax, scenario, inflation)
        for variant, color in ((cbf(N, 0.1), "tab:blue"), (ed(N), "tab:gray")):
            r, p = by[variant], np.array(by[variant].p)
            onset = r.deviation_onset_s
            ax.plot(
                p[:, 0],
                p[:, 1],
                color=color,
                label=f"MPC-{r.summary.safety.upper()} (deviates at {onset:.2f} s)"
                if onset is not None
                else f"MPC-{r.summary.safety.upper()}",
            )
        ax.set_title(f"(b) MPC-CBF vs MPC-ED, N = {N}")
        _dedup_legend(ax, fontsize=7, loc="lower right")
    save(fig, "fig1b.png")

    # (c) noise
    fig, ax = plt.subplots(figsize=(6.5, 6))
    _xy_axes(ax, scenario, inflation)
    p = np.array(by[NOMINAL].p)
    ax.plot(p[:, 0], p[:, 1], color="k", lw=2, label="noise-free")
    for noisy in NOISY:
        p = np.array(by[noisy].p)
        ax.plot(p[:, 0], p[:, 1], lw=0.8, alpha=0.8, label=f"noise variance {NOISE_VARIANCE}, seed {noisy.noise_seed}")
    ax.set_title("(c) MPC-CBF-DFL with Gaussian feedback noise")
    _dedup_legend(ax, fontsize=7, loc="lower right")
    save(fig, "fig1c.png")

    # (d) x and y errors over time
    fig, ax = plt.subplots(figsize=(8, 4.5))
    goal = np.array(scenario.goal.position)
    for variant, color, label in ((NOMINAL, "k", "noise-free"), (NOISY[0], "tab:orange", f"noise {NOISE_VARIANCE}")):
        t, p = np.array(by[variant].t), np.array(by[variant].p)
        ax.plot(t, p[:, 0] - goal[0], "--", color=color, label=f"x error, {label}")
        ax.plot(t, p[:, 1] - goal[1], "-", color=color, label=f"y error, {label}")
    _time_axes(ax, "error [m]", "(d) position errors (dashed: x, solid: y)")
    save(fig, "fig1d.png")

    # (e) distance to the obstacle over time
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for variant, color in ((NOMINAL, "tab:blue"), (ed(20), "tab:gray")):
        r = by[variant]
        ax.plot(
            r.t,
            r.clearance,
            color=color,
            label=f"MPC-{r.summary.safety.upper()}, N = 20 (min {r.summary.min_center_clearance:.3f} m)",
        )
    ax.axhline(0.0, color="tab:red", lw=1, label="obstacle surface")
    ax.axhline(inflation, color="tab:red", lw=1, ls=":", label="inflation (bounding radius, noise margin)")
    _time_axes(ax, "centre clearance |p - c| - r [m]", "(e) distance to the obstacle, MPC-CBF vs MPC-ED")
    save(fig, "fig1e.png")
    return paths
