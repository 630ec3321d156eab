"""State estimation for the cascade: a Kalman filter on the linear-equivalent chain.

Under the DFL law the linearizing coordinates evolve exactly as the discretized chain between two
MPC samples, the input ``v`` held (the fast path's one-step prediction error is ~1e-5 on the paper's
task), so a Kalman filter on ``z`` is exact in its model:

.. math::
    z_{k+1} = A_d z_k + B_d v_k + w_k, \\quad w_k \\sim N(0, B_d \\Sigma_w B_d^T)

    y_k = S\\, \\Phi(\\bar x_k + n_k), \\quad n_k \\sim N(0, \\Sigma_x) \\text{ on the 12 plant states}

``S`` selects the coordinates the filter reads (:data:`MEASURED`): the position and velocity of
the x, y, z chains, the yaw and the yaw rate — nearly linear in the noise. The accelerations and
jerks it infers through the chain from the known input: measured through the noisy attitude and
body rates they carry non-Gaussian noise (products of noises; at hover the z acceleration
``zeta cos(phi) cos(theta) / m - g`` depends on roll and pitch only to second order), and a filter
that reads them did worse than none on the paper's task (variance 0.05, 10 s: 1.4-16x the raw
measurement's RMS error on accelerations and jerks with the Jacobian's ``R``, 0.5-3x the raw error
on the z chain with the unscented one; reading positions and velocities only: 0.1-0.4x everywhere).

``R`` is the covariance of ``S Phi(xbar + n)`` by the unscented transform (:func:`unscented`) at the
measured state; ``Sigma_x`` is the feedback noise of ``[noise]``; the thrust states ``zeta,
zeta_dot`` are the controller's own and exact. ``Sigma_w = diag(process_std^2)`` stands for what
the chain does not model (the physics step, disturbances), as an unmodelled snap [m/s^4] and yaw
acceleration [rad/s^2] held over the sample. The filter starts at the first measurement's ``Phi``
with its full unscented covariance.

**Chance constraint** (``controller.tightening = "covariance"``, :class:`CovarianceTightening`): the filter's
posterior covariance ``P`` of ``z``, propagated ``k`` stages along the chain with the filter's process noise
(:func:`propagated_position_covariance`), bounds the error of the position predicted ``k`` samples ahead; each
constrained radius at stage ``k`` grows by ``q(1 - risk) sqrt(lambda_max(P_pos,k))`` (:func:`chance_margin`), so that
the true position stays out of the sphere with probability at least ``1 - risk`` per obstacle and stage, the margin
shrinking as the estimate settles.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtri

from ..model.dfl import DFL
from ..model.safety import Spheres
from ..model.state import XBAR_OF_X, Z_POSITION, Z_YAW

#: The coordinates of z the filter reads: position and velocity of each chain, yaw and yaw rate.
MEASURED = np.array(sorted([i for p in Z_POSITION for i in (p, p + 1)] + [Z_YAW, Z_YAW + 1]))
#: Standard deviation of a measured coordinate even without feedback noise (m, m/s; rad, rad/s):
#: keeps ``R`` invertible, so that on noise-free feedback the filter follows the measurement.
RESOLUTION = 1e-6


def kalman_predict(z: np.ndarray, P: np.ndarray, A: np.ndarray, B: np.ndarray, v: np.ndarray, W: np.ndarray):
    """Time update: ``z <- A z + B v``, ``P <- A P A' + W``."""
    return A @ z + B @ v, A @ P @ A.T + W


def kalman_update(z: np.ndarray, P: np.ndarray, y: np.ndarray, R: np.ndarray, rows: np.ndarray):
    """Measurement update of ``y = z[rows] + noise(R)``: ``K = P S' (S P S' + R)^-1``,
    ``z <- z + K (y - S z)``, ``P <- (I - K S) P (I - K S)' + K R K'`` (Joseph form: symmetric and
    positive under rounding)."""
    PS = P[:, rows]
    K = np.linalg.solve(PS[rows] + R, PS.T).T
    I_KS = np.eye(len(z))
    I_KS[:, rows] -= K
    return z + K @ (y - z[rows]), I_KS @ P @ I_KS.T + K @ R @ K.T


class SigmaPoints:
    """The symmetric unscented transform's ``2 n`` points ``x +- sqrt(n) sigma_j e_j`` (rows) for the ``n``
    entries ``noisy`` of ``x``, their offsets made once (:meth:`at` for each ``x``)."""

    def __init__(self, noisy: np.ndarray, sigma: np.ndarray):
        n = len(noisy)
        spread = np.sqrt(n) * np.asarray(sigma, dtype=float)
        self._rows, self._cols = np.arange(2 * n), np.concatenate([noisy, noisy])
        self._offsets = np.concatenate([spread, -spread])  # x - s is x + (-s), exactly

    def at(self, x: np.ndarray) -> np.ndarray:
        points = np.repeat(x[None, :], len(self._rows), axis=0)
        points[self._rows, self._cols] += self._offsets
        return points


