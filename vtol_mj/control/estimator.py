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
"""

from __future__ import annotations

import numpy as np

from ..model.dfl import DFL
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


def sigma_points(x: np.ndarray, noisy: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """The symmetric unscented transform's ``2 n`` points ``x +- sqrt(n) sigma_j e_j`` (rows) for the ``n``
    entries ``noisy`` of ``x``."""
    n = len(noisy)
    points = np.repeat(x[None, :], 2 * n, axis=0)
    spread = np.sqrt(n) * sigma
    points[np.arange(n), noisy] += spread
    points[n + np.arange(n), noisy] -= spread
    return points


def moments(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the values ``y`` (2n, k) of :func:`sigma_points`, weights ``1 / 2n``."""
    mean = y.mean(axis=0)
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
        self.W = B @ np.diag(np.asarray(process_std, dtype=float) ** 2) @ B.T
        self.z: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def covariance(self, xbar: np.ndarray) -> np.ndarray:
        """Covariance (14, 14) of ``Phi`` at the measured ``xbar`` under the feedback noise, plus the
        :data:`RESOLUTION` floor."""
        _, R = moments(self.dfl.Phi_points(sigma_points(xbar, XBAR_OF_X, self._sigma_x)))  # unscented(Phi, ...)
        return R + RESOLUTION**2 * np.eye(len(R))

    def estimate(self, xbar_measured: np.ndarray, v_held: np.ndarray) -> np.ndarray:
        """The estimate of ``z`` at this sample from the measured ``xbar`` and the input held since
        the last sample."""
        y, R = self.dfl.Phi(xbar_measured), self.covariance(xbar_measured)
        if self.z is None or self.P is None:
            self.z, self.P = y, R
        else:
            z, P = kalman_predict(self.z, self.P, self.A, self.B, v_held, self.W)
            self.z, self.P = kalman_update(z, P, y[MEASURED], R[np.ix_(MEASURED, MEASURED)], MEASURED)
        return self.z.copy()
