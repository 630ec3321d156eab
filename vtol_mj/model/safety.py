"""Safety constraints on the linear-equivalent model: the barrier ``H`` and its uses.

``H(p) = ||p - c||^2 - r^2`` (eq. 100) for a sphere of centre ``c`` and radius
``r``; ``H >= 0`` is the safe set ``C``. Two constraints on a predicted path
``p_0 (measured), p_1, ..., p_N``:

* ``cbf`` (MPC-CBF, eq. 46): ``H(p_{k+1}) >= (1 - gamma) H(p_k)``, k = 0..N-1;
* ``ed``  (MPC-ED baseline): ``H(p_k) >= 0``, k = 1..N (``p_0`` is not a decision).

Both are written as ``margin >= 0`` with ``margin`` of shape (N, n_obstacles). This module is
the one home of both equations: :func:`barrier`, :func:`condition` and :func:`scaled_margin` take
NumPy arrays or arrays of CasADi symbols alike (the exact QCQP and the NMPC build their rows from
them), the fast path (``rti``) linearizes them (:func:`linearize_barrier`, tested against these at random points).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Safety = Literal["cbf", "ed"]

#: Head-on tie-break: a linearization point whose bearing from an obstacle lies within this
#: angle [rad] of the far side of the obstacle-goal line is turned onto that angle, so a vehicle
#: headed straight at an obstacle passes it instead of stalling on the symmetric saddle. The turn
#: is about the obstacle's vertical axis (counterclockwise seen from above); when the goal lies
#: straight above or below the obstacle, about the world y axis (positive sense). Any
#: linearization point gives a valid lower bound of the convex H. The map jumps at the
#: angle's edge (any tie-break must).
TIE_BREAK_ANGLE = np.deg2rad(5.0)


@dataclass(frozen=True)
class Spheres:
    """Obstacles as the constraint sees them: centres (n, 3) and radii (n,) [m]."""

    centers: np.ndarray
    radii: np.ndarray

    @property
    def count(self) -> int:
        return len(self.radii)


def barrier(p: np.ndarray, spheres: Spheres) -> np.ndarray:
    """``H(p) = ||p - c||^2 - r^2`` (eq. 100) for positions ``p`` (..., 3); returns (..., n_obstacles).

    ``p`` may be an object array of CasADi symbols: the result is then the symbolic ``H``.
    """
    diff = p[..., None, :] - spheres.centers
    return np.einsum("...oi,...oi->...o", diff, diff) - spheres.radii**2


def condition(H_next, H_now, safety: Safety, gamma: float):
    """The safety condition as a margin ``>= 0`` from ``H(p_{k+1})`` and ``H(p_k)``.

    ``cbf`` (eq. 46, the discrete-time CBF): ``H(p_{k+1}) - (1 - gamma) H(p_k)``;
    ``ed`` (the Euclidean-distance baseline): ``H(p_{k+1})``. Numbers, arrays or CasADi symbols.
    """
    return H_next - (1.0 - gamma) * H_now if safety == "cbf" else H_next


def scaled_margin(margin, radius):
    """A safety margin [m^2] in metres, as the solvers pose their rows: ``margin / (2 r)``.

    At the sphere, ``H = (|p - c| - r)(|p - c| + r) ~ 2 r (|p - c| - r)``: the scaled row reads as a
    distance beyond it, the unit of a row's slack. ``margin`` (..., n_obstacles) with ``radius`` the
    radii (n_obstacles,), or one obstacle's margin with its radius; numbers, arrays or CasADi symbols.
    """
    return margin / (2.0 * radius)


def constraint_margin(path: np.ndarray, spheres: Spheres, safety: Safety, gamma: float) -> np.ndarray:
    """Exact safety margins of a path ``p_0..p_N`` (N+1, 3), shape (N, n_obstacles): :func:`condition`
    of :func:`barrier` at consecutive stages."""
    H = barrier(path, spheres)
    return condition(H[1:], H[:-1], safety, gamma)


def tie_break_plane(spheres: Spheres, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plane of each obstacle's head-on tie-break: in-plane axes ``(i, j)`` (o,) each, ``e_i x e_j``
    the turn axis.

    ``(x, y)`` about world z; ``(z, x)`` about world y where the goal lies straight above or below the
    obstacle: ``|away_xy| <= 1e-9 |away|``, ``away = c - goal``.
    """
    away = spheres.centers - goal
    vertical = np.hypot(away[:, 0], away[:, 1]) <= 1e-9 * np.maximum(np.linalg.norm(away, axis=1), 1e-300)
    return np.where(vertical, 2, 0), np.where(vertical, 0, 1)


