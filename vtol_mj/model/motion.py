"""Moving obstacles as pure math: each sphere's centre over time, its velocity, and forecasts over a horizon.

An obstacle's motion is one of

* **static**: ``c(t) = c`` (a scenario's ``center``);
* **constant velocity**: ``c(t) = c + v t`` (``center`` and ``velocity``: the centre at t = 0);
* **a path**: piecewise linear through ``(t_i, c_i)``, times strictly increasing, held at its ends
  (``c(t) = c_0`` before ``t_0``, ``c_{p-1}`` after the last time); one point is a static obstacle there.

A forecast is the centres a controller constrains at the stages of its horizon, stage ``k`` at
``t + k delta``, ``k = 0..N``: an array (N+1, o, 3), which with the radii broadcast to (N+1, o) is a
stage-wise :class:`~vtol_mj.model.safety.Spheres`. :func:`known_forecast` takes it from the true
motion (the scenario's trajectory); :func:`constant_velocity_forecast` extrapolates observed
centres and velocities (:mod:`vtol_mj.control.obstacles` estimates them).

:func:`certain_collision` is the limit no controller can beat: from a state (position, velocity), every
path whose acceleration stays within a bound ``a`` is at time ``tau`` inside the ball of radius
``a tau^2 / 2`` about ``p + v tau``; when that ball lies inside an obstacle grown by the vehicle's hull radius,
a collision is certain, whatever the controller does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .safety import Spheres


@dataclass(frozen=True)
class Motion:
    """One obstacle's centre over time: knots ``times`` (p,) and ``points`` (p, 3), held at the ends, plus a
    constant ``velocity`` (3,) from the first knot (used with one knot only: a path has zero)."""

    times: np.ndarray
    points: np.ndarray
    velocity: np.ndarray

    @classmethod
    def static(cls, center: Sequence[float]) -> Motion:
        return cls(np.zeros(1), np.asarray(center, dtype=float).reshape(1, 3), np.zeros(3))

    @classmethod
    def constant_velocity(cls, center: Sequence[float], velocity: Sequence[float]) -> Motion:
        return cls(np.zeros(1), np.asarray(center, dtype=float).reshape(1, 3), np.asarray(velocity, dtype=float))

    @classmethod
    def path(cls, knots: Sequence[Sequence[float]]) -> Motion:
        """From ``[[t, x, y, z], ...]`` (times strictly increasing: the scenario checks it)."""
        k = np.asarray(knots, dtype=float).reshape(-1, 4)
        return cls(k[:, 0].copy(), k[:, 1:].copy(), np.zeros(3))

    @property
    def moving(self) -> bool:
        """Whether the centre ever changes (a zero velocity, a one-point path or a path of equal points: no)."""
        return bool(np.any(self.velocity != 0.0) or np.any(self.points != self.points[0]))

    def centre(self, t) -> np.ndarray:
        """The centre at times ``t`` (scalar or array (...)): (..., 3)."""
        t = np.asarray(t, dtype=float)
        if len(self.times) == 1:
            return self.points[0] + (t - self.times[0])[..., None] * self.velocity
        flat = t.reshape(-1)
        out = np.stack([np.interp(flat, self.times, self.points[:, i]) for i in range(3)], axis=-1)
        return out.reshape(*t.shape, 3)

    def velocity_at(self, t) -> np.ndarray:
        """The centre's velocity at times ``t`` (...,): (..., 3); on a path the slope of the segment that
        starts at or before ``t`` (right-continuous), zero before the first and from the last knot on."""
        t = np.asarray(t, dtype=float)
        if len(self.times) == 1:
            return np.broadcast_to(self.velocity, (*t.shape, 3)).copy()
        slopes = np.diff(self.points, axis=0) / np.diff(self.times)[:, None]  # (p-1, 3)
        seg = np.searchsorted(self.times, t, side="right") - 1  # knot at or before t
        inside = (seg >= 0) & (seg < len(slopes))
        return np.where(inside[..., None], slopes[np.clip(seg, 0, len(slopes) - 1)], 0.0)

    def max_speed(self) -> float:
        """The largest speed [m/s] the centre ever has."""
        if len(self.times) == 1:
            return float(np.linalg.norm(self.velocity))
        return float(np.max(np.linalg.norm(np.diff(self.points, axis=0), axis=1) / np.diff(self.times)))


@dataclass(frozen=True)
class Obstacles:
    """The obstacles of a scenario: one :class:`Motion` each and the real radii (o,)."""

    motions: tuple[Motion, ...]
    radii: np.ndarray

    @property
    def count(self) -> int:
        return len(self.motions)

    @property
    def moving(self) -> np.ndarray:
        """Which obstacles move (o,) bool."""
        return np.array([m.moving for m in self.motions], dtype=bool)

    def centres(self, t) -> np.ndarray:
        """Every obstacle's centre at times ``t`` (...,): (..., o, 3)."""
        t = np.asarray(t, dtype=float)
        if not self.motions:
            return np.zeros((*t.shape, 0, 3))
        return np.stack([m.centre(t) for m in self.motions], axis=-2)

    def velocities(self, t) -> np.ndarray:
        """Every obstacle's velocity at times ``t`` (...,): (..., o, 3)."""
        t = np.asarray(t, dtype=float)
        if not self.motions:
            return np.zeros((*t.shape, 0, 3))
        return np.stack([m.velocity_at(t) for m in self.motions], axis=-2)

    def spheres_at(self, t: float) -> Spheres:
        """The obstacles at time ``t`` as a static :class:`Spheres` (o, 3), (o,)."""
        return Spheres(self.centres(t).reshape(-1, 3), self.radii)


