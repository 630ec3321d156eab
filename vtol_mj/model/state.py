"""The state layouts, by name: the plant's 12 states, the extended 14, and the linearizing ``z``.

::

    x    = [p (world, m), eta = (phi, theta, psi) ZYX Euler (rad), v (world, m/s), omega (body, rad/s)]
    xbar = [p, eta, v, zeta, zeta_dot, omega]        (dynamic extension: thrust zeta and its rate)
    z    = [x, x', x'', x''',  y, ..., y''',  z, ..., z''',  psi, psi']      (chains of r = (4, 4, 4, 2))

Every module reads these layouts through the names here; only :mod:`vtol_mj.sim.plant` knows
MuJoCo's ``qpos`` / ``qvel`` layout. How a MuJoCo pose becomes ``x`` and ``xbar`` (the one
quaternion-to-Euler map and yaw unwrap) is :mod:`vtol_mj.model.readout`.
"""

from __future__ import annotations

import numpy as np

#: Sizes: plant state, extended state, inputs (thrust and three torques; or v of the chains).
N_X, N_XBAR, N_U = 12, 14, 4

# -- the plant state x (12) --------------------------------------------------------------------
X_P, X_ETA, X_V, X_OMEGA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
#: Index of yaw psi (the same in x and xbar).
PSI = 5

# -- the extended state xbar (14) ----------------------------------------------------------------
P, ETA, V, ZETA, ZETA_DOT, OMEGA = slice(0, 3), slice(3, 6), slice(6, 9), 9, 10, slice(11, 14)
#: Where the 12 plant states sit in xbar (everything but the thrust states).
XBAR_OF_X = np.r_[0:9, 11:14]

# -- the linearizing coordinates z (14) and the chains' input v (4) ------------------------------
#: Vector relative degree of the outputs h = (x, y, z, psi) on the extended model.
RELATIVE_DEGREE = (4, 4, 4, 2)
#: Output h_i as an index into xbar: x, y, z, psi.
OUTPUT_INDEX = (0, 1, 2, 5)
N_Z = sum(RELATIVE_DEGREE)
N_V = len(RELATIVE_DEGREE)
#: Index in z of each output (z1, z5, z9, z13 in the paper's 1-based numbering).
Z_OUTPUT = tuple(int(i) for i in np.cumsum((0,) + RELATIVE_DEGREE[:-1]))
Z_POSITION = Z_OUTPUT[:3]
Z_YAW = Z_OUTPUT[3]
#: The x, y, z chains as (4, 3) indices into z: rows position, velocity, acceleration, jerk.
Z_CHAIN = np.array(Z_POSITION) + np.arange(4)[:, None]


def goal_state(position, yaw: float) -> np.ndarray:
    """``z_ref``: the goal position and yaw with every derivative zero (14,)."""
    z = np.zeros(N_Z)
    z[list(Z_OUTPUT)] = [*position, yaw]
    return z
