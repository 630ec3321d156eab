"""The one wiring: a validated scenario to its scene, plant, MPC problem and controller.

Used by :func:`vtol_mj.sim.runner.run`, the tests, the report and the bench, so that nothing
assembles a controller by hand.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import mujoco
import numpy as np

from ..control.cascade import Cascade, Direct
from ..control.estimator import ChainKalman, CovarianceTightening
from ..control.obstacles import ObstacleForecast
from ..control.registry import controller_for
from ..model.dfl import DFL
from ..model.envelope import Agility, agility
from ..model.problem import MpcProblem, build_problem
from ..model.safety import Spheres
from ..model.vehicle import Vehicle
from .plant import Plant
from .scenario import Scenario, ScenarioError
from .scene import Scene, compose
from .vehicles import PRESETS, VehicleFile, user_file


@lru_cache(maxsize=8)
def dfl_for(vehicle: Vehicle) -> DFL:
    """The compiled DFL of a vehicle (derivation and C build take about a second)."""
    return DFL(vehicle)


def vehicle_file(sc: Scenario) -> VehicleFile:
    """The scenario's vehicle: a preset (default ``paper``) or its ``vehicle.mjcf``."""
    v = sc.vehicle
    return PRESETS[v.preset or "paper"] if v.mjcf is None else user_file(v.mjcf, v.body, sc.source_dir)


#: Compiled scenes kept per process (:func:`scene_for`), by what composes them; the oldest is dropped beyond this.
SCENE_CACHE = 4
_scenes: dict[tuple, Scene] = {}


def scene_for(sc: Scenario) -> Scene:
    """The MuJoCo scene of a scenario: its vehicle and real obstacles (the vehicle identified).

    A preset vehicle's scene is composed once per process for each set of obstacles and physics settings (a
    campaign's runs differ in the seed, or in the controller): each call gets a copy of the compiled model
    (``mj_copyModel``, the same bits as a new compile) and a new ``MjData`` of it, so what a run does to its plant
    (the mass mismatch, the state) stays its own. A vehicle file of the user's is composed anew each time (it may
    have changed)."""
    p = sc.physics
    args: dict[str, Any] = dict(timestep=p.timestep, floor_height=p.floor_height, motor_tau=sc.disturbance.motor_tau,
                density=p.density, viscosity=p.viscosity)  # fmt: skip
    if sc.moving:
        args["moving"] = tuple(bool(m) for m in sc.motion.moving)
    if sc.vehicle.mjcf is not None:
        return compose(vehicle_file(sc), sc.spheres, **args)
    key = (sc.vehicle.preset or "paper", sc.spheres.centers.tobytes(), sc.spheres.radii.tobytes(), *args.items())
    if key not in _scenes:
        if len(_scenes) >= SCENE_CACHE:
            del _scenes[next(iter(_scenes))]
        _scenes[key] = compose(vehicle_file(sc), sc.spheres, **args)
    kept = _scenes[key]
    model = copy.copy(kept.model)
    return dataclasses.replace(kept, model=model, data=mujoco.MjData(model),
                               physics_settings=copy.deepcopy(kept.physics_settings),
                               shapes=copy.deepcopy(kept.shapes))  # fmt: skip


@lru_cache(maxsize=8)
def vehicle_for_preset(name: str) -> Vehicle:
    """A preset's :class:`~vtol_mj.model.vehicle.Vehicle`, identified from its compiled model."""
    return compose(PRESETS[name], Spheres(np.zeros((0, 3)), np.zeros(0)), timestep=0.002).vehicle


def agility_for(sc: Scenario, vehicle: Vehicle) -> Agility:
    """The MPC's acceleration, snap and yaw-acceleration bounds: the scenario's where given, else
    derived from the vehicle's actuators (:func:`vtol_mj.model.envelope.agility`)."""
    c = sc.controller
    return agility(vehicle, c.acc_max, c.snap_max, c.yaw_acc_max)


def constrained_spheres(sc: Scenario, scene: Scene) -> tuple[float, Spheres]:
    """The inflation and the spheres the MPC keeps the centre of mass out of. The inflation is the
    vehicle's bounding radius (when ``controller.inflate``) plus the noise tightening
    ``controller.noise_margin * sigma_position``."""
    sigma_position = float(np.sqrt(sc.noise.variances()[:3].max()))
    inflation = (scene.bounding_radius if sc.controller.inflate else 0.0) + sc.controller.noise_margin * sigma_position
    return inflation, Spheres(sc.spheres.centers, sc.spheres.radii + inflation)