class TieBreak:
    """The head-on tie-break of one goal's obstacles, its goal-dependent part computed once.

    In the plane normal to the turn axis (world z, or world y for a goal straight above or
    below the obstacle), a point within :data:`TIE_BREAK_ANGLE` of the ray from the obstacle
    away from the goal is rotated about the axis through the obstacle's centre onto that angle,
    in the positive sense. Elsewhere the point is kept exactly.
    """

    def __init__(self, spheres: Spheres, goal: np.ndarray):
        self.spheres, self.goal = spheres, np.array(goal, dtype=float)
        away = spheres.centers - self.goal  # (o, 3): the far side of the obstacle, seen from the goal
        far = np.linalg.norm(away, axis=1)
        self._cols = np.arange(spheres.count)
        self._i, self._j = tie_break_plane(spheres, self.goal)
        self._away_angle = np.arctan2(away[self._cols, self._j], away[self._cols, self._i])
        self._valid = far > 1e-9
        # The far ray's in-plane direction, scaled so that the test below is cos(bearing) > cos(angle);
        # slightly widened, so that the exact test on the angles decides at the edge.
        a_i, a_j = away[self._cols, self._i], away[self._cols, self._j]
        planar = np.maximum(np.hypot(a_i, a_j), 1e-300)
        self._away_i, self._away_j = a_i / planar, a_j / planar
        self._cos_angle = np.cos(TIE_BREAK_ANGLE) * (1.0 - 1e-9)

    def _plane(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = points[:, None, :] - self.spheres.centers  # (n, o, 3)
        return d, d[:, self._cols, self._i], d[:, self._cols, self._j]

    def turns(self, points: np.ndarray) -> np.ndarray:
        """The turn angle [rad] of each point (n, 3) for each obstacle, (n, o); 0 where untouched."""
        _, di, dj = self._plane(points)
        # Within the angle of the far ray: cos(bearing) > cos(angle), tested without the angles.
        ahead = di * self._away_i + dj * self._away_j > self._cos_angle * np.hypot(di, dj)
        if not ahead.any():
            return np.zeros(di.shape)
        bearing = (np.arctan2(dj, di) - self._away_angle + np.pi) % (2.0 * np.pi) - np.pi
        head_on = (np.abs(bearing) < TIE_BREAK_ANGLE) & self._valid & (np.hypot(di, dj) > 1e-9)
        return np.where(head_on, TIE_BREAK_ANGLE - bearing, 0.0)

    def points(self, points: np.ndarray) -> np.ndarray:
        """Linearization points for each obstacle, shape (n_points, n_obstacles, 3)."""
        turn = self.turns(points)
        if not turn.any():
            return np.repeat(points[:, None, :], self.spheres.count, axis=1)
        d, di, dj = self._plane(points)
        c, s = np.cos(turn), np.sin(turn)
        d[:, self._cols, self._i] = c * di - s * dj
        d[:, self._cols, self._j] = s * di + c * dj
        # Unturned points are returned bit for bit (not as (p - c) + c): callers test ``turned != p``.
        return np.where((turn != 0.0)[..., None], d + self.spheres.centers, points[:, None, :])


def tie_broken_points(points: np.ndarray, spheres: Spheres, goal: np.ndarray) -> np.ndarray:
    """Linearization points for each obstacle, shape (n_points, n_obstacles, 3): :meth:`TieBreak.points`."""
    return TieBreak(spheres, goal).points(points)


def linearize_barrier(points: np.ndarray, spheres: Spheres) -> tuple[np.ndarray, np.ndarray]:
    """First-order expansion ``H(p) ~ g . p + h0`` about per-obstacle points (n, o, 3).

    Returns ``g`` (n, o, 3) and ``h0`` (n, o). Since H is convex, ``g . p + h0 <= H(p)``
    for every p: enforcing the expansion of ``H(p_{k+1})`` is conservative.
    """
    d = points - spheres.centers
    g = 2.0 * d
    h0 = np.einsum("...i,...i->...", d, d) - spheres.radii**2 - np.einsum("...i,...i->...", g, points)
    return g, h0
