"""What a controller knows of moving obstacles: their observed centres, estimated velocities and the forecast
over its horizon (``controller.obstacle_model``; README: moving obstacles).

* ``known``: the scenario's trajectory, the true centres at the stages ``t + k delta``
  (:func:`vtol_mj.model.motion.known_forecast`) and the true velocity;
* ``constant-velocity``: the controller is no oracle. It observes the centres at each sample (the true
  centres at the sample's time) and estimates each obstacle's velocity by a least-squares line through the
  last :data:`WINDOW` observed centres (:func:`estimate_velocity`; zero from a single one); the forecast moves
  the observed centre on at that velocity (:func:`vtol_mj.model.motion.constant_velocity_forecast`).

The result is a stage-wise :class:`~vtol_mj.model.safety.Spheres`, centres (N+1, o, 3), radii (N+1, o).
"""

from __future__ import annotations

from collections import deque
from typing import Literal

import numpy as np

from ..model.motion import Obstacles, constant_velocity_forecast, known_forecast, stagewise
from ..model.safety import Spheres

ObstacleModel = Literal["known", "constant-velocity"]
#: Observed samples of the constant-velocity estimate's line fit.
WINDOW = 5


def estimate_velocity(times: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Least-squares velocities (o, 3) of centres (m, o, 3) observed at times (m,): the slope of the line through
    them (a finite difference for two; zero for one)."""
    times, centres = np.asarray(times, dtype=float), np.asarray(centres, dtype=float)
    if len(times) < 2:
        return np.zeros(centres.shape[1:])
    dt = times - times.mean()
    return np.einsum("m,moi->oi", dt, centres - centres.mean(axis=0)) / np.dot(dt, dt)


class ObstacleForecast:
    """The forecast of one run's obstacles for its controller: :meth:`observe` at each sample gives the observed
    centres (o, 3), the velocities (o, 3) and the stage-wise real and constrained spheres."""

    def __init__(
        self, motion: Obstacles, constrained_radii: np.ndarray, delta: float, horizon: int, model: ObstacleModel
    ):
        self.motion, self.model = motion, model
        self.radii, self.constrained_radii = motion.radii, np.asarray(constrained_radii, dtype=float)
        self.delta, self.horizon = float(delta), int(horizon)
        self._seen: deque[tuple[float, np.ndarray]] = deque(maxlen=WINDOW)

    def observe(self, t: float) -> tuple[np.ndarray, np.ndarray, Spheres, Spheres]:
        """At time ``t``: observed centres, velocities, stage-wise obstacles and constrained spheres."""
        centres = self.motion.centres(t)
        if self.model == "known":
            velocities = self.motion.velocities(t)
            stages = known_forecast(self.motion, t, self.delta, self.horizon)
        else:
            if self._seen and t < self._seen[-1][0]:
                self._seen.clear()  # time went back: a new run from the start
            if not self._seen or t > self._seen[-1][0]:  # (observed again at the same time: nothing new)
                self._seen.append((t, centres))
            velocities = estimate_velocity(np.array([s[0] for s in self._seen]), np.array([s[1] for s in self._seen]))
            stages = constant_velocity_forecast(centres, velocities, self.delta, self.horizon)
        return centres, velocities, stagewise(stages, self.radii), stagewise(stages, self.constrained_radii)