def stage_times(t: float, delta: float, horizon: int) -> np.ndarray:
    """The times of a horizon's stages: ``t + k delta``, k = 0..N (N+1,)."""
    return t + delta * np.arange(horizon + 1)


def known_forecast(obstacles: Obstacles, t: float, delta: float, horizon: int) -> np.ndarray:
    """The true centres at the stages of the horizon from ``t`` (N+1, o, 3): the scenario's trajectory."""
    return obstacles.centres(stage_times(t, delta, horizon))


def constant_velocity_forecast(centres: np.ndarray, velocities: np.ndarray, delta: float, horizon: int) -> np.ndarray:
    """Centres (o, 3) moved on at constant velocities (o, 3) over the stages: ``c + k delta v`` (N+1, o, 3)."""
    k = delta * np.arange(horizon + 1)
    return np.asarray(centres, dtype=float)[None] + k[:, None, None] * np.asarray(velocities, dtype=float)[None]


def stagewise(centres: np.ndarray, radii: np.ndarray) -> Spheres:
    """A stage-wise :class:`Spheres`: centres (N+1, o, 3) and the radii (o,) broadcast to (N+1, o)."""
    centres = np.asarray(centres, dtype=float)
    return Spheres(centres, np.broadcast_to(np.asarray(radii, dtype=float), centres.shape[:-1]).copy())


def certain_collision(
    position: np.ndarray,
    velocity: np.ndarray,
    t: float,
    obstacles: Obstacles,
    radius: np.ndarray,
    accel: float,
    window: float,
    step: float,
) -> np.ndarray:
    """Whether a collision is certain from a state, per obstacle (o,) bool (module docstring).

    ``position``, ``velocity`` (3,): the vehicle's centre of mass at time ``t``; ``radius`` (o,): the
    obstacles' radii grown by the vehicle's hull radius (a centre of mass inside touches the hull);
    ``accel``: the largest acceleration [m/s^2] the vehicle can have (any direction, gravity
    compensated); times ``t + tau``, ``tau`` in ``(0, window]`` every ``step``. Certain at ``tau`` when
    ``|p + v tau - c(t + tau)| + accel tau^2 / 2 < radius``: every reachable position is inside.
    """
    tau = step * np.arange(1, int(np.ceil(window / step)) + 1)
    reach = np.asarray(position, dtype=float) + tau[:, None] * np.asarray(velocity, dtype=float)  # (s, 3)
    c = obstacles.centres(t + tau)  # (s, o, 3)
    gap = np.linalg.norm(reach[:, None, :] - c, axis=-1) + 0.5 * accel * tau[:, None] ** 2  # (s, o)
    return np.any(gap < np.asarray(radius, dtype=float), axis=0)
