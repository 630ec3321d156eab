"""State estimation for the cascade: a Kalman filter on the linear-equivalent chain.

Under the DFL law the linearizing coordinates evolve exactly as the discretized chain between two
MPC samples, the input ``v`` held (the fast path's one-step prediction error is ~1e-5 on the paper's
task), so a Kalman filter on ``z`` is exact in its model:

.. math::
    z_{k+1} = A_d z_k + B_d v_k + w_k, \\quad w_k \\sim N(0, B_d \\Sigma_w B_d^T)

    y_k = \\Phi(\\bar x_k^{meas}) = z_k + e_k, \\quad \\bar x^{meas} = \\bar x + n_k, \\quad n_k \\sim N(0, \\Sigma_x)

``Sigma_x`` is the feedback noise of the 12 plant states (``[noise]``); the thrust states
``zeta, zeta_dot`` are the controller's own and exact. The covariance ``R_k`` of ``e_k`` is the
noise carried through ``Phi`` by the unscented transform (:func:`unscented_covariance`), not by
``Phi``'s Jacobian: at hover the z acceleration ``zeta cos(phi) cos(theta) / m - g`` depends on roll
and pitch only to second order, so the Jacobian calls it noise-free and a filter built on it
trusts it absolutely (measured on the paper's task at variance 0.05, 10 s: the Jacobian's filter
had 1.4-16x the raw measurement's RMS error on the accelerations and jerks, the unscented one
0.15-0.25x). ``Sigma_w = diag(process_std^2)`` stands for what the chain does not model (the
physics step, disturbances), as an unmodelled snap [m/s^4] and yaw acceleration [rad/s^2] held over
the sample. The filter starts at the first measurement with
its covariance.
"""

from __future__ import annotations

import numpy as np

from ..model.dfl import DFL
from ..model.state import XBAR_OF_X


def kalman_predict(z: np.ndarray, P: np.ndarray, A: np.ndarray, B: np.ndarray, v: np.ndarray, W: np.ndarray):
    """Time update: ``z <- A z + B v``, ``P <- A P A' + W``."""
    return A @ z + B @ v, A @ P @ A.T + W


def kalman_update(z: np.ndarray, P: np.ndarray, y: np.ndarray, R: np.ndarray):
    """Measurement update of ``y = z + noise(R)``: gain ``K = P (P + R)^-1``, ``z <- z + K (y - z)``,
    ``P <- (I - K) P (I - K)' + K R K'`` (Joseph form: symmetric and positive under rounding)."""
    K = np.linalg.solve((P + R).T, P.T).T
    I_K = np.eye(len(z)) - K
    return z + K @ (y - z), I_K @ P @ I_K.T + K @ R @ K.T


def unscented_covariance(f, x: np.ndarray, noisy: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Covariance of ``f(x + n)`` for independent noise ``n`` of standard deviations ``sigma`` on the
    entries ``noisy`` of ``x``: the symmetric unscented transform, points ``x +- sqrt(n) sigma_j e_j``,
    weights ``1 / 2n`` (exact for a quadratic ``f``'s covariance up to the fourth moments)."""
    n = len(noisy)
    points = np.repeat(x[None, :], 2 * n, axis=0)
    spread = np.sqrt(n) * sigma
    points[np.arange(n), noisy] += spread
    points[n + np.arange(n), noisy] -= spread
    y = np.array([f(p) for p in points])
    d = y - y.mean(axis=0)
    return d.T @ d / (2 * n)


class ChainKalman:
    """The Kalman filter of the module docstring, one step per MPC sample (:meth:`estimate`)."""

    def __init__(self, dfl: DFL, A: np.ndarray, B: np.ndarray, noise_variances: np.ndarray, process_std: np.ndarray):
        self.dfl, self.A, self.B = dfl, A, B
        self._sigma_x = np.sqrt(np.asarray(noise_variances, dtype=float))
        self.W = B @ np.diag(np.asarray(process_std, dtype=float) ** 2) @ B.T
        self.z: np.ndarray | None = None
        self.P: np.ndarray | None = None

    def measurement_covariance(self, xbar: np.ndarray) -> np.ndarray:
        """``R`` (14, 14): the noise of the 12 plant states carried through ``Phi`` at ``xbar``."""
        return unscented_covariance(self.dfl.Phi, xbar, XBAR_OF_X, self._sigma_x)

    def estimate(self, xbar_measured: np.ndarray, v_held: np.ndarray) -> np.ndarray:
        """The estimate of ``z`` at this sample from the measured ``xbar`` and the input held since
        the last sample."""
        y = self.dfl.Phi(xbar_measured)
        R = self.measurement_covariance(xbar_measured)
        if self.z is None or self.P is None:
            self.z, self.P = y, R
        else:
            z, P = kalman_predict(self.z, self.P, self.A, self.B, v_held, self.W)
            self.z, self.P = kalman_update(z, P, y, R)
        return self.z.copy()
