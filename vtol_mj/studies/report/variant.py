"""What the report flies: the MPC methods it compares and the variants of the base scenario (Fig. 1's set)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

from ...control.options import Method

#: The methods the report compares (``controller.solver``), in its order: the fast path (the figures' and the noise
#: campaign's) and the exact QCQP.
METHODS = (Method.RTI, Method.QCQP)
#: ``--solvers``' choices.
SOLVERS = tuple(m.value for m in METHODS)
#: Feedback noise of the noisy variants and of the noise campaign.
NOISE_VARIANCE = 0.05
#: Seeds of the noisy runs in the figures (c), (d).
NOISE_SEEDS = (0, 1, 2)
#: The horizons and CBF decays of Fig. 1 (a), (b).
HORIZONS, GAMMAS = (10, 20), (0.05, 0.1, 0.3)


@dataclass(frozen=True)
class Variant:
    """One run of the report: the safety constraint, N, gamma (CBF only) and what it adds (a noise seed at
    :data:`NOISE_VARIANCE`, terminal constraints over ``terminal_horizon`` samples); ``figures``: the panels it
    is drawn in (not part of its identity)."""

    safety: Literal["cbf", "ed"]
    horizon: int
    gamma: float | None = None
    noise_seed: int | None = None
    terminal_horizon: int | None = None
    figures: tuple[str, ...] = field(default=(), compare=False)

    @property
    def name(self) -> str:
        """``cbf-N20-g0.1``, ``ed-N10``, ``cbf-N20-g0.1-noise-s0``, ``cbf-N20-g0.1-terminal10``."""
        name = f"cbf-N{self.horizon}-g{self.gamma}" if self.safety == "cbf" else f"ed-N{self.horizon}"
        if self.noise_seed is not None:
            name += f"-noise-s{self.noise_seed}"
        if self.terminal_horizon is not None:
            name += f"-terminal{self.terminal_horizon}"
        return name

    @property
    def overrides(self) -> dict[str, Any]:
        """The scenario overrides (:func:`~vtol_mj.sim.scenario.with_overrides`) that make it."""
        out: dict[str, Any] = {"safety": self.safety, "horizon": self.horizon}
        if self.gamma is not None:
            out["gamma"] = self.gamma
        if self.noise_seed is not None:
            out.update(noise_var=NOISE_VARIANCE, seed=self.noise_seed)
        if self.terminal_horizon is not None:
            out["terminal_horizon"] = self.terminal_horizon
        return out


def cbf(horizon: int, gamma: float) -> Variant:
    """MPC-CBF at ``horizon``, ``gamma``, noise-free."""
    return Variant("cbf", horizon, gamma)


def ed(horizon: int) -> Variant:
    """MPC-ED at ``horizon``, noise-free."""
    return Variant("ed", horizon)


#: The nominal run (N = 20, gamma = 0.1, noise-free), its noisy twins and its run with terminal constraints.
NOMINAL = cbf(20, 0.1)
NOISY = tuple(replace(NOMINAL, noise_seed=s) for s in NOISE_SEEDS)
TERMINAL = replace(NOMINAL, terminal_horizon=10)


def variants() -> list[Variant]:
    """The Fig. 1 set: (N, gamma) pairs, CBF vs ED, noise, errors, distances, and Theorem 1."""
    out = []
    for N in HORIZONS:
        for gamma in GAMMAS:
            out.append(replace(cbf(N, gamma), figures=("a", "b", "d", "e") if (N, gamma) == (20, 0.1) else ("a",)))
        out.append(replace(ed(N), figures=("b", "e") if N == 20 else ("b",)))
    out += [replace(v, figures=("c", "d")) for v in NOISY]
    out.append(replace(TERMINAL, figures=("theorem",)))
    return out
