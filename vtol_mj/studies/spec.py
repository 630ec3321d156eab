"""The requirement of a falsification: a signal temporal logic formula over a run's signals, and its robustness.

The signals are sampled at every physics step, the pose before the first step included (the samples the
summary measures its clearances on: :func:`vtol_mj.sim.metrics.summarize`), time in seconds from 0:

- ``clearance``: geometric clearance [m], the least over the obstacles of MuJoCo's ``mj_geomDistance`` between
  the vehicle's collision geoms and the obstacle (:meth:`vtol_mj.sim.plant.Plant.geometric_clearance`, the
  function the summary's ``min_geometric_clearance`` is the minimum of);
- ``center_clearance``: ``||p_c - c|| - r`` [m] of the centre of mass, least over the obstacles;
- ``goal_error``: ``||p_c - goal||`` [m] (the summary's ``final_position_error`` is its last value);
- ``tilt``: the angle between the body's z axis and the world's [rad];
- ``thrust_margin``: the least distance of an actuator's control to its limits, as a fraction of its range
  (negative: the command lies outside and MuJoCo clamps it); at sample 0 the first step's control.

A scenario without obstacles has clearances of +inf. The robustness is rtamt's discrete-time offline monitor
(:class:`rtamt.StlDiscreteTimeSpecification`, period the physics timestep, bounds in seconds): for
``always (clearance > 0)`` it is the minimum of ``clearance - 0``, the summary's minimum geometric clearance
exactly. An aborted run's signals end where it stopped.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..sim.errors import ScenarioError

#: The signals a specification may name, in the order above.
SIGNALS = ("clearance", "center_clearance", "goal_error", "tilt", "thrust_margin")


@dataclass(frozen=True)
class Spec:
    """A parsed specification: its text and the signals it names."""

    text: str
    signals: tuple[str, ...]

    def robustness(self, times: np.ndarray, signals: dict[str, np.ndarray], period: float) -> float:
        """rtamt's robustness of the formula at time 0 on the signals (each sampled at ``times``, every
        ``period`` seconds)."""
        monitor = _monitor(self.text, period)
        data = {"time": [float(t) for t in times]}
        data.update({name: [float(v) for v in signals[name]] for name in self.signals})
        return float(monitor.evaluate(data)[0][1])


def _rtamt():
    """rtamt, imported. Its parsers (0.4.10) import ``typing.io``, which Python 3.13 removed: where it is missing,
    a stand-in module that holds ``TextIO`` (all they import from it) is registered first."""
    import importlib
    import sys
    import types
    import typing

    try:
        importlib.import_module("typing.io")
    except ImportError:
        shim = types.ModuleType("typing.io")
        shim.TextIO = typing.TextIO  # type: ignore[attr-defined]
        sys.modules.setdefault("typing.io", shim)
    import rtamt

    return rtamt


def _monitor(text: str, period: float):
    rtamt = _rtamt()

    spec = rtamt.StlDiscreteTimeSpecification()
    for name in SIGNALS:
        spec.declare_var(name, "float")
    spec.set_sampling_period(period, "s", 0.1)
    spec.spec = text
    logger = logging.getLogger()  # rtamt warns of an undeclared variable on the root logger, then fails
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        spec.parse()
    finally:
        logger.setLevel(level)
    return spec


def parse_spec(text: object, where: str = "falsify.spec") -> Spec:
    """The specification ``text`` checked by rtamt's parser (:class:`ScenarioError`, one line, if it does not
    parse or names a signal that is not one of :data:`SIGNALS`)."""
    if not isinstance(text, str) or not text.strip():
        raise ScenarioError(f'{where}: expected a formula, e.g. "always (clearance > 0)"')
    try:
        _monitor(text, 0.002)
    except KeyError as err:
        raise ScenarioError(f"{where}: unknown signal {err.args[0]!r} (signals: {', '.join(SIGNALS)})") from None
    except Exception as err:  # rtamt's RTAMTException and the parser's own
        why = " ".join(str(err).replace("RTAMT Exception:", "").split()).partition(" expecting ")[0]
        raise ScenarioError(f"{where}: does not parse: {why[:160]}") from None
    used = tuple(name for name in SIGNALS if _names(text, name))
    if not used:
        raise ScenarioError(f"{where}: names no signal (signals: {', '.join(SIGNALS)})")
    return Spec(text, used)


def _names(text: str, name: str) -> bool:
    import re

    return re.search(rf"(?<![A-Za-z0-9_]){re.escape(name)}(?![A-Za-z0-9_])", text) is not None


def signals(plant, trace, goal: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The times and the :data:`SIGNALS` of a run (``plant`` the run's, or one on its scene; ``trace`` its
    :class:`~vtol_mj.sim.trace.Trace`)."""
    poses = np.vstack([trace.start_pose, trace.pose])
    times = np.concatenate([[0.0], trace.t_physics])
    positions = plant.com_positions(poses)
    n_obs = plant.scene.spheres.count
    if n_obs and len(plant.moving):  # moving obstacles: against their centres at each step
        centres = np.concatenate([plant.scene.spheres.centers[None], trace.obstacle_position])
        geometric = np.array([plant.geometric_clearances(p, c) for p, c in zip(poses, centres)]).min(axis=1)
        center = plant.center_clearance(positions, centres).min(axis=1)
    elif n_obs:
        geometric = np.array([plant.geometric_clearances(p) for p in poses]).min(axis=1)
        center = plant.center_clearance(positions).min(axis=1)
    else:
        geometric = center = np.full(len(poses), math.inf)
    goal_error = np.linalg.norm(positions - np.asarray(goal, dtype=float), axis=1)
    q = poses[:, 3:]  # w x y z: the body z axis's world z component is 1 - 2 (x^2 + y^2)
    tilt = np.arccos(np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0))
    lo, hi = plant.ctrl_range().T
    ctrl = trace.ctrl if len(trace.ctrl) else np.full((1, len(lo)), np.nan)
    ctrl = np.vstack([ctrl[:1], ctrl])[: len(poses)]
    width = np.where(np.isfinite(hi - lo) & (hi > lo), hi - lo, np.nan)
    margin = np.minimum(ctrl - lo, hi - ctrl) / width
    margin = np.where(np.isfinite(margin), margin, math.inf)
    thrust_margin = margin.min(axis=1) if margin.shape[1] else np.full(len(poses), math.inf)
    return times, {
        "clearance": geometric,
        "center_clearance": center,
        "goal_error": goal_error,
        "tilt": tilt,
        "thrust_margin": thrust_margin,
    }
