"""The optimizers of ``vtol-mj falsify``, behind one interface: ``ask(n)`` points of the unit cube, ``tell`` their
values back (in the order asked), minimizing.

A falsification asks a batch, flies it in parallel and tells every value of the batch back in index order, so the
points depend only on the seed and the values, never on which run finished first: the same ``--seed`` gives the
same points on a process pool and on Dask. A value ``None`` is a point that could not be flown (``invalid``, or
its worker died): random ignores it, TPE records the trial as failed, CMA-ES ranks it below the batch's worst.
"""

from __future__ import annotations

import warnings
from typing import Protocol

import numpy as np


class Optimizer(Protocol):
    """``ask(n)``: ``n`` points (n, d) in [0, 1]^d; ``tell(values)``: the values of the points last asked."""

    def ask(self, n: int) -> np.ndarray: ...

    def tell(self, values: list[float | None]) -> None: ...


class Random:
    """Uniform random sampling (the baseline every falsification paper reports)."""

    def __init__(self, dim: int, seed: int):
        self._rng = np.random.default_rng([seed, 25])
        self.dim = dim

    def ask(self, n: int) -> np.ndarray:
        return self._rng.random((n, self.dim))

    def tell(self, values: list[float | None]) -> None:
        pass


class Cma:
    """CMA-ES (``cma``) in the unit cube, its population the batch, started at the centre with sigma 0.3."""

    def __init__(self, dim: int, seed: int, batch: int):
        import cma

        self.dim = dim
        self._pad = dim < 2  # cma needs two coordinates at least: a 1-D space is searched with one idle one
        options = {"bounds": [0.0, 1.0], "seed": seed + 1, "popsize": max(batch, 2), "verbose": -9}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._es = cma.CMAEvolutionStrategy([0.5] * max(dim, 2), 0.3, options)
        self._asked: list[np.ndarray] = []
        self._popsize = max(batch, 2)

    def ask(self, n: int) -> np.ndarray:
        self._asked = [np.clip(np.asarray(x, dtype=float), 0.0, 1.0) for x in self._es.ask(self._popsize)]
        return np.array([x[: self.dim] for x in self._asked[:n]])

    def tell(self, values: list[float | None]) -> None:
        finite = [v for v in values if v is not None and np.isfinite(v)]
        worst = max(finite, default=0.0) + 1.0
        f = [worst if v is None or not np.isfinite(v) else float(v) for v in values]
        if len(f) < self._popsize:  # a cut generation: its untold points ranked last
            f += [worst] * (self._popsize - len(f))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._es.tell(self._asked, f)


class Tpe:
    """Optuna's tree-structured Parzen estimator (``TPESampler(seed)``), a batch asked as pending trials."""

    def __init__(self, dim: int, seed: int):
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        self.dim = dim
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=seed))
        self._dist: dict[str, optuna.distributions.BaseDistribution] = {
            f"x{i}": optuna.distributions.FloatDistribution(0.0, 1.0) for i in range(dim)
        }
        self._trials: list = []

    def ask(self, n: int) -> np.ndarray:
        self._trials = [self._study.ask(self._dist) for _ in range(n)]
        return np.array([[t.params[f"x{i}"] for i in range(self.dim)] for t in self._trials])

    def tell(self, values: list[float | None]) -> None:
        import optuna

        for trial, v in zip(self._trials, values):
            if v is None or not np.isfinite(v):
                self._study.tell(trial, state=optuna.trial.TrialState.FAIL)
            else:
                self._study.tell(trial, float(v))


#: The optimizers by name.
OPTIMIZERS = ("random", "cma", "tpe")


def make(name: str, dim: int, seed: int, batch: int) -> Optimizer:
    """The optimizer ``name`` (:data:`OPTIMIZERS`) over ``dim`` coordinates."""
    if name == "random":
        return Random(dim, seed)
    if name == "cma":
        return Cma(dim, seed, batch)
    if name == "tpe":
        return Tpe(dim, seed)
    raise ValueError(f"unknown optimizer {name!r} (optimizers: {', '.join(OPTIMIZERS)})")
