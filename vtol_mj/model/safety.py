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

**Static or stage-wise spheres.** :class:`Spheres` holds either one set of spheres for the whole horizon
(centres (o, 3), radii (o,)) or one set per stage ``k = 0..N`` of a plan made at time ``t`` (centres
(N+1, o, 3), radii (N+1, o): stage ``k`` at time ``t_k = t + k delta``; moving obstacles, radii that
change). With stage-wise spheres the barrier is time-varying and every function here evaluates stage ``k``
against stage ``k``'s spheres::

    H(p_k, t_k) = ||p_k - c_k||^2 - r_k^2
    cbf:  H(p_{k+1}, t_{k+1}) >= (1 - gamma) H(p_k, t_k)          ed:  H(p_{k+1}, t_{k+1}) >= 0

Static spheres are the special case ``c_k = c``, ``r_k = r`` and are computed exactly as before (no
broadcast: the same operations, bit for bit). Beyond its last stage a stage-wise set is extended at
constant velocity (centres) and constant radius (:meth:`Spheres.window`): what a check over a longer path
(the fallback chain's braking) assumes.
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
    """Obstacles as the constraint sees them [m]: static, centres (o, 3) and radii (o,), or stage-wise over a
    horizon, centres (S, o, 3) and radii (S, o) for stages ``k = 0..S-1`` (module docstring)."""

    centers: np.ndarray
    radii: np.ndarray

    @property
    def count(self) -> int:
        """The number of obstacles ``o`` (either form)."""
        return int(np.shape(self.radii)[-1])

    @property
    def is_staged(self) -> bool:
        """Whether the spheres are stage-wise (radii (S, o)) rather than static (radii (o,))."""
        return np.ndim(self.radii) == 2

    def staged(self, N: int) -> Spheres:
        """The stage-wise form over stages ``0..N`` (centres (N+1, o, 3), radii (N+1, o)): static spheres
        broadcast to every stage, stage-wise ones cut or extended (:meth:`window`)."""
        if not self.is_staged:
            return Spheres(np.repeat(self.centers[None], N + 1, axis=0), np.repeat(self.radii[None], N + 1, axis=0))
        return self.window(0, N + 1)

    def at(self, k: int) -> Spheres:
        """The static spheres of stage ``k`` (static spheres: themselves; past the last stage: extended)."""
        if not self.is_staged:
            return self
        w = self.window(k, k + 1)
        return Spheres(w.centers[0], w.radii[0])

    def window(self, start: int, stop: int) -> Spheres:
        """Stages ``start..stop-1`` as a stage-wise set (static spheres: themselves, the same object).

        Stages past the last one ``L`` are extended at constant velocity and radius:
        ``c_k = c_L + (k - L) (c_L - c_{L-1})``, ``r_k = r_L`` (a single stage is held)."""
        if not self.is_staged:
            return self
        last = len(self.radii) - 1
        if stop - 1 <= last:
            return Spheres(self.centers[start:stop], self.radii[start:stop])
        k = np.arange(start, stop)
        beyond = np.maximum(k - last, 0)[:, None, None]
        rate = self.centers[last] - self.centers[last - 1] if last >= 1 else np.zeros_like(self.centers[last])
        held = np.minimum(k, last)
        return Spheres(self.centers[held] + beyond * rate, self.radii[held])

    def row_radii(self, rows: int) -> np.ndarray:
        """The radius that scales each of ``rows`` safety rows (:func:`scaled_margin`): row ``k`` constrains
        ``p_{k+1}``, so stage ``k+1``'s radius, (rows, o); static spheres: their radii (o,)."""
        return self.window(1, rows + 1).radii

    def same_centers(self, other: Spheres | None) -> bool:
        """Whether ``other`` has these centres: the same object, or centres of equal shape and values (what the
        head-on tie-break depends on, :class:`TieBreak`)."""
        if other is self:
            return True
        return (
            other is not None
            and np.shape(other.centers) == np.shape(self.centers)
            and np.array_equal(other.centers, self.centers)
        )


def barrier(p: np.ndarray, spheres: Spheres) -> np.ndarray:
    """``H(p) = ||p - c||^2 - r^2`` (eq. 100) for positions ``p`` (..., 3); returns (..., n_obstacles).

    Stage-wise spheres (S stages): ``p`` (S, 3), stage ``k``'s position, gives ``H(p_k, t_k) = ||p_k - c_k||^2
    - r_k^2`` (S, o) (more generally ``p`` (..., S, 3) broadcasts against the stages). ``p`` may be an object
    array of CasADi symbols, and the spheres' arrays too: the result is then the symbolic ``H``.
    """
    diff = p[..., None, :] - spheres.centers
    return np.einsum("...oi,...oi->...o", diff, diff) - spheres.radii**2


def condition(H_next, H_now, safety: Safety, gamma: float):
    """The safety condition as a margin ``>= 0`` from ``H(p_{k+1})`` and ``H(p_k)``.

    ``cbf`` (eq. 46, the discrete-time CBF): ``H(p_{k+1}) - (1 - gamma) H(p_k)``;
    ``ed`` (the Euclidean-distance baseline): ``H(p_{k+1})``. Numbers, arrays or CasADi symbols. With
    stage-wise spheres, ``H(p_{k+1}, t_{k+1})`` and ``H(p_k, t_k)``: each barrier at its own stage's spheres.
    """
    return H_next - (1.0 - gamma) * H_now if safety == "cbf" else H_next


def scaled_margin(margin, radius):
    """A safety margin [m^2] in metres, as the solvers pose their rows: ``margin / (2 r)``.

    At the sphere, ``H = (|p - c| - r)(|p - c| + r) ~ 2 r (|p - c| - r)``: the scaled row reads as a
    distance beyond it, the unit of a row's slack. ``margin`` (..., n_obstacles) with ``radius`` the
    radii (n_obstacles,) — or stage-wise, (N, n_obstacles), row ``k`` scaled by stage ``k+1``'s radius
    (:meth:`Spheres.row_radii`) — or one obstacle's margin with its radius; numbers, arrays or CasADi symbols.
    """
    return margin / (2.0 * radius)


def constraint_margin(path: np.ndarray, spheres: Spheres, safety: Safety, gamma: float) -> np.ndarray:
    """Exact safety margins of a path ``p_0..p_N`` (N+1, 3), shape (N, n_obstacles): :func:`condition`
    of :func:`barrier` at consecutive stages (stage-wise spheres: stage ``k`` of the path against stage ``k``,
    :meth:`Spheres.window` ``(0, N+1)``)."""
    H = barrier(path, spheres.window(0, len(path)))
    return condition(H[1:], H[:-1], safety, gamma)


def tie_break_plane(spheres: Spheres, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plane of each obstacle's head-on tie-break: in-plane axes ``(i, j)`` (o,) each (stage-wise
    spheres: (S, o), per stage), ``e_i x e_j`` the turn axis.

    ``(x, y)`` about world z; ``(z, x)`` about world y where the goal lies straight above or below the
    obstacle: ``|away_xy| <= 1e-9 |away|``, ``away = c - goal`` (``c = c_k`` at stage ``k``).
    """
    away = spheres.centers - goal
    vertical = np.hypot(away[..., 0], away[..., 1]) <= 1e-9 * np.maximum(np.linalg.norm(away, axis=-1), 1e-300)
    return np.where(vertical, 2, 0), np.where(vertical, 0, 1)


class TieBreak:
    """The head-on tie-break of one goal's obstacles, its goal-dependent part computed once.

    In the plane normal to the turn axis (world z, or world y for a goal straight above or
    below the obstacle), a point within :data:`TIE_BREAK_ANGLE` of the ray from the obstacle
    away from the goal is rotated about the axis through the obstacle's centre onto that angle,
    in the positive sense. Elsewhere the point is kept exactly.

    Stage-wise spheres of ``S`` stages: the points given to :meth:`turns` and :meth:`points` are one per stage
    (``S`` of them), point ``k`` turned about stage ``k``'s centre (``c_k``, its plane from ``c_k - goal``).
    """

    def __init__(self, spheres: Spheres, goal: np.ndarray):
        self.spheres, self.goal = spheres, np.array(goal, dtype=float)
        away = spheres.centers - self.goal  # (o, 3) or (S, o, 3): the far side of the obstacle, seen from the goal
        far = np.linalg.norm(away, axis=-1)
        self._cols = np.arange(spheres.count)
        self._i, self._j = tie_break_plane(spheres, self.goal)
        a_i, a_j = _axis(away, self._i), _axis(away, self._j)
        self._away_angle = np.arctan2(a_j, a_i)
        self._valid = far > 1e-9
        # The far ray's in-plane direction, scaled so that the test below is cos(bearing) > cos(angle);
        # slightly widened, so that the exact test on the angles decides at the edge.
        planar = np.maximum(np.hypot(a_i, a_j), 1e-300)
        self._away_i, self._away_j = a_i / planar, a_j / planar
        self._cos_angle = np.cos(TIE_BREAK_ANGLE) * (1.0 - 1e-9)
        # One plane for every obstacle and stage (the goal straight above none of them, or above all): the in-plane
        # coordinates are two columns of the offsets, sliced instead of gathered (and copied: contiguous, as the
        # gather's are, so that NumPy's loops, whose SIMD paths serve contiguous arrays, see what they always saw;
        # never views: points() writes d).
        flat_i, flat_j = np.ravel(self._i), np.ravel(self._j)
        first = (int(flat_i[0]), int(flat_j[0])) if flat_i.size else (0, 1)  # no obstacle: any two columns
        self._axes = first if np.all(flat_i == first[0]) and np.all(flat_j == first[1]) else None

    def _plane(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = points[:, None, :] - self.spheres.centers  # (n, o, 3)
        if self._axes is not None:
            return d, d[..., self._axes[0]].copy(), d[..., self._axes[1]].copy()
        rows = np.arange(len(points))[:, None]
        return d, d[rows, self._cols, self._i], d[rows, self._cols, self._j]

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
        rows = np.arange(len(points))[:, None]
        d[rows, self._cols, self._i] = c * di - s * dj
        d[rows, self._cols, self._j] = s * di + c * dj
        # Unturned points are returned bit for bit (not as (p - c) + c): callers test ``turned != p``.
        return np.where((turn != 0.0)[..., None], d + self.spheres.centers, points[:, None, :])


def _axis(a: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``a[..., j, axis_j]``: of each obstacle's vector (..., o, 3) the coordinate ``axis`` (o,) or (..., o)."""
    return np.take_along_axis(a, np.broadcast_to(axis, a.shape[:-1])[..., None], axis=-1)[..., 0]


def tie_broken_points(points: np.ndarray, spheres: Spheres, goal: np.ndarray) -> np.ndarray:
    """Linearization points for each obstacle, shape (n_points, n_obstacles, 3): :meth:`TieBreak.points`."""
    return TieBreak(spheres, goal).points(points)


def linearize_barrier(points: np.ndarray, spheres: Spheres) -> tuple[np.ndarray, np.ndarray]:
    """First-order expansion ``H(p) ~ g . p + h0`` about per-obstacle points (n, o, 3).

    Returns ``g`` (n, o, 3) and ``h0`` (n, o). Since H is convex, ``g . p + h0 <= H(p)``
    for every p: enforcing the expansion of ``H(p_{k+1})`` is conservative. Stage-wise spheres of ``n``
    stages: point ``k`` is expanded against stage ``k``'s sphere, ``g = 2 (p_bar_k - c_k)``,
    ``h0 = |p_bar_k - c_k|^2 - r_k^2 - g . p_bar_k``.
    """
    d = points - spheres.centers
    g = 2.0 * d
    h0 = np.einsum("...i,...i->...", d, d) - spheres.radii**2 - np.einsum("...i,...i->...", g, points)
    return g, h0