def max_slack_for(sc: Scenario, scene: Scene) -> float:
    """``controller.max_slack``, by default the vehicle's bounding radius less its hull's radius.

    Slack ``s`` on a scaled safety row lets the planned centre of mass enter the constrained sphere
    (the obstacle grown by the bounding radius) by about ``s``: the airframe's bounding sphere then
    overlaps the obstacle by ``s``. Up to the bounding radius less the hull's, only the arms and rotors
    can reach the obstacle — and only when they point at it; beyond, the hull itself would. So a plan
    may never plan the hull into the obstacle (0.315 m for the paper's vehicle). The noise is not taken off
    this limit: a smaller limit hands more samples to the fallback chain's braking links and was
    measured to collide more (README: campaigns), the estimator is the remedy."""
    if sc.controller.max_slack is not None:
        return sc.controller.max_slack
    return scene.bounding_radius - scene.core_radius


def problem_for(sc: Scenario, scene: Scene | None = None) -> MpcProblem:
    """The scenario's :class:`~vtol_mj.model.problem.MpcProblem` (obstacles inflated as flown)."""
    scene = scene or scene_for(sc)
    settings = sc.controller.mpc_settings(agility_for(sc, scene.vehicle))
    return build_problem(settings, constrained_spheres(sc, scene)[1])


def estimator_for(sc: Scenario, problem: MpcProblem, dfl: DFL) -> ChainKalman | None:
    """The scenario's estimator (``[estimator]``), or None: the MPC reads the measured ``z``."""
    if sc.estimator.kind == "none":
        return None
    return ChainKalman(dfl, problem.A, problem.B, sc.noise.variances(), np.array(sc.estimator.process_std))


def tightening_for(sc: Scenario, problem: MpcProblem, estimator: ChainKalman | None) -> CovarianceTightening | None:
    """The covariance tightening (``controller.tightening = "covariance"``, the chance constraint on the filter's
    posterior) over the problem's horizon, or None (static spheres)."""
    if sc.controller.tightening != "covariance" or estimator is None:
        return None
    return CovarianceTightening(estimator, problem.horizon, sc.controller.risk, sc.controller.propagate)


@dataclass(eq=False)
class Setup:
    """Everything a run is built from."""

    scenario: Scenario
    vehicle: Vehicle
    scene: Scene
    plant: Plant
    inflation: float
    problem: MpcProblem
    controller: Cascade | Direct


def build(sc: Scenario, trust_code: bool | None = None) -> Setup:
    """Scene and plant (with the plant-side mass and inertia mismatch), problem, controller. ``trust_code``: import
    a user's controller module beside the scenario (:func:`vtol_mj.control.registry.trusted`)."""
    scene = scene_for(sc)
    vehicle = scene.vehicle
    plant = Plant(scene, sc.motion)
    dist = sc.disturbance
    plant.scale_inertia(1.0 + dist.mass_error_percent / 100.0, 1.0 + dist.inertia_error_percent / 100.0)
    inflation, constrained = constrained_spheres(sc, scene)
    problem = build_problem(sc.controller.mpc_settings(agility_for(sc, vehicle)), constrained)
    estimator = estimator_for(sc, problem, dfl_for(vehicle))
    try:
        controller = controller_for(
            sc.controller.solver,
            dfl=dfl_for(vehicle),
            problem=problem,
            vehicle=vehicle,
            ctrl_range=plant.ctrl_range(),
            obstacles=sc.spheres,
            goal_position=sc.goal.position,
            goal_yaw=sc.goal.yaw,
            start_yaw=sc.start.yaw,
            max_slack=max_slack_for(sc, scene),
            search_dir=sc.controller_dir or None,
            fast_path=sc.controller.fast_path(),
            estimator=estimator,
            tightening=tightening_for(sc, problem, estimator),
            nlp_solver=sc.controller.nlp_solver,
            trust_code=trust_code,
            moving=sc.moving,
        )
    except ValueError as err:  # a controller that cannot drive this vehicle (nmpc: four actuators)
        raise ScenarioError(f"controller.solver: {err}") from None
    if sc.estimator.kind != "none" and not isinstance(controller, Cascade):
        raise ScenarioError(f"estimator.kind: {sc.estimator.kind!r} filters z for the cascade; "
                            f"controller.solver {sc.controller.solver!r} reads the measured state")  # fmt: skip
    if sc.moving:
        controller.forecast = ObstacleForecast(
            sc.motion, problem.spheres.radii, problem.delta, problem.horizon, sc.controller.obstacle_model
        )
    plant.reset(np.array(sc.start.position), sc.start.yaw, vehicle.hover_ctrl)
    return Setup(sc, vehicle, scene, plant, inflation, problem, controller)
