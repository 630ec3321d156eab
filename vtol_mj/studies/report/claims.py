"""The paper's claims, each checked on one backend's runs (:func:`check`), and whether the two backends
agree (:func:`agreement`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ...control.options import Method
from .. import campaign
from .runs import Run, by_variant
from .variant import GAMMAS, HORIZONS, NOISE_VARIANCE, NOISY, NOMINAL, TERMINAL, Variant, cbf, ed

#: Largest allowed gap between the backends' minimum centre clearances [m].
BACKEND_TOLERANCE = 0.02


@dataclass(frozen=True)
class Claim:
    """A claim of the paper, whether physics reproduced it, the numbers, and why not (empty if it did)."""

    claim: str
    reproduced: bool
    evidence: str
    why_not: str


def _robustness_claim(c: dict[str, Any]) -> Claim:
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
    claim = f"Robust to Gaussian feedback noise of variance {c['noise_variance']}"
    return Claim(claim, bool(c["robust"]), evidence, why)


def check(runs: list[Run], solver: Method, noise: dict[str, Any] | None = None) -> list[Claim]:
    """Each claim of the paper, checked on one backend's runs; the noise claim from the ``noise`` campaign's
    summary when it ran on this backend."""
    by = {r.variant: r for r in runs if r.solver == solver}
    out = []

    def cc(v: Variant) -> float:
        return _clearance(by[v])

    def onset(v: Variant) -> float:
        t = by[v].deviation_onset_s
        return math.inf if t is None else t

    def outcome(v: Variant) -> str:
        return by[v].summary.outcome.value

    def fate(v: Variant) -> str:
        s = by[v].summary
        return f"{v.name}: {s.outcome.value}, slack at {s.slack_steps} samples, {s.contacts} contact steps"

    for N in HORIZONS:
        names = [cbf(N, g) for g in GAMMAS]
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
            Claim(
                f"Smaller gamma gives earlier avoidance and a larger margin (N = {N})",
                margin_ok and onset_ok,
                "gamma 0.05 / 0.1 / 0.3: clearance "
                + " / ".join(f"{m:.3f} m" for m in margins)
                + "; deviation onset "
                + " / ".join(f"{o:.2f} s" for o in onsets),
                why,
            )
        )
    short, long_ = cc(cbf(10, 0.05)), cc(cbf(20, 0.3))
    ok = short >= long_ and by[cbf(10, 0.05)].summary.contacts == 0
    out.append(
        Claim(
            "Smaller gamma allows a shorter horizon",
            ok,
            f"N = 10 with gamma = 0.05 keeps {short:.3f} m ({outcome(cbf(10, 0.05))}); N = 20 with "
            f"gamma = 0.3 keeps {long_:.3f} m; N = 10 with gamma = 0.3: {outcome(cbf(10, 0.3))}",
            "" if ok else fate(cbf(10, 0.05)),
        )
    )
    for N in HORIZONS:
        c, e = cbf(N, 0.1), ed(N)
        ok = onset(c) < onset(e) and cc(c) > cc(e)
        why = (
            ""
            if ok
            else (
                f"CBF keeps the larger margin ({cc(c):.3f} vs {cc(e):.3f} m) but leaves the straight line later "
                f"({onset(c):.2f} vs {onset(e):.2f} s). Its constraints needed slack at {by[c].summary.slack_steps} "
                "samples: the 0.5 s horizon cannot hold the avoidance manoeuvre of the snap-driven position chain, "
                "so the early, "
                f"gradual deviation the paper describes does not form; {fate(e)}"
                if cc(c) > cc(e)
                else "; ".join(fate(n) for n in (c, e))
            )
        )
        out.append(
            Claim(
                f"MPC-CBF deviates earlier than MPC-ED at the same N (N = {N})",
                ok,
                f"onset CBF {onset(c):.2f} s vs ED {onset(e):.2f} s; clearance CBF {cc(c):.3f} m vs ED "
                f"{cc(e):.3f} m; ED outcome {outcome(e)}",
                why,
            )
        )
    if noise is not None and noise["solver"] == solver:
        out.append(_robustness_claim(noise))
    free = by[NOMINAL].summary
    ok = free.final_position_error < 0.05 and free.time_to_goal is not None
    out.append(
        Claim(
            "Asymptotic convergence (noise-free)",
            ok,
            f"final error {free.final_position_error:.1e} m; within 0.05 m of the goal from "
            f"{free.time_to_goal:.2f} s on"
            if ok
            else f"final error {free.final_position_error:.3f} m",
            "" if ok else fate(NOMINAL),
        )
    )
    sigma = math.sqrt(NOISE_VARIANCE)
    rms = [by[v].rms_error_last_5s for v in NOISY]
    ok = all(v is not None and v <= 10 * sigma for v in rms)
    out.append(
        Claim(
            "With noise, convergence to a neighbourhood of the goal (RMS error over the last 5 s "
            f"within 10 noise standard deviations, {10 * sigma:.2f} m)",
            ok,
            "RMS error over the last 5 s: "
            + ", ".join(f"{v:.3f} m" for v in rms)
            + f" (noise standard deviation {sigma:.3f} per state)",
            "" if ok else "; ".join(fate(v) for v in NOISY),
        )
    )
    t = by[TERMINAL].summary
    ok = t.failed_solves == 0 and t.slack_steps == 0
    out.append(
        Claim(
            "Recursive feasibility (Theorem 1, terminal constraints over N_c = 10)",
            ok,
            f"samples needing slack: {t.slack_steps} (without terminal constraints: "
            f"{free.slack_steps}); failed solves {t.failed_solves}; terminal CBF condition failed at "
            f"{t.terminal_cbf_failures} samples",
            ""
            if ok
            else "Theorem 1 assumes the terminal set is safe-invariant (H((A_d + B_d K) z) >= "
            "(1 - gamma) H(z) on Z_f), but neither the paper's problem nor this one constrains the terminal "
            f"state to it: the condition failed at {t.terminal_cbf_failures} terminal states. And the "
            "first-order expansion of the concave term -(1 - gamma) H(p_k) is not conservative, so a plan "
            "can violate the exact constraint slightly and the next linearized problem can be infeasible.",
        )
    )
    return out


def _clearance(run: Run) -> float:
    """A run's minimum centre clearance [m] (the report's scenario has an obstacle)."""
    c = run.summary.min_center_clearance
    assert c is not None, "the report's scenario has no obstacle"
    return c


@dataclass(frozen=True)
class Agreement:
    """How far apart the two backends' minimum centre clearances are, per variant run on both (``gaps`` [m]),
    and over the ``regular`` ones: noise-free, no contact and slack at no more than 20 samples on either."""

    solvers: tuple[Method, ...]
    gaps: dict[Variant, float]
    regular: list[Variant]
    tolerance: float = BACKEND_TOLERANCE

    @property
    def max_gap(self) -> float:
        return max(self.gaps.values())

    @property
    def ok(self) -> bool:
        return all(g <= self.tolerance for g in self.gaps.values())

    @property
    def max_gap_regular(self) -> float:
        return max((self.gaps[v] for v in self.regular), default=0.0)

    @property
    def ok_regular(self) -> bool:
        return all(self.gaps[v] <= self.tolerance for v in self.regular)

    def as_dict(self) -> dict[str, Any]:
        """``backends_agree`` in ``report.json`` (variants by name)."""
        return {
            "tolerance": self.tolerance,
            "max_gap": self.max_gap,
            "gaps": {v.name: g for v, g in self.gaps.items()},
            "ok": self.ok,
            "regular": [v.name for v in self.regular],
            "max_gap_regular": self.max_gap_regular,
            "ok_regular": self.ok_regular,
        }


def agreement(runs: list[Run], solvers: tuple[Method, ...]) -> Agreement | None:
    """Whether the first two backends agree (None with one backend)."""
    if len(solvers) < 2:
        return None
    both = {v: r for v, r in by_variant(runs).items() if all(s in r for s in solvers)}
    gaps = {v: abs(_clearance(r[solvers[0]]) - _clearance(r[solvers[1]])) for v, r in both.items()}
    regular = [
        v
        for v, r in both.items()
        if all(r[s].summary.noise_variance == 0 and r[s].summary.contacts == 0 for s in solvers)
        and all(r[s].summary.slack_steps <= 20 for s in solvers)
    ]
    return Agreement(solvers, gaps, regular)
