"""The MPC-CBF-DFL cascade (paper Fig. 2), and the NMPC baseline, as thin stateful objects.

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

from .dfl import DFL, N_Z, Z_OUTPUT, Z_POSITION, Z_YAW
from .dynamics import N_XBAR, ZETA, ZETA_DOT
from .mpc import Plan, terminal_cbf_holds
from .nmpc import Nmpc, NmpcPlan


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
    z: np.ndarray  # what the MPC read (for nmpc: Phi of the measured state, for the log)
    plan: Plan | NmpcPlan


class _Controller:
    """What every controller shares: the goal, the yaw unwrapping, the extended state it reports."""

    def __init__(self, dfl: DFL, goal_position, goal_yaw: float, start_yaw: float):
        self.dfl = dfl
        # Yaw is tracked continuously: aim at the goal heading nearest the start heading.
        self.z_ref = goal_state(goal_position, start_yaw + wrap_angle(goal_yaw - start_yaw))
        self.goal = np.asarray(goal_position, dtype=float)
        self.xbar = np.zeros(N_XBAR)
        self.xbar[ZETA] = dfl.vehicle.hover_thrust  # start at hover thrust m g
        self._psi = start_yaw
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

    def sync_yaw(self) -> None:
        """Continue the yaw unwrapping from ``xbar`` (after ``xbar`` was advanced outside, in C)."""
        self._psi = self.xbar[5]

    def Phi(self, x: np.ndarray) -> np.ndarray:
        """``z = Phi(xbar)`` of a plant state, without changing the controller's state."""
        return self.dfl.Phi(self._fill(x, self.xbar.copy()))


class Cascade(_Controller):
    """DFL + MPC: ``sample(x)`` at the MPC rate, ``actuation(x, h)`` at the physics rate.

    ``mpc`` is any backend with ``solve(z0, z_ref, goal) -> Plan`` and ``problem``.
    """

    def __init__(self, dfl: DFL, mpc, goal_position, goal_yaw: float, start_yaw: float):
        super().__init__(dfl, goal_position, goal_yaw, start_yaw)
        self.mpc = mpc
        self.v = np.zeros(4)
        self._z_pred: np.ndarray | None = None

    def sample(self, x_measured: np.ndarray) -> SampleResult:
        """One MPC sample on the (possibly noisy) measured state: set the held ``v``."""
        z = self.Phi(x_measured)
        plan = self.mpc.solve(z, self.z_ref, self.goal)
        self.v = plan.v[0].copy()
        self._z_pred = plan.z[1]
        return SampleResult(z, plan)

    def prediction_error(self, xbar: np.ndarray) -> float:
        """``|z_pred(k|k-1) - Phi(xbar_k)|_inf``: how far the plant left the linear model."""
        return float(np.max(np.abs(self.dfl.Phi(xbar) - self._z_pred)))

    def terminal_cbf(self, plan: Plan) -> bool:
        """Theorem 1's terminal CBF condition at the plan's last state."""
        return terminal_cbf_holds(self.mpc.problem, plan.z[-1], self.z_ref)

    @staticmethod
    def plan_positions(plan: Plan) -> np.ndarray:
        return plan.z[:, list(Z_POSITION)]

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


class Direct(_Controller):
    """The ``nmpc`` baseline: NMPC on the rigid body sets the actuators, held over the sample.

    No DFL in the loop; the reported ``xbar`` carries the held thrust as ``zeta`` (``zeta_dot``
    = 0) and ``v`` is NaN. The prediction error is that of the NMPC's own model on the 12 states.
    """

    def __init__(self, dfl: DFL, mpc: Nmpc, goal_position, goal_yaw: float, start_yaw: float):
        super().__init__(dfl, goal_position, goal_yaw, start_yaw)
        self.mpc = mpc
        self.v = np.full(4, np.nan)
        self._u[:] = [dfl.vehicle.hover_thrust, 0.0, 0.0, 0.0]
        self._x_pred: np.ndarray | None = None

    def read(self, x: np.ndarray) -> np.ndarray:
        xb = super().read(x)
        xb[ZETA], xb[ZETA_DOT] = self._u[0], 0.0
        return xb

    def sample(self, x_measured: np.ndarray) -> SampleResult:
        """Solve the NMPC from the measured state (yaw unwrapped) and hold its first input."""
        xb = self._fill(x_measured, self.xbar.copy())
        x12 = np.concatenate([xb[0:9], xb[11:14]])
        plan = self.mpc.solve(x12, self.goal, self.z_ref[Z_YAW])
        self._u[:] = np.clip(plan.u[0], self.mpc.ctrl_range[:, 0], self.mpc.ctrl_range[:, 1])
        self._x_pred = plan.x[1]
        xb[ZETA], xb[ZETA_DOT] = self._u[0], 0.0
        return SampleResult(self.dfl.Phi(xb), plan)

    def prediction_error(self, xbar: np.ndarray) -> float:
        """``|x_pred(k|k-1) - x_k|_inf`` on the 12 rigid-body states."""
        x12 = np.concatenate([xbar[0:9], xbar[11:14]])
        return float(np.max(np.abs(x12 - self._x_pred)))

    @staticmethod
    def terminal_cbf(plan: NmpcPlan) -> bool:
        """Theorem 1 is about the linear MPC: not applicable, reported as holding."""
        return True

    @staticmethod
    def plan_positions(plan: NmpcPlan) -> np.ndarray:
        return plan.x[:, :3]

    def actuation(self, x: np.ndarray, h: float) -> np.ndarray:
        """The held NMPC input (the plant state is read for the yaw unwrapping only)."""
        self.read(x)
        return self._u
