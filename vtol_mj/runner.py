"""The closed loop: scenario -> scene, plant, cascade -> time series and a summary.

The loop owns the timing: ``substeps = dt / timestep`` physics steps per MPC
sample. Safety is measured after **every physics step**: centre clearance
``||p - c|| - r`` with the real radii, geometric clearance from
``mj_geomDistance`` between every vehicle collision geom and each obstacle, and
MuJoCo's vehicle-obstacle contacts.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Callable

import mujoco
import numpy as np

from . import __version__
from .controller import Cascade
from .dfl import DFL, SingularDecouplingError
from .mpc import OsqpMpc, build_problem
from .plant import Plant
from .safety import Spheres
from .scenario import Scenario, ScenarioError, with_overrides
from .scene import compose
from .vehicle import PRESETS, VehiclePreset

OUTCOMES = ("reached", "collided", "timeout", "aborted")


@lru_cache(maxsize=8)
def dfl_for(vehicle: VehiclePreset) -> DFL:
    """The compiled DFL of a vehicle (derivation and C build take about a second)."""
    return DFL(vehicle)


def _stats_ms(seconds: np.ndarray) -> dict[str, float | None]:
    if len(seconds) == 0:
        return {"median": None, "p95": None, "max": None}
    ms = 1e3 * np.asarray(seconds)
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max())}


@dataclass
class RunResult:
    """A run's summary and its time series.

    Control-rate series (one row per MPC sample, ``n``): ``t``, ``xbar`` (n, 14),
    ``z`` (n, 14, what the MPC read), ``v`` (n, 4), ``u`` (n, 4: first physics step
    of the sample), ``center_clearance`` and ``geometric_clearance`` (n, n_obs),
    ``margin`` (n, n_obs: exact first-stage safety margin of the plan), ``slack``
    (n, n_obs: largest over the horizon), ``solve_time``, ``step_time`` [s],
    ``plan_z`` (n, N+1, 14).
    Physics-rate series (one row per physics step, ``m``): ``t_physics``,
    ``position`` (m, 3), ``quaternion`` (m, 4: w, x, y, z), ``ctrl`` (m, 4).
    """

    summary: dict[str, Any]
    scenario: Scenario
    series: dict[str, np.ndarray] = field(default_factory=dict)

    def __getattr__(self, name):
        try:
            return self.__dict__["series"][name]
        except KeyError:
            raise AttributeError(name) from None


class _Abort(Exception):
    pass


def run(scenario: Scenario, *, progress: Callable[[int, int], None] | None = None, **overrides) -> RunResult:
    """Run a scenario in MuJoCo; overrides as in :data:`vtol_mj.scenario.OVERRIDES`."""
    sc = with_overrides(scenario, **overrides) if overrides else scenario
    setup_start = time.perf_counter()
    vehicle = PRESETS[sc.vehicle.preset]
    real = sc.spheres
    scene = compose(vehicle, real, timestep=sc.physics.timestep, floor_height=sc.physics.floor_height)
    plant = Plant(scene)
    c = sc.controller
    inflation = scene.bounding_radius if c.inflate else 0.0
    problem = build_problem(
        delta=c.dt, horizon=c.horizon, q_chain=c.q_chain, q_yaw=c.q_yaw, r=c.r, v_max=(c.snap_max, c.yaw_acc_max),
        z_lo=[*c.position_min, c.yaw_min], z_hi=[*c.position_max, c.yaw_max], safety=c.safety, gamma=c.gamma,
        spheres=Spheres(real.centers, real.radii + inflation), slack_penalty=c.slack_penalty,
    )
    cascade = Cascade(dfl_for(vehicle), OsqpMpc(problem), sc.goal.position, sc.goal.yaw, sc.start.yaw)
    plant.reset(np.array(sc.start.position), sc.start.yaw, np.array([vehicle.hover_thrust, 0, 0, 0]))
    start_pose = plant.pose().copy()
    for j in range(real.count):
        if (g := plant.geometric_clearance(start_pose[:3], start_pose[3:], j)) < 0:
            raise ScenarioError(f"start.position: the vehicle's collision geometry intersects obstacles.{j} "
                                f"(clearance {g:.3f} m)")
    setup_time = time.perf_counter() - setup_start

    h, sub = plant.timestep, sc.substeps
    n = int(round(sc.duration / c.dt))
    o, N = real.count, c.horizon
    rng = np.random.default_rng(sc.noise.seed)
    sigma = math.sqrt(sc.noise.variance)
    S = {  # control-rate series
        "t": np.full(n, np.nan), "xbar": np.full((n, 14), np.nan), "z": np.full((n, 14), np.nan),
        "v": np.full((n, 4), np.nan), "margin": np.full((n, o), np.nan), "slack": np.full((n, o), np.nan),
        "solve_time": np.full(n, np.nan), "step_time": np.full(n, np.nan), "plan_z": np.full((n, N + 1, 14), np.nan),
    }
    P = {  # physics-rate series, one row per step, after the step
        "t_physics": np.full(n * sub, np.nan), "pose": np.full((n * sub, 7), np.nan), "ctrl": np.full((n * sub, 4), np.nan),
    }
    contact_steps = failed_solves = 0
    max_pred = max_viol = max_slack = 0.0
    z_pred = None
    reason = None
    k = i = 0  # samples and physics steps completed

    wall_start = time.perf_counter()
    try:
        for k in range(n):
            x = plant.state()
            if not np.all(np.isfinite(x)):
                raise _Abort("non-finite state read from MuJoCo")
            if bad := plant.warnings():
                raise _Abort(f"MuJoCo warning {', '.join(bad)} (simulation invalid)")
            t_step = time.perf_counter()
            xb_true = cascade.read(x)
            if z_pred is not None:
                max_pred = max(max_pred, float(np.max(np.abs(cascade.dfl.Phi(xb_true) - z_pred))))
            result = cascade.sample(x + sigma * rng.standard_normal(12) if sigma > 0 else x)
            plan = result.plan
            z_pred = plan.z[1]
            failed_solves += not plan.ok
            mpc_time = time.perf_counter() - t_step
            S["t"][k], S["xbar"][k], S["z"][k], S["v"][k] = plant.time, xb_true, result.z, cascade.v
            S["margin"][k], S["slack"][k] = plan.margin[0], plan.slack.max(axis=0, initial=0.0)
            S["solve_time"][k], S["plan_z"][k] = plan.solve_time, plan.z
            max_viol = max(max_viol, plan.violation)
            max_slack = max(max_slack, float(plan.slack.max(initial=0.0)))
            dfl_time = 0.0
            for j in range(sub):
                t0 = time.perf_counter()
                u = cascade.actuation(x if j == 0 else plant.state(), h)
                dfl_time += time.perf_counter() - t0
                plant.actuate(u)
                plant.step()
                P["t_physics"][i], P["pose"][i], P["ctrl"][i] = plant.time, plant.pose(), u
                if plant.d.ncon and plant.obstacle_contacts():
                    contact_steps += 1
                i += 1
            S["step_time"][k] = mpc_time + dfl_time
            if progress is not None:
                progress(k + 1, n)
        else:
            k = n
        if bad := plant.warnings():
            raise _Abort(f"MuJoCo warning {', '.join(bad)} (simulation invalid)")
    except (SingularDecouplingError, _Abort) as err:
        reason = str(err)
    except KeyboardInterrupt:
        reason = "interrupted"
    wall = time.perf_counter() - wall_start

    series = {key: val[:k] for key, val in S.items()} | {key: val[:i] for key, val in P.items()}
    pose = series["pose"]
    positions, quaternions = pose[:, :3], pose[:, 3:]
    series |= {"position": positions, "quaternion": quaternions}
    if o and k:
        samples = np.arange(1, k + 1) * sub - 1  # the physics step ending each sample
        series["center_clearance"] = plant.center_clearance(positions[samples])
        series["geometric_clearance"] = np.array(
            [[plant.geometric_clearance(positions[s], quaternions[s], j) for j in range(o)] for s in samples]
        )
    else:
        series["center_clearance"] = series["geometric_clearance"] = np.zeros((k, o))
    all_pos = np.vstack([start_pose[:3], positions])
    all_quat = np.vstack([start_pose[3:], quaternions])
    min_center = float(plant.center_clearance(all_pos).min()) if o else None
    min_geom = float(plant.min_geometric_clearance(all_pos, all_quat).min()) if o else None
    goal = np.array(sc.goal.position)
    final_error = float(np.linalg.norm(all_pos[-1] - goal))
    outside = np.flatnonzero(np.linalg.norm(all_pos - goal, axis=1) > sc.goal.tolerance)
    all_t = np.concatenate([[0.0], series["t_physics"]])
    time_to_goal = None  # first time within tolerance and staying there until the end
    if reason is None and i and final_error <= sc.goal.tolerance:
        time_to_goal = float(all_t[outside[-1] + 1]) if len(outside) else 0.0
    lo, hi = plant.ctrl_range().T
    ctrl = series["ctrl"]
    saturated = int(np.count_nonzero(np.any((ctrl < lo) | (ctrl > hi), axis=1)))
    if reason is not None:
        outcome = "aborted"
    elif contact_steps > 0 or (min_geom is not None and min_geom < 0):
        outcome = "collided"
    elif time_to_goal is not None:
        outcome = "reached"
    else:
        outcome = "timeout"
    sim_time = i * h
    summary = {
        "scenario": sc.name,
        "vehicle": vehicle.name,
        "safety": c.safety,
        "solver": c.solver,
        "horizon": c.horizon,
        "gamma": c.gamma,
        "dt": c.dt,
        "inflate": c.inflate,
        "inflation": inflation,
        "noise_variance": sc.noise.variance,
        "seed": sc.noise.seed,
        "outcome": outcome,
        "reason": reason,
        "min_center_clearance": min_center,
        "min_geometric_clearance": min_geom,
        "contacts": int(contact_steps),
        "final_position_error": final_error,
        "time_to_goal": time_to_goal,
        "step_time_ms": _stats_ms(series["step_time"]),
        "solve_time_ms": _stats_ms(series["solve_time"]),
        "max_prediction_error": max_pred,
        "max_constraint_violation": max_viol,
        "max_slack": max_slack,
        "failed_solves": int(failed_solves),
        "saturated_steps": saturated,
        "samples": k,
        "physics_steps": i,
        "physics_timestep": h,
        "simulated_time_s": sim_time,
        "setup_time_s": setup_time,
        "wall_time_s": wall,
        "real_time_factor": sim_time / wall if wall > 0 else None,
        "vtol_mj_version": __version__,
    }
    return RunResult(summary, sc, series)
