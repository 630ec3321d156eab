"""The controllers as the closed loop sees them: the MPC-CBF-DFL cascade (paper Fig. 2) and a
direct controller (the NMPC baseline, or a user's), as thin stateful objects.

At each MPC sample, ``sample(x_measured, t)``: the cascade reads ``z = Phi(xbar)`` from the
measured state and its own thrust states and asks its planner for ``v`` (held over the sample);
a direct controller asks its planner for the actuator command. At each physics step,
``actuation(pose, qvel, h)``: the cascade runs the DFL's physics-rate law
(:meth:`~vtol_mj.model.dfl.DFL.step`: read, guard, held law, thrust integrator); a direct
controller holds its command. A *planner* maps an :class:`~vtol_mj.control.protocol.Observation`
to a :class:`~vtol_mj.model.plan.Plan` (:mod:`vtol_mj.control.registry` builds them).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..model.dfl import DFL, STEP_CTRL, STEP_FLAGS, STEP_NEXT, STEP_READ
from ..model.plan import Plan
from ..model.problem import MpcProblem, terminal_cbf_holds
from ..model.readout import extend_state, unwrap
from ..model.safety import Spheres
from ..model.state import N_XBAR, PSI, XBAR_OF_X, ZETA, ZETA_DOT, goal_state
from .estimator import ChainKalman, CovarianceTightening
from .obstacles import ObstacleForecast
from .protocol import Observation

Planner = Callable[[Observation], Plan]


class _Loop:
    """What both kinds share: the goal, the extended state ``xbar`` (yaw unwrapped continuously)."""

    #: "v": the planner's input goes to the DFL law; "u": straight to the actuators.
    output = "v"

    def __init__(
        self,
        dfl: DFL,
        planner: Planner,
        problem: MpcProblem,
        obstacles: Spheres,
        goal_position,
        goal_yaw: float,
        start_yaw: float,
        stages: int,
    ):
        self.dfl, self.planner, self.problem, self.obstacles = dfl, planner, problem, obstacles
        # Yaw is tracked continuously: aim at the goal heading nearest the start heading.
        self.z_ref = goal_state(goal_position, unwrap(goal_yaw, start_yaw))
        self.goal = np.asarray(goal_position, dtype=float)
        self.xbar = np.zeros(N_XBAR)
        self.xbar[PSI] = start_yaw
        self.xbar[ZETA] = dfl.vehicle.hover_thrust  # start at hover thrust m g
        self.v = np.zeros(4)
        #: Stages of the planner's plans (the horizon; 1 for a controller without one).
        self.N = stages
        #: The moving obstacles' forecast (vtol_mj.control.obstacles), set where some obstacle moves; None: static.
        self.forecast: ObstacleForecast | None = None
        self._still = np.zeros((obstacles.count, 3))
        #: The constrained spheres of the last sample (:meth:`_obstacles_at`): what its plan was checked against.
        self.constrained = problem.spheres
        #: The covariance tightening of the constrained spheres (the cascade with a Kalman filter), or None.
        self.tightening: CovarianceTightening | None = None

    def read(self, x: np.ndarray) -> np.ndarray:
        """``xbar`` from the plant state ``x`` (yaw unwrapped near the last one) and the controller's
        thrust states; kept as the controller's state."""
        self.xbar[:] = extend_state(x, self.xbar)
        return self.xbar

    def observe(self, xb: np.ndarray, t: float, z: np.ndarray | None = None) -> Observation:
        """What a planner is given at a sample, from the measured ``xb`` (:meth:`measured`): the
        measured state, its ``z`` (or the given ``z``: an estimate), the goal, the obstacles and the sample's
        constrained spheres (:meth:`_obstacles_at`)."""
        positions, velocities, obstacles, self.constrained = self._obstacles_at(t)
        return Observation(
            t=t,
            x=xb[XBAR_OF_X],
            z=self.dfl.Phi(xb) if z is None else z,
            z_ref=self.z_ref,
            goal=self.goal,
            obstacles=obstacles,
            constrained=self.constrained,
            obstacle_positions=positions,
            obstacle_velocities=velocities,
        )

    def _obstacles_at(self, t: float) -> tuple[np.ndarray, np.ndarray, Spheres, Spheres]:
        """Observed centres (o, 3), velocities (o, 3), the real and the constrained spheres of the sample at ``t``:
        every built-in backend, the fallback chain and the checks take them from the observation. Static obstacles
        as they are (the same objects each sample: a static run is computed as it always was); with a moving
        obstacle, stage-wise over the horizon (:class:`ObstacleForecast`); with the covariance tightening, the
        constrained ones stage-wise, stage ``k``'s radii grown by the chance margin of the filter's posterior
        propagated ``k`` stages (:class:`~vtol_mj.control.estimator.CovarianceTightening`)."""
        if self.forecast is None:
            found = self.obstacles.centers, self._still, self.obstacles, self.problem.spheres
        else:
            found = self.forecast.observe(t)
        if self.tightening is None:
            return found
        positions, velocities, obstacles, constrained = found
        return positions, velocities, obstacles, self.tightening.spheres(constrained)

    def measured(self, x_measured: np.ndarray) -> np.ndarray:
        """``xbar`` of a measured plant state (yaw unwrapped, the controller's thrust states), a new array."""
        return extend_state(x_measured, self.xbar)


