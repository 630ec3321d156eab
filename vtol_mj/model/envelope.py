"""The MPC's default agility bounds, derived from the vehicle's actuators (README: motor limits).

The harness's agility :data:`AGILITY` (acceleration 6 m/s^2 on each axis, snap 40 m/s^4, yaw
acceleration 4 rad/s^2) is scaled down by the largest ``lambda`` in (0, 1] for which every
actuator stays inside its range over the nominal, near-hover envelope of plans that keep those
bounds:

* thrust: ``|a_i| <= a_i`` gives ``T = m |a + g e3|`` in
  ``[m (g - a_z), m sqrt(a_x^2 + a_y^2 + (g + a_z)^2)]``;
* torque: near hover a lateral acceleration is ``T / m`` times the tilt, so a snap ``s`` tilts the
  vehicle at an angular acceleration of at most ``alpha = s / (g - a_z)`` about x and y; about z,
  ``alpha_z`` = the yaw acceleration bound. ``tau = J alpha`` (the gyroscopic ``omega x J omega``
  vanishes at hover and is neglected, as are the jerk terms of the tilt's second derivative);
* each actuator's control ``c_j = B^+_j [T, tau]``: its extremes over that box are
  ``B^+_j0 T_lo|hi -/+ sum_i |(B^+_j,tau J)_i| alpha_i``, which must lie in ``ctrl_range_j``.

Bounds a scenario gives explicitly are kept as given; ``lambda`` scales the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .vehicle import GRAVITY, Vehicle

#: The harness's default agility before the vehicle's limits: acceleration [m/s^2] per axis, snap
#: [m/s^4], yaw acceleration [rad/s^2].
AGILITY = ((6.0, 6.0, 6.0), 40.0, 4.0)
#: Bisection steps on lambda (2^-40: far below any bound's meaning).
STEPS = 40


@dataclass(frozen=True)
class Agility:
    """The bounds an MPC uses, and the scale ``lambda`` applied to the derived ones (1: none)."""

    acc_max: tuple[float, float, float]
    snap_max: float
    yaw_acc_max: float
    scale: float


def actuator_extremes(vehicle: Vehicle, acc_max, snap_max: float, yaw_acc_max: float) -> np.ndarray:
    """Lowest and highest control of each actuator (n, 2) over the nominal envelope of the bounds."""
    m, g = vehicle.mass, GRAVITY
    ax, ay, az = (float(a) for a in acc_max)
    thrust = np.array([m * (g - az), m * np.sqrt(ax * ax + ay * ay + (g + az) ** 2)])
    alpha = np.array([snap_max, snap_max, 0.0]) / max(g - az, 1e-9) + np.array([0.0, 0.0, yaw_acc_max])
    Bp = vehicle.B_pinv
    collective = np.outer(Bp[:, 0], thrust)  # (n, 2): at the lowest and the highest thrust
    spread = np.abs(Bp[:, 1:] @ vehicle.J) @ alpha
    return np.column_stack([collective.min(axis=1) - spread, collective.max(axis=1) + spread])


def agility(vehicle: Vehicle, acc_max=None, snap_max: float | None = None, yaw_acc_max: float | None = None) -> Agility:
    """The bounds of the module docstring: the given ones kept, the others ``lambda`` times
    :data:`AGILITY` with the largest feasible ``lambda`` (1 if the given ones alone already leave
    the ranges: they are the scenario's choice, and the summary reports saturation)."""
    a0, s0, y0 = AGILITY

    def bounds(lam: float) -> tuple[tuple[float, float, float], float, float]:
        return (
            (lam * a0[0], lam * a0[1], lam * a0[2])
            if acc_max is None
            else (float(acc_max[0]), float(acc_max[1]), float(acc_max[2])),
            lam * s0 if snap_max is None else float(snap_max),
            lam * y0 if yaw_acc_max is None else float(yaw_acc_max),
        )

    lo, hi = vehicle.ranges.T

    def inside(lam: float) -> bool:
        ext = actuator_extremes(vehicle, *bounds(lam))
        return bool(np.all(ext[:, 0] >= lo) and np.all(ext[:, 1] <= hi))

    if inside(1.0) or not inside(0.0):
        return Agility(*bounds(1.0), scale=1.0)
    low, high = 0.0, 1.0
    for _ in range(STEPS):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if inside(mid) else (low, mid)
    return Agility(*bounds(low), scale=low)
