"""Fly your own controller: what the harness gives a controller each sample and what it returns.

A controller is a class, named in a scenario as ``controller.solver = "module:Class"`` (an
installed module, or a ``module.py`` beside the scenario file) or registered under a name in the
``vtol_mj.controllers`` entry-point group. The harness builds it once, ``Class(context)``, with
a :class:`Context`, then calls it at every MPC sample with an :class:`Observation` and flies what
it returns (a length-4 array), according to its class attribute ``output``:

* ``output = "v"`` — the input of the linear-equivalent chains (snap of x, y, z [m/s^4], yaw
  acceleration [rad/s^2]), held over the sample and turned into thrust and torques at every
  physics step by the DFL law: the cascade of the paper with your controller in the MPC's place.
  A sample at which it raises or returns what is not 4 finite numbers is flown by the fallback
  chain of :mod:`vtol_mj.control.fallback` (only what its check shows clear), and the run ends
  ``controller_error`` naming the first such failure (its traceback in the log).
* ``output = "u"`` — one control per MuJoCo actuator (``context.vehicle.to_ctrl`` turns a wrench
  ``[thrust, tau]`` about the centre of mass into them), clipped to the actuators' ranges and held
  over the sample. It has no fallback: its first failure stops the run (``controller_error``).

Either way the run gets the same clearance metrics at every physics step, the same logs, and a
place in ``vtol-mj report``, ``bench`` and ``sweep``. See ``scenarios/waypoint_lqr.py``. A module
beside the scenario file is Python code the run executes: it is imported only with ``--trust-code``
(``vtol_mj.run(..., trust_code=True)``); an installed module or an entry point is imported as any
installed package is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from ..model.problem import MpcProblem
from ..model.safety import Spheres
from ..model.vehicle import Vehicle


@dataclass(frozen=True)
class Context:
    """What a controller is built from (once per run).

    Attributes
    ----------
    problem : MpcProblem
        The scenario's MPC description (:class:`~vtol_mj.model.problem.MpcProblem`): ``delta`` (sample
        time [s]), ``horizon``, ``A`` and ``B`` (the exact discretization of the chains), ``Q``, ``R``, the
        LQR gain ``K``; the input bounds ``v_min``, ``v_max`` (4,: snap of x, y, z [m/s^4], yaw acceleration
        [rad/s^2]) and the state bounds ``z_lo``, ``z_hi`` on ``z[bounded]`` (positions, yaw, accelerations);
        ``safety``, ``gamma`` and the constrained (inflated) ``spheres``.
    vehicle : Vehicle
        Mass, inertia tensor, centre of mass, allocation ``B`` (controls to the wrench about the
        centre of mass) and actuator ranges, identified from the MuJoCo model.
    ctrl_range : ndarray (n, 2)
        The actuators' ranges as compiled into the MuJoCo model.
    obstacles : Spheres
        The real obstacles (a moving one at its centre at t = 0; where it is and goes is in each
        :class:`Observation`).
    """

    problem: MpcProblem
    vehicle: Vehicle
    ctrl_range: np.ndarray
    obstacles: Spheres


@dataclass(frozen=True)
class Observation:
    """What a controller receives at each MPC sample.

    Attributes
    ----------
    t : float
        Simulated time [s].
    x : ndarray (12,)
        The measured plant state ``[p, (phi, theta, psi), v (world), omega (body)]`` (with the
        scenario's feedback noise and sensing delay; yaw unwrapped continuously).
    z : ndarray (14,)
        ``Phi(xbar)`` of the measured state: the linearizing coordinates (x, y, z to 3rd
        derivative, psi and psi').
    z_ref : ndarray (14,)
        The goal in ``z`` coordinates (every derivative zero).
    goal : ndarray (3,)
        The goal position [m].
    obstacles, constrained : Spheres
        The real obstacles, and the same enlarged by the vehicle's bounding radius (what a
        constraint must keep the centre of mass out of) — the constrained spheres of *this* sample:
        every built-in controller reads its obstacles from here, and so may yours. In a static
        scenario they are static, centres (o, 3) and radii (o,), the same each sample (what
        controllers written before stage-wise spheres expect). Only when the scenario asks for it is
        ``constrained`` **stage-wise** over the horizon: centres (N+1, o, 3) and radii (N+1, o), stage
        ``k`` at time ``t + k delta`` (``context.problem``'s horizon and sample time;
        ``constrained.is_staged``; ``constrained.at(k)`` gives stage ``k``'s static spheres,
        ``Spheres.staged(N)`` any set in the stage-wise form): a moving obstacle (``obstacles`` too, the
        forecast by ``controller.obstacle_model``, :mod:`vtol_mj.control.obstacles`: the scenario's
        trajectory, ``known``, or the observed centres moved on at the estimated velocity,
        ``constant-velocity``), or a tightening that changes with the estimate
        (``controller.tightening = "covariance"``). The number of obstacles ``o`` is fixed for a run.
    obstacle_positions : ndarray (o, 3)
        The obstacles' centres observed at ``t`` [m] (static ones: their centres).
    obstacle_velocities : ndarray (o, 3)
        Their velocities [m/s]: the true ones (``known``) or estimated from the centres observed at the
        last samples (``constant-velocity``); zero for static obstacles.
    """

    t: float
    x: np.ndarray
    z: np.ndarray
    z_ref: np.ndarray
    goal: np.ndarray
    obstacles: Spheres
    constrained: Spheres
    obstacle_positions: np.ndarray | None = None
    obstacle_velocities: np.ndarray | None = None


@runtime_checkable
class Controller(Protocol):
    """A user's controller (module docstring): built as ``Class(context)``, called each sample."""

    output: Literal["v", "u"]

    def __call__(self, obs: Observation) -> np.ndarray: ...
