"""What a run measured: the typed :class:`Summary` and :func:`summarize`, which computes it.

Safety is measured at **every physics step**: centre clearance ``||p - c|| - r`` (real radii)
and geometric clearance (MuJoCo's ``mj_geomDistance`` between the vehicle's collision geoms and
each obstacle) on every recorded pose, and MuJoCo's vehicle-obstacle contacts counted after each
step. :func:`summarize` is also what ``vtol-mj replay --summary`` runs on a trace read back from
a log, so both give the same numbers. ``summary.json`` is :meth:`Summary.as_dict`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from .. import __version__
from ..model.envelope import agility
from ..model.motion import certain_collision
from ..model.state import P, V
from .plant import Plant
from .scenario import Scenario
from .trace import FALLBACK_KINDS, REJECTIONS, Trace


class Outcome(StrEnum):
    """How a run ended, checked in this order: ``controller_error`` (a user's controller raised or returned
    what is not its output at some sample: ``reason`` names the first), ``aborted`` (the simulation could not go
    on: ``reason`` says why), ``collided`` (any contact or negative geometric clearance), ``reached``
    (``time_to_goal`` exists), ``timeout``."""

    CONTROLLER_ERROR = "controller_error"
    ABORTED = "aborted"
    COLLIDED = "collided"
    REACHED = "reached"
    TIMEOUT = "timeout"


#: The fields of :class:`Summary` that measure the machine, not the run: two runs of one scenario differ in these
#: only. A flattened row's keys begin with them (``step_time_ms.p95``): :func:`is_timing`.
TIMING_FIELDS = (
    "setup_time_s",
    "wall_time_s",
    "real_time_factor",
    "step_time_ms",
    "solve_time_ms",
    "deadline_misses",
    "time_budget_cuts",
)


def is_timing(key: str) -> bool:
    """Whether a summary's key, or a flattened row's (``step_time_ms.p95``), is one of :data:`TIMING_FIELDS`."""
    return key.partition(".")[0] in TIMING_FIELDS


@dataclass(frozen=True)
class TimeStats:
    """Median, 95th and 99th percentile and maximum of a per-sample time [ms] (None: no sample)."""

    median: float | None
    p95: float | None
    p99: float | None
    max: float | None

    @classmethod
    def of(cls, seconds: np.ndarray) -> TimeStats:
        if len(seconds) == 0:
            return cls(None, None, None, None)
        ms = 1e3 * np.asarray(seconds)
        return cls(float(np.median(ms)), float(np.percentile(ms, 95)), float(np.percentile(ms, 99)), float(ms.max()))


@dataclass(frozen=True)
class Summary:
    """A run's summary; the README's table explains every field (its units and how it is measured)."""

    scenario: str
    vehicle: str
    safety: str
    solver: str
    qp_solver: str | None
    nlp_solver: str | None
    horizon: int
    gamma: float
    dt: float
    inflate: bool
    inflation: float
    chance_margin: dict[str, float] | None
    noise_variance: float
    noise_variances: list[float]
    disturbance: dict[str, Any]
    seed: int
    outcome: Outcome
    reason: str | None
    stop_reason: str | None
    warnings: list[str]
    min_center_clearance: float | None
    min_geometric_clearance: float | None
    contacts: int
    final_position_error: float
    goal_tolerance: float
    time_to_goal: float | None
    step_time_ms: TimeStats
    solve_time_ms: TimeStats
    deadline_misses: int
    time_budget_cuts: int
    max_prediction_error: float
    max_constraint_violation: float
    max_slack: float
    failed_solves: int
    slack_steps: int
    fallbacks: int
    fallback_kinds: dict[str, int]
    fallback_reasons: dict[str, int]
    controller_errors: int
    terminal_horizon: int
    terminal_cbf_failures: int
    max_thrust: float | None
    max_torque: list[float] | None
    saturated_steps: int
    actuator_saturated_steps: dict[str, int]
    max_actuator_fraction: dict[str, float | None]
    mpc_bounds: dict[str, Any]
    physics_settings: dict[str, Any]
    samples: int
    physics_steps: int
    physics_timestep: float
    simulated_time_s: float
    setup_time_s: float
    wall_time_s: float
    real_time_factor: float | None
    vtol_mj_version: str = __version__

    def as_dict(self) -> dict[str, Any]:
        """Plain data, the keys of ``summary.json`` (the outcome as its string)."""
        d = dataclasses.asdict(self)
        d["outcome"] = self.outcome.value
        return d


def unavoidable(sc: Scenario, plant: Plant, trace: Trace, accel: float) -> list[str]:
    """What no controller could have avoided: for each moving obstacle, the first sample from whose true state
    (centre of mass, velocity) a collision with it was certain for any acceleration within ``accel`` [m/s^2] (the
    norm of the MPC's derived bound, vtol_mj.model.envelope), the obstacle grown by the vehicle's hull radius
    (:func:`vtol_mj.model.motion.certain_collision`); one line each, none for static obstacles."""
    if plant.motion is None or not len(trace.t):
        return []
    moving = plant.motion.moving
    radius = plant.motion.radii + plant.scene.core_radius
    window = float(np.sqrt(2.0 * radius.max() / accel))  # beyond it the reachable ball outgrows the sphere
    out = []
    certain = np.array(
        [certain_collision(x[P], x[V], t, plant.motion, radius, accel, window, plant.timestep)
         for t, x in zip(trace.t, trace.xbar)]
    ) & moving  # fmt: skip
    for j in np.flatnonzero(certain.any(axis=0)):
        k = int(np.argmax(certain[:, j]))
        out.append(
            f"obstacles.{j} (up to {plant.motion.motions[j].max_speed():.3g} m/s) made a collision certain from "
            f"t = {trace.t[k]:.3f} s: no acceleration within the vehicle's derived agility ({accel:.3g} m/s^2) "
            "avoids it"
        )
    return out


def summarize(
    sc: Scenario,
    plant: Plant,
    trace: Trace,
    *,
    reason: str | None,
    inflation: float,
    setup_time: float,
    wall_time: float,
) -> Summary:
    """The summary of a (possibly truncated) trace."""
    c, o = sc.controller, sc.spheres.count
    vehicle = plant.vehicle
    poses = np.vstack([trace.start_pose, trace.pose])
    positions = plant.com_positions(poses)
    times = np.concatenate([[0.0], trace.t_physics])
    goal = np.array(sc.goal.position)
    final_error = float(np.linalg.norm(positions[-1] - goal))
    outside = np.flatnonzero(np.linalg.norm(positions - goal, axis=1) > sc.goal.tolerance)
    time_to_goal = None  # first time within tolerance and staying there until the end
    if reason is None and len(trace.t_physics) and final_error <= sc.goal.tolerance:
        time_to_goal = float(times[outside[-1] + 1]) if len(outside) else 0.0
    centres = None  # static obstacles: the scene's centres
    if plant.motion is not None:
        centres = np.concatenate([plant.obstacle_centres(np.zeros(1)), trace.obstacle_position])
    min_center = float(plant.center_clearance(positions, centres).min()) if o else None
    min_geom = float(plant.min_geometric_clearance(poses, centres).min()) if o else None
    lo, hi = plant.ctrl_range().T
    outside = (trace.ctrl < lo) | (trace.ctrl > hi)
    saturated = int(np.count_nonzero(np.any(outside, axis=1)))
    contact_steps = int(np.count_nonzero(trace.contacts))
    applied = trace.ctrl[np.all(np.isfinite(trace.ctrl), axis=1)]  # MuJoCo refuses a non-finite control
    wrench = vehicle.wrench(np.clip(applied, lo, hi))  # what MuJoCo applied (it clamps to ctrlrange)
    torques = np.abs(wrench[:, 1:])
    limit = np.maximum(np.abs(lo), np.abs(hi))
    limit[~np.isfinite(limit)] = np.nan  # an unlimited actuator has no fraction of a limit (None, not 0)
    fraction = np.abs(applied).max(axis=0) / limit if len(applied) else np.full(len(lo), np.nan)
    bounds = agility(vehicle, c.acc_max, c.snap_max, c.yaw_acc_max)
    warnings = unavoidable(sc, plant, trace, float(np.linalg.norm(bounds.acc_max)))
    stop_reason = reason
    errors = [k for k, e in enumerate(trace.error) if e]
    collided = contact_steps > 0 or (min_geom is not None and min_geom < 0)
    if errors:
        first = errors[0]
        failed = (f"the controller failed at {len(errors)} of {len(trace.t)} samples, first at t = "
                  f"{trace.t[first]:.3f} s: {trace.error[first]}")  # fmt: skip
        if collided:  # the outcome names the controller's failure; the reason says what it led to
            depth = "" if min_geom is None else f", geometric clearance {min_geom:.3f} m"
            failed += f"; collided ({contact_steps} contact steps{depth})"
        reason = failed if reason is None else f"{failed}; {reason}"
        outcome = Outcome.CONTROLLER_ERROR
    elif reason is not None:
        outcome = Outcome.ABORTED
    elif collided:
        outcome = Outcome.COLLIDED
    elif time_to_goal is not None:
        outcome = Outcome.REACHED
    else:
        outcome = Outcome.TIMEOUT
    sim_time = len(trace.t_physics) * sc.physics.timestep
    pred = trace.prediction_error[np.isfinite(trace.prediction_error)]
    chance = None  # the covariance tightening's margin at stage 0 on top of the inflation (estimator.chance_margin)
    if c.tightening == "covariance" and len(trace.t) and o:
        margin = (trace.constrained_radius - (sc.spheres.radii + inflation)).max(axis=1)
        chance = {"min": float(margin.min()), "median": float(np.median(margin)), "max": float(margin.max())}

    def worst(a):
        return float(np.max(a, initial=0.0))

    qp_solver, nlp_solver = c.libraries()
    return Summary(
        scenario=sc.name,
        vehicle=sc.vehicle.name,
        safety=c.safety,
        solver=c.solver,
        qp_solver=qp_solver,
        nlp_solver=nlp_solver,
        horizon=c.horizon,
        gamma=c.gamma,
        dt=c.dt,
        inflate=c.inflate,
        inflation=inflation,
        chance_margin=chance,
        noise_variance=sc.noise.variance,
        noise_variances=sc.noise.variances().tolist(),
        disturbance=sc.disturbance.model_dump(mode="json"),
        seed=sc.noise.seed,
        outcome=outcome,
        reason=reason,
        stop_reason=stop_reason,
        warnings=warnings,
        min_center_clearance=min_center,
        min_geometric_clearance=min_geom,
        contacts=contact_steps,
        final_position_error=final_error,
        goal_tolerance=sc.goal.tolerance,
        time_to_goal=time_to_goal,
        step_time_ms=TimeStats.of(trace.step_time),
        solve_time_ms=TimeStats.of(trace.solve_time),
        deadline_misses=int(np.count_nonzero(trace.step_time > c.dt)),
        time_budget_cuts=int(np.count_nonzero(trace.budget_cut)),
        max_prediction_error=worst(pred),
        max_constraint_violation=worst(trace.violation),
        max_slack=worst(trace.slack),
        failed_solves=int(np.count_nonzero(~trace.ok)),
        slack_steps=int(np.count_nonzero(trace.used_slack)),
        fallbacks=int(np.count_nonzero(trace.fallback != "")),
        fallback_kinds={kind: int(np.count_nonzero(trace.fallback == kind)) for kind in FALLBACK_KINDS},
        fallback_reasons={why: int(np.count_nonzero(trace.rejected == why)) for why in REJECTIONS},
        controller_errors=len(errors),
        terminal_horizon=c.terminal_horizon,
        terminal_cbf_failures=int(np.count_nonzero(~trace.terminal_cbf)) if o else 0,
        max_thrust=float(wrench[:, 0].max()) if len(applied) else None,
        max_torque=torques.max(axis=0).tolist() if len(applied) else None,
        saturated_steps=saturated,
        actuator_saturated_steps={a: int(n) for a, n in zip(vehicle.actuators, np.count_nonzero(outside, axis=0))},
        max_actuator_fraction={a: (float(f) if np.isfinite(f) else None) for a, f in zip(vehicle.actuators, fraction)},
        mpc_bounds={
            "acc_max": list(bounds.acc_max),
            "snap_max": bounds.snap_max,
            "yaw_acc_max": bounds.yaw_acc_max,
            "derived_scale": bounds.scale,
        },  # fmt: skip
        physics_settings=plant.scene.physics_settings,
        samples=len(trace.t),
        physics_steps=len(trace.t_physics),
        physics_timestep=sc.physics.timestep,
        simulated_time_s=sim_time,
        setup_time_s=setup_time,
        wall_time_s=wall_time,
        real_time_factor=sim_time / wall_time if wall_time > 0 else None,
    )
