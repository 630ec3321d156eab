"""How the controller reads the plant: MuJoCo's pose to ``x``, and ``x`` to ``xbar``.

Defined once, as CasADi expressions, and used three ways: compiled for Python callers
(:func:`pose_to_state`, :func:`unwrap`, :meth:`Readout.extend`), inside the physics-rate law of
:class:`~vtol_mj.model.dfl.DFL` (whose generated C the compiled inner loop runs), and so inside
the C loop itself — one quaternion-to-Euler map and one yaw unwrap wherever they run.

* ZYX Euler angles of a unit quaternion ``q = (w, x, y, z)`` (MuJoCo's order)::

      phi   = atan2(2 (w x + y z), 1 - 2 (x^2 + y^2))
      theta = asin(clip(2 (w y - z x), -1, 1))
      psi   = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))

* the centre of mass ``c`` (body frame) of a body at ``(p, q)`` moving at ``(v, omega)`` (MuJoCo's
  free joint: ``p, v`` of the body frame's origin, in world axes; ``omega`` in body axes)::

      p_c = p + R(q) c,      v_c = v + R(q) (omega x c)

  with ``R(q)`` the rotation matrix of the unit quaternion (:func:`rotation_of_quaternion`);

* yaw unwrapping: ``unwrap(psi, near) = near + wrap(psi - near)`` with ``wrap(a)`` in
  [-pi, pi) (Python's float ``%``: ``fmod``, plus ``2 pi`` where negative).
"""

from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np

from .codegen import compile_function
from .state import N_X, N_XBAR, PSI, XBAR_OF_X, ZETA, ZETA_DOT

TWO_PI = 2.0 * math.pi


def euler_zyx(q: ca.SX) -> ca.SX:
    """ZYX Euler angles (phi, theta, psi) of the unit quaternion ``q = (w, x, y, z)``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    s = 2.0 * (w * y - z * x)
    return ca.vertcat(
        ca.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
        ca.asin(ca.fmin(ca.fmax(s, -1.0), 1.0)),
        ca.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)),
    )


def rotation_of_quaternion(q: ca.SX) -> ca.SX:
    """Body-to-world rotation matrix of the unit quaternion ``q = (w, x, y, z)``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def wrap(a: ca.SX) -> ca.SX:
    """``a`` wrapped into [-pi, pi) as Python's ``(a + pi) % (2 pi) - pi``."""
    r = ca.fmod(a + math.pi, TWO_PI)
    return ca.if_else(r < 0.0, r + TWO_PI, r) - math.pi


def unwrap_sx(angle: ca.SX, near: ca.SX) -> ca.SX:
    """The angle equal to ``angle`` modulo 2 pi nearest ``near`` (continuous yaw tracking)."""
    return near + wrap(angle - near)


def state_of_pose(pose: ca.SX, qvel: ca.SX, com=(0.0, 0.0, 0.0)) -> ca.SX:
    """``x`` (12) of the centre of mass at body-frame offset ``com``, from a free joint's ``qpos``
    (p, quaternion) and ``qvel`` (world v, body omega). ``com = 0``: the body origin itself."""
    p, v, omega = pose[0:3], qvel[0:3], qvel[3:6]
    if any(com):
        R, c = rotation_of_quaternion(pose[3:7]), ca.DM(com)
        p, v = p + ca.mtimes(R, c), v + ca.mtimes(R, ca.cross(omega, c))
    return ca.vertcat(p, euler_zyx(pose[3:7]), v, omega)


def extend(x: ca.SX, xbar_prev: ca.SX) -> ca.SX:
    """``xbar`` (14): the plant state ``x`` with yaw unwrapped near ``xbar_prev``'s and the thrust
    states ``zeta, zeta_dot`` (the controller's own) carried over from ``xbar_prev``."""
    out: list[ca.SX] = [xbar_prev[ZETA]] * N_XBAR
    for i, j in enumerate(XBAR_OF_X):
        out[j] = unwrap_sx(x[i], xbar_prev[i]) if i == PSI else x[i]
    out[ZETA], out[ZETA_DOT] = xbar_prev[ZETA], xbar_prev[ZETA_DOT]
    return ca.vertcat(*out)


@lru_cache(maxsize=1)
def _compiled():
    x, xbar = ca.SX.sym("x", N_X), ca.SX.sym("xbar", N_XBAR)
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    return (
        compile_function(ca.Function("vtol_extend", [x, xbar], [extend(x, xbar)])),
        compile_function(ca.Function("vtol_unwrap", [a, b], [unwrap_sx(a, b)])),
    )


@lru_cache(maxsize=8)
def _state_of_pose(com: tuple[float, float, float]):
    pose, qvel = ca.SX.sym("pose", 7), ca.SX.sym("qvel", 6)
    fn = ca.Function("vtol_state_of_pose", [pose, qvel], [state_of_pose(pose, qvel, com)])
    return compile_function(fn), fn


def pose_to_state(pose: np.ndarray, qvel: np.ndarray, com=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``x`` (12,) of the centre of mass at ``com`` from a pose (7: p, quaternion w x y z) and
    free-joint velocity (6); a new array."""
    return _state_of_pose(tuple(float(c) for c in com))[0](pose, qvel).copy()


def com_positions(poses: np.ndarray, com=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Centre-of-mass positions (m, 3) of body poses (m, 7): ``p + R(q) c``, by :func:`state_of_pose`."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 7)
    if not any(com) or len(poses) == 0:
        return poses[:, :3].copy()
    fn = _state_of_pose(tuple(float(c) for c in com))[1]
    return np.asarray(fn.map(len(poses))(poses.T, np.zeros((6, len(poses)))))[:3].T


def extend_state(x: np.ndarray, xbar_prev: np.ndarray) -> np.ndarray:
    """``xbar`` (14,) from ``x`` and the previous ``xbar`` (see :func:`extend`); a new array."""
    return _compiled()[0](x, xbar_prev).copy()


def unwrap(angle: float, near: float) -> float:
    """The angle equal to ``angle`` modulo 2 pi nearest ``near``."""
    return float(_compiled()[1](angle, near)[0])