class Cascade(_Loop):
    """DFL + a planner of ``v``: ``sample`` at the MPC rate, ``actuation`` at the physics rate. With an
    ``estimator`` (:class:`~vtol_mj.control.estimator.ChainKalman`) the planner reads its estimate of
    ``z`` instead of the measured one."""

    def __init__(
        self, *args, estimator: ChainKalman | None = None, tightening: CovarianceTightening | None = None, **kwargs
    ):
        super().__init__(*args, **kwargs)
        self.estimator, self.tightening = estimator, tightening
        self._z_pred: np.ndarray | None = None

    def sample(self, x_measured: np.ndarray, t: float) -> tuple[np.ndarray, Plan]:
        """One sample on the (possibly noisy) measured state: set the held ``v``; returns (the z the
        planner read, plan)."""
        xb = self.measured(x_measured)
        obs = self.observe(xb, t, None if self.estimator is None else self.estimator.estimate(xb, self.v))
        plan = self.planner(obs)
        self.v = plan.v[0].copy()
        self._z_pred = plan.z[1]
        return obs.z, plan

    def prediction_error(self, xbar: np.ndarray) -> float:
        """``|z_pred(k|k-1) - Phi(xbar_k)|_inf``: how far the plant left the linear model."""
        return float(np.max(np.abs(self.dfl.Phi(xbar) - self._z_pred)))

    def terminal_cbf(self, plan: Plan) -> bool:
        """Theorem 1's terminal CBF condition at the plan's last state (against the sample's spheres)."""
        return terminal_cbf_holds(self.problem, plan.z[-1], self.z_ref, self.constrained, len(plan.z) - 1)

    def actuation(self, pose: np.ndarray, qvel: np.ndarray, h: float) -> np.ndarray:
        """The DFL's physics-rate law on the true state (a reused buffer: thrust, u2, u3, u4); the
        thrust states advance over the step. Raises SingularDecouplingError where Abar is singular."""
        out = self.dfl.step(pose, qvel, self.xbar, self.v, h)
        if not out[STEP_FLAGS].all():
            self.xbar[:] = out[STEP_READ]
            self.dfl.check_regular(self.xbar)
        self.xbar[:] = out[STEP_NEXT]
        return out[STEP_CTRL]


class Direct(_Loop):
    """A planner of the actuators' controls themselves (the ``nmpc`` baseline, a user's ``"u"`` controller),
    held over the sample. No DFL in the loop; the reported ``xbar`` carries the held thrust (``B u``'s
    first row) as ``zeta`` (``zeta_dot`` = 0) and ``v`` is NaN. The prediction error is that of the planner's own
    model on the 12 states (a plan without a prediction holds the measured state).
    """

    output = "u"

    def __init__(self, *args, ctrl_range: np.ndarray, **kwargs):
        super().__init__(*args, **kwargs)
        self.ctrl_range = np.asarray(ctrl_range, dtype=float)
        self.v = np.full(4, np.nan)
        self._u = self.dfl.vehicle.hover_ctrl
        self._x_pred: np.ndarray | None = None

    def read(self, x: np.ndarray) -> np.ndarray:
        xb = super().read(x)
        xb[ZETA], xb[ZETA_DOT] = self.thrust, 0.0
        return xb

    @property
    def thrust(self) -> float:
        """The held controls' thrust [N]."""
        return float(self.dfl.vehicle.wrench(self._u)[0])

    def sample(self, x_measured: np.ndarray, t: float) -> tuple[np.ndarray, Plan]:
        """Ask the planner from the measured state (yaw unwrapped) and hold its first input, clipped to
        the actuators' ranges."""
        xb = self.measured(x_measured)
        plan = self.planner(self.observe(xb, t))
        if not plan.error:  # a failed user's controller leaves the command held (the run stops: no fallback)
            self._u[:] = np.clip(plan.v[0], self.ctrl_range[:, 0], self.ctrl_range[:, 1])
        self._x_pred = plan.x[1]
        xb[ZETA], xb[ZETA_DOT] = self.thrust, 0.0  # the log's z: the command just held
        return self.dfl.Phi(xb), plan

    def prediction_error(self, xbar: np.ndarray) -> float:
        """``|x_pred(k|k-1) - x_k|_inf`` on the 12 rigid-body states."""
        return float(np.max(np.abs(xbar[XBAR_OF_X] - self._x_pred)))

    @staticmethod
    def terminal_cbf(plan: Plan) -> bool:
        """Theorem 1 is about the linear MPC: not applicable, reported as holding."""
        return True

    def actuation(self, pose: np.ndarray, qvel: np.ndarray, h: float) -> np.ndarray:
        """The held command."""
        return self._u
