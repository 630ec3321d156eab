"""The MPC-CBF-DFL cascade (paper Fig. 2) as one thin stateful object.

At each MPC sample: ``z = Phi(xbar)`` from the state read out of MuJoCo and the
controller's own thrust states, then the MPC gives ``v`` (held over the sample).
At each physics step: the DFL law ``ubar = Abar^-1 (v - b)`` on the current
state, and the thrust double integrator ``zeta_ddot = U1`` advanced exactly over
the step (``U1`` held); MuJoCo receives the step's mean thrust.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .dfl import DFL, N_Z, Z_OUTPUT
from .dynamics import N_XBAR, ZETA, ZETA_DOT
from .mpc import OsqpMpc, Plan


def goal_state(position, yaw: float) -> np.ndarray:
    """``z_ref``: the goal position and yaw with every derivative zero (14,)."""
    z = np.zeros(N_Z)
    z[list(Z_OUTPUT)] = [*position, yaw]
    return z


def wrap_angle(a: float) -> float:
    """Angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class SampleResult:
    z: np.ndarray  # what the MPC read
    plan: Plan


class Cascade:
    """DFL + MPC: ``sample(x)`` at the MPC rate, ``actuation(x, h)`` at the physics rate."""

    def __init__(self, dfl: DFL, mpc: OsqpMpc, goal_position, goal_yaw: float, start_yaw: float):
        self.dfl, self.mpc = dfl, mpc
        # Yaw is tracked continuously: aim at the goal heading nearest the start heading.
        self.z_ref = goal_state(goal_position, start_yaw + wrap_angle(goal_yaw - start_yaw))
        self.goal = np.asarray(goal_position, dtype=float)
        self.xbar = np.zeros(N_XBAR)
        self.xbar[ZETA] = dfl.vehicle.hover_thrust  # start at hover thrust m g
        self._psi = start_yaw
        self.v = np.zeros(4)
        self._u = np.zeros(4)

    def _fill(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Write the plant state ``x`` (12,) into ``out`` (14,), yaw unwrapped near the last one."""
        out[0:5] = x[0:5]
        out[5] = self._psi + wrap_angle(x[5] - self._psi)
        out[6:9] = x[6:9]
        out[11:14] = x[9:12]
        return out

    def read(self, x: np.ndarray) -> np.ndarray:
        """``xbar`` from the plant state and the controller's thrust states (kept)."""
        xb = self._fill(x, self.xbar)
        self._psi = xb[5]
        return xb

    def Phi(self, x: np.ndarray) -> np.ndarray:
        """``z = Phi(xbar)`` of a plant state, without changing the controller's state."""
        return self.dfl.Phi(self._fill(x, self.xbar.copy()))

    def sample(self, x_measured: np.ndarray) -> SampleResult:
        """One MPC sample on the (possibly noisy) measured state: set the held ``v``."""
        z = self.Phi(x_measured)
        plan = self.mpc.solve(z, self.z_ref, self.goal)
        self.v = plan.v[0].copy()
        return SampleResult(z, plan)

    def actuation(self, x: np.ndarray, h: float) -> np.ndarray:
        """DFL law on the true state; advance the thrust states over a step of ``h`` s.

        Returns ``u = [mean thrust over the step, u2, u3, u4]`` (a reused buffer).
        """
        xb = self.read(x)
        ubar = self.dfl.held_law(xb, self.v, h)
        U1 = ubar[0]
        zeta, zeta_dot = xb[ZETA], xb[ZETA_DOT]
        u = self._u
        u[0] = zeta + 0.5 * h * zeta_dot + h * h / 6.0 * U1
        u[1:] = ubar[1:]
        xb[ZETA] = zeta + h * zeta_dot + 0.5 * h * h * U1
        xb[ZETA_DOT] = zeta_dot + h * U1
        return u
