"""Safety constraints on the linear-equivalent model: the barrier ``H`` and its uses.

``H(p) = ||p - c||^2 - r^2`` (eq. 100) for a sphere of centre ``c`` and radius
``r``; ``H >= 0`` is the safe set ``C``. Two constraints on a predicted path
``p_0 (measured), p_1, ..., p_N``:

* ``cbf`` (MPC-CBF, eq. 46): ``H(p_{k+1}) >= (1 - gamma) H(p_k)``, k = 0..N-1;
* ``ed``  (MPC-ED baseline): ``H(p_k) >= 0``, k = 1..N (``p_0`` is not a decision).

Both are written as ``margin >= 0`` with ``margin`` of shape (N, n_obstacles).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Safety = Literal["cbf", "ed"]
SAFETY_KINDS: tuple[str, ...] = ("cbf", "ed")

#: Head-on tie-break: a linearization point whose horizontal bearing from an obstacle
#: lies within this angle [rad] of the far side of the obstacle-goal line is turned
#: counterclockwise onto that angle, so a vehicle headed straight at an obstacle
#: passes it counterclockwise (seen from above) instead of stalling on the symmetric
#: saddle. Any linearization point gives a valid lower bound of the convex H.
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
    """``H(p)`` of eq. 100 for positions ``p`` (..., 3); returns (..., n_obstacles)."""
    diff = p[..., None, :] - spheres.centers
    return np.einsum("...oi,...oi->...o", diff, diff) - spheres.radii**2


def constraint_margin(path: np.ndarray, spheres: Spheres, safety: Safety, gamma: float) -> np.ndarray:
    """Exact safety margins of a path ``p_0..p_N`` (N+1, 3), shape (N, n_obstacles).

    ``cbf``: ``H(p_{k+1}) - (1 - gamma) H(p_k)``; ``ed``: ``H(p_{k+1})``.
    """
    H = barrier(path, spheres)
    if safety == "cbf":
        return H[1:] - (1.0 - gamma) * H[:-1]
    return H[1:]


def tie_broken_points(points: np.ndarray, spheres: Spheres, goal: np.ndarray) -> np.ndarray:
    """Linearization points for each obstacle, shape (n_points, n_obstacles, 3).

    A point lying (seen from above) within :data:`TIE_BREAK_ANGLE` of the ray
    from the obstacle away from the goal is rotated about the obstacle's
    vertical axis onto that angle, counterclockwise. Elsewhere the point is kept.
    """
    d = points[:, None, :] - spheres.centers  # (n, o, 3)
    away = spheres.centers[:, :2] - goal[:2]  # far side of the obstacle, seen from the goal
    bearing = np.arctan2(d[..., 1], d[..., 0]) - np.arctan2(away[:, 1], away[:, 0])
    bearing = (bearing + np.pi) % (2.0 * np.pi) - np.pi
    horizontal = np.hypot(d[..., 0], d[..., 1])
    valid = (horizontal > 1e-9) & (np.linalg.norm(away, axis=1) > 1e-9)
    turn = np.where(valid & (np.abs(bearing) < TIE_BREAK_ANGLE), TIE_BREAK_ANGLE - bearing, 0.0)
    c, s = np.cos(turn), np.sin(turn)
    out = d.copy()
    out[..., 0] = c * d[..., 0] - s * d[..., 1]
    out[..., 1] = s * d[..., 0] + c * d[..., 1]
    return out + spheres.centers


def linearize_barrier(points: np.ndarray, spheres: Spheres) -> tuple[np.ndarray, np.ndarray]:
    """First-order expansion ``H(p) ~ g . p + h0`` about per-obstacle points (n, o, 3).

    Returns ``g`` (n, o, 3) and ``h0`` (n, o). Since H is convex, ``g . p + h0 <= H(p)``
    for every p: enforcing the expansion of ``H(p_{k+1})`` is conservative.
    """
    d = points - spheres.centers
    g = 2.0 * d
    h0 = np.einsum("...i,...i->...", d, d) - spheres.radii**2 - np.einsum("...i,...i->...", g, points)
    return g, h0