def sigma_points(x: np.ndarray, noisy: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """The symmetric unscented transform's ``2 n`` points ``x +- sqrt(n) sigma_j e_j`` (rows) for the ``n``
    entries ``noisy`` of ``x`` (:class:`SigmaPoints`)."""
    return SigmaPoints(noisy, sigma).at(x)


def moments(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the values ``y`` (2n, k) of :func:`sigma_points`, weights ``1 / 2n``."""
    mean = np.add.reduce(y, axis=0) / len(y)  # what y.mean(axis=0) computes, without its dispatch
    d = y - mean
    return mean, d.T @ d / len(y)


def unscented(f, x: np.ndarray, noisy: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of ``f(x + n)`` for independent noise ``n`` of standard deviations ``sigma``
    on the entries ``noisy`` of ``x``: the symmetric unscented transform, points
    ``x +- sqrt(n) sigma_j e_j``, weights ``1 / 2n`` (the mean exact for a quadratic ``f``)."""
    return moments(np.array([f(p) for p in sigma_points(x, noisy, sigma)]))


class ChainKalman:
    """The Kalman filter of the module docstring, one step per MPC sample (:meth:`estimate`)."""

    def __init__(self, dfl: DFL, A: np.ndarray, B: np.ndarray, noise_variances: np.ndarray, process_std: np.ndarray):
        self.dfl, self.A, self.B = dfl, A, B
        self._sigma_x = np.sqrt(np.asarray(noise_variances, dtype=float))
        self._points = SigmaPoints(XBAR_OF_X, self._sigma_x)
        self._floor = RESOLUTION**2 * np.eye(len(A))
        self._measured = np.ix_(MEASURED, MEASURED)
        self.W = B @ np.diag(np.asarray(process_std, dtype=float) ** 2) @ B.T
        self.z: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def covariance(self, xbar: np.ndarray) -> np.ndarray:
        """Covariance (14, 14) of ``Phi`` at the measured ``xbar`` under the feedback noise, plus the
        :data:`RESOLUTION` floor."""
        _, R = moments(self.dfl.Phi_points(self._points.at(xbar)))  # unscented(Phi, ...)
        return R + self._floor

    def estimate(self, xbar_measured: np.ndarray, v_held: np.ndarray) -> np.ndarray:
        """The estimate of ``z`` at this sample from the measured ``xbar`` and the input held since
        the last sample."""
        y, R = self.dfl.Phi(xbar_measured), self.covariance(xbar_measured)
        if self.z is None or self.P is None:
            self.z, self.P = y, R
        else:
            z, P = kalman_predict(self.z, self.P, self.A, self.B, v_held, self.W)
            self.z, self.P = kalman_update(z, P, y[MEASURED], R[self._measured], MEASURED)
        return self.z.copy()


def propagated_position_covariance(P: np.ndarray, A: np.ndarray, W: np.ndarray, N: int) -> np.ndarray:
    """The position blocks ``P_pos,k`` (N+1, 3, 3) of the filter's covariance propagated ``k = 0..N`` stages
    along the chain: ``P_0 = P``, ``P_{k+1} = A P_k A' + W`` (the time update of :func:`kalman_predict`, no
    measurement): the covariance of the error of the open-loop prediction ``k`` samples ahead."""
    pos = list(Z_POSITION)
    out = np.empty((N + 1, 3, 3))
    Pk = P
    for k in range(N + 1):
        out[k] = Pk[np.ix_(pos, pos)]
        if k < N:
            Pk = A @ Pk @ A.T + W
    return out


def chance_margin(P_pos: np.ndarray, risk: float, normal: np.ndarray | None = None) -> np.ndarray:
    """The chance-constraint margin ``q(1 - risk) sqrt(n' P_pos n)`` [m] of position covariances ``P_pos`` (..., 3, 3).

    ``q`` is the one-sided Gaussian quantile, ``scipy.stats.norm.ppf(1 - risk)`` (evaluated as
    ``scipy.special.ndtri``, the function it calls, without its argument checks). For a Gaussian position error
    ``e ~ N(0, P_pos)`` and a unit direction ``n``, ``Pr(n . e > margin) = risk``. Given ``normal`` (..., 3, unit
    vectors), that directional margin; without it, the direction-free bound ``q sqrt(lambda_max(P_pos))`` (``n' P n
    <= lambda_max`` for every unit ``n``: at least the directional margin, so ``Pr <= risk`` in every direction).

    Keeping an estimated position ``p_hat`` at ``|p_hat - c| >= r + margin`` then keeps the true position out of the
    sphere ``(c, r)`` with probability at least ``1 - risk``: the sphere lies in the half-space ``n . (p - c) < r``,
    ``n`` the unit normal from ``c`` to ``p_hat``, and a true position in it has ``n . (p_hat - p) > margin``.
    """
    q = float(ndtri(1.0 - risk))
    if normal is None:
        spread = np.linalg.eigvalsh(P_pos)[..., -1]
    else:
        spread = np.einsum("...i,...ij,...j->...", normal, P_pos, normal)
    return q * np.sqrt(np.maximum(spread, 0.0))


class CovarianceTightening:
    """The chance constraint of ``controller.tightening = "covariance"``: at each sample the constrained radius of
    every obstacle at stage ``k`` grows by ``q(1 - risk) sqrt(lambda_max(P_pos,k))`` (:func:`chance_margin` of
    :func:`propagated_position_covariance` of the filter's posterior ``P``), stages ``0..N``. With ``propagate``
    off (``controller.propagate = false``), every stage grows by stage 0's margin, the posterior's own: the bound
    of the position each sample will *measure* then, rather than of the open-loop prediction."""

    def __init__(self, estimator: ChainKalman, horizon: int, risk: float, propagate: bool = True):
        self.estimator, self.N, self.risk, self.propagate = estimator, horizon, risk, propagate

    def margins(self) -> np.ndarray:
        """The margins (N+1,) [m] of the filter's current posterior (zeros before its first estimate)."""
        kf = self.estimator
        if kf.P is None:
            return np.zeros(self.N + 1)
        P_pos = propagated_position_covariance(kf.P, kf.A, kf.W, self.N if self.propagate else 0)
        return np.broadcast_to(chance_margin(P_pos, self.risk), (self.N + 1,))

    def spheres(self, base: Spheres) -> Spheres:
        """``base`` (static) stage-wise over stages 0..N, each stage's radii grown by its margin."""
        staged = base.staged(self.N)
        return Spheres(staged.centers, staged.radii + self.margins()[:, None])
