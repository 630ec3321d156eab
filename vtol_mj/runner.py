"""The closed loop: scenario -> scene, plant, cascade -> a trace and its summary.

The loop owns the timing: ``substeps = dt / timestep`` physics steps per MPC
sample. Safety is measured at **every physics step**: every pose is kept, and
centre clearance ``||p - c|| - r`` (real radii) and geometric clearance (MuJoCo's
``mj_geomDistance`` between the vehicle's collision geoms and each obstacle) are
evaluated on all of them by :func:`summarize`; MuJoCo's vehicle-obstacle contacts
are counted live after each step. :func:`summarize` is also what ``vtol-mj replay
--summary`` runs on a trace read back from a log, so both give the same numbers.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable

import numpy as np

from . import __version__
from .cbfqp import CbfQp
from .controller import Cascade, Direct
from .inner import substeps_for
from .dfl import DFL, SingularDecouplingError
from .fallback import FallbackChain
from .mpc import build_problem
from .nmpc import Nmpc
from .plant import Plant, quat_to_euler_zyx
from .qcqp import CheckedMpc, IpoptMpc
from .safety import Spheres
from .scenario import Scenario, ScenarioError, with_overrides
from .scene import Scene, compose
from .threads import single_threaded, thread_settings
from .trace import FALLBACK_KINDS, Recorder, Trace
from .vehicle import PRESETS, VehiclePreset

#: Controllers by ``controller.solver``: the cascade's MPC backends (``osqp``: the checked fast path,
#: ``ipopt``: the exact QCQP) and the ``cbf-qp`` baseline give ``v`` to the DFL law; all consume the
#: same :class:`~vtol_mj.mpc.MpcProblem`. The ``nmpc`` baseline drives the actuators itself.
BACKENDS = {"osqp": CheckedMpc, "ipopt": IpoptMpc, "cbf-qp": CbfQp}
BASELINES = {"nmpc": Nmpc}
log = logging.getLogger(__name__)


@lru_cache(maxsize=8)
def dfl_for(vehicle: VehiclePreset) -> DFL:
    """The compiled DFL of a vehicle (derivation and C build take about a second)."""
    return DFL(vehicle)


def scene_for(sc: Scenario) -> Scene:
    """The MuJoCo scene of a scenario: its vehicle preset and real obstacles."""
    return compose(PRESETS[sc.vehicle.preset], sc.spheres, timestep=sc.physics.timestep,
                   floor_height=sc.physics.floor_height, motor_tau=sc.disturbance.motor_tau)


@dataclass
class RunResult:
    """A run's summary, its scenario and its :class:`Trace` (whose arrays are also attributes)."""

    summary: dict[str, Any]
    scenario: Scenario
    trace: Trace

    def __getattr__(self, name):
        trace = self.__dict__.get("trace")
        if trace is None or name.startswith("_"):
            raise AttributeError(name)
        return getattr(trace, name)


class _Abort(Exception):
    pass


def _stats_ms(seconds: np.ndarray) -> dict[str, float | None]:
    if len(seconds) == 0:
        return {"median": None, "p95": None, "p99": None, "max": None}
    ms = 1e3 * np.asarray(seconds)
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max())}


def _state_at(j: int, tr: Trace, velocity: np.ndarray) -> np.ndarray:
    """The plant state ``x`` (12) after ``j`` physics steps (before the first: the start, at rest)."""
    pose, qvel = (tr.pose[j - 1], velocity[j - 1]) if j > 0 else (tr.start_pose, np.zeros(6))
    return np.concatenate([pose[:3], quat_to_euler_zyx(pose[3:]), qvel])


def summarize(sc: Scenario, plant: Plant, trace: Trace, *, reason: str | None, inflation: float,
              setup_time: float, wall_time: float) -> dict[str, Any]:
    """The summary metrics of a (possibly truncated) trace; see the README for each key."""
    c, o = sc.controller, sc.spheres.count
    poses = np.vstack([trace.start_pose, trace.pose])
    positions, quaternions = poses[:, :3], poses[:, 3:]
    times = np.concatenate([[0.0], trace.t_physics])
    goal = np.array(sc.goal.position)
    final_error = float(np.linalg.norm(positions[-1] - goal))
    outside = np.flatnonzero(np.linalg.norm(positions - goal, axis=1) > sc.goal.tolerance)
    time_to_goal = None  # first time within tolerance and staying there until the end
    if reason is None and len(trace.t_physics) and final_error <= sc.goal.tolerance:
        time_to_goal = float(times[outside[-1] + 1]) if len(outside) else 0.0
    min_center = float(plant.center_clearance(positions).min()) if o else None
    min_geom = float(plant.min_geometric_clearance(positions, quaternions).min()) if o else None
    lo, hi = plant.ctrl_range().T
    saturated = int(np.count_nonzero(np.any((trace.ctrl < lo) | (trace.ctrl > hi), axis=1)))
    contact_steps = int(np.count_nonzero(trace.contacts))
    d = PRESETS[sc.vehicle.preset].arm_length
    applied = trace.ctrl[np.all(np.isfinite(trace.ctrl), axis=1)]  # MuJoCo refuses a non-finite control
    torques = d * np.abs(applied[:, 1:])
    if reason is not None:
        outcome = "aborted"
    elif contact_steps > 0 or (min_geom is not None and min_geom < 0):
        outcome = "collided"
    elif time_to_goal is not None:
        outcome = "reached"
    else:
        outcome = "timeout"
    sim_time = len(trace.t_physics) * sc.physics.timestep
    pred = trace.prediction_error[np.isfinite(trace.prediction_error)]

    def worst(a):
        return float(np.max(a, initial=0.0))

    return {
        "scenario": sc.name,
        "vehicle": sc.vehicle.preset,
        "safety": c.safety,
        "solver": c.solver,
        "horizon": c.horizon,
        "gamma": c.gamma,
        "dt": c.dt,
        "inflate": c.inflate,
        "inflation": inflation,
        "noise_variance": sc.noise.variance,
        "noise_variances": sc.noise.variances().tolist(),
        "disturbance": sc.disturbance.model_dump(mode="json"),
        "seed": sc.noise.seed,
        "outcome": outcome,
        "reason": reason,
        "min_center_clearance": min_center,
        "min_geometric_clearance": min_geom,
        "contacts": contact_steps,
        "final_position_error": final_error,
        "time_to_goal": time_to_goal,
        "step_time_ms": _stats_ms(trace.step_time),
        "solve_time_ms": _stats_ms(trace.solve_time),
        "max_prediction_error": worst(pred),
        "max_constraint_violation": worst(trace.violation),
        "max_slack": worst(trace.slack),
        "failed_solves": int(np.count_nonzero(~trace.ok)),
        "slack_steps": int(np.count_nonzero(trace.used_slack)),
        "fallbacks": int(np.count_nonzero(trace.fallback != "")),
        "fallback_kinds": {kind: int(np.count_nonzero(trace.fallback == kind)) for kind in FALLBACK_KINDS},
        "terminal_horizon": c.terminal_horizon,
        "terminal_cbf_failures": int(np.count_nonzero(~trace.terminal_cbf)) if o else 0,
        "max_thrust": float(applied[:, 0].max()) if len(applied) else None,
        "max_torque": torques.max(axis=0).tolist() if len(applied) else None,
        "saturated_steps": saturated,
        "samples": len(trace.t),
        "physics_steps": len(trace.t_physics),
        "physics_timestep": sc.physics.timestep,
        "simulated_time_s": sim_time,
        "setup_time_s": setup_time,
        "wall_time_s": wall_time,
        "real_time_factor": sim_time / wall_time if wall_time > 0 else None,
        "vtol_mj_version": __version__,
    }


def run(scenario: Scenario, *, progress: Callable[[int, int], None] | None = None,
        recorder: Recorder | None = None, stop: Callable[[], str | None] | None = None,
        compiled: bool = True, **overrides) -> RunResult:
    """Run a scenario in MuJoCo; overrides as in :data:`vtol_mj.scenario.OVERRIDES`.

    Raises :class:`~vtol_mj.scenario.ScenarioError` before anything runs if the scenario
    cannot be flown (e.g. the airframe starts inside an obstacle). Once running, every
    ending — including Ctrl-C, ``stop()`` returning a reason (checked at every sample; what
    a signal handler should use, since an exception raised from a handler can land in a
    finalizer and be lost) and unexpected errors — gives a result with ``outcome``
    ``aborted`` and a ``reason``, and the recorder is always ended. ``compiled=False`` runs the
    physics-rate loop in Python (:mod:`vtol_mj.inner`; the same trajectory, slower).
    """
    sc = with_overrides(scenario, **overrides) if overrides else scenario
    with single_threaded():
        return _run(sc, progress=progress, recorder=recorder or Recorder(), stop=stop, compiled=compiled)


def _run(sc: Scenario, *, progress, recorder: Recorder, stop, compiled: bool) -> RunResult:
    setup_start = time.perf_counter()
    vehicle = PRESETS[sc.vehicle.preset]
    real = sc.spheres
    scene = scene_for(sc)
    plant = Plant(scene)
    dist = sc.disturbance
    plant.scale_inertia(1.0 + dist.mass_error_percent / 100.0, 1.0 + dist.inertia_error_percent / 100.0)
    c = sc.controller
    inflation = scene.bounding_radius if c.inflate else 0.0
    constrained = Spheres(real.centers, real.radii + inflation)
    problem = build_problem(
        delta=c.dt, horizon=c.horizon, q_chain=c.q_chain, q_yaw=c.q_yaw, r=c.r, v_max=(c.snap_max, c.yaw_acc_max),
        z_lo=[*c.position_min, c.yaw_min], z_hi=[*c.position_max, c.yaw_max], safety=c.safety, gamma=c.gamma,
        spheres=constrained, slack_penalty=c.slack_penalty, terminal_horizon=c.terminal_horizon, acc_max=c.acc_max,
    )
    goal = (sc.goal.position, sc.goal.yaw, sc.start.yaw)
    if c.solver in BASELINES:
        controller = Direct(dfl_for(vehicle), BASELINES[c.solver](vehicle, problem, plant.ctrl_range()), *goal)
    else:
        controller = Cascade(dfl_for(vehicle), FallbackChain(BACKENDS[c.solver](problem), c.max_slack), *goal)
    plant.reset(np.array(sc.start.position), sc.start.yaw, np.array([vehicle.hover_thrust, 0, 0, 0]))
    start_pose = plant.pose().copy()
    for j in range(real.count):
        if (g := plant.geometric_clearance(start_pose[:3], start_pose[3:], j)) < 0:
            raise ScenarioError(f"start.position: the vehicle's collision geometry intersects obstacles.{j} "
                                f"(clearance {g:.3f} m)")
    h, sub = plant.timestep, sc.substeps
    n = int(round(sc.duration / c.dt))
    o = real.count
    tr = Trace.empty(n, n * sub, o, controller.mpc.N, start_pose)
    velocity = np.full((n * sub, 6), np.nan)  # qvel after each physics step, for a delayed read
    substeps = substeps_for(plant, controller, tr, velocity, compiled=compiled)
    delay = dist.sensing_delay_steps
    rng = np.random.default_rng(sc.noise.seed)
    gust_phase = np.random.default_rng([sc.noise.seed, 1]).uniform(0.0, 2.0 * np.pi, 3)
    sigma = np.sqrt(sc.noise.variances())
    noisy = bool(np.any(sigma > 0))
    recorder.begin({
        "scenario": sc, "vehicle": vehicle, "scene": scene, "constrained": constrained, "inflation": inflation,
        "start_pose": start_pose, "ctrl_range": plant.ctrl_range(), "samples": n, "substeps": sub,
        "threads": thread_settings(),
    })
    setup_time = time.perf_counter() - setup_start

    reason = None
    k = i = 0  # samples and physics steps completed
    # Libraries loaded during the setup (the solvers' plug-ins) are held at one thread too.
    pinned = single_threaded()
    pinned.__enter__()
    wall_start = time.perf_counter()
    try:
        for k in range(n):
            if stop is not None and (why := stop()):
                raise _Abort(why)
            x = plant.state()
            if not np.all(np.isfinite(x)):
                raise _Abort("non-finite state read from MuJoCo")
            if bad := plant.warnings():
                raise _Abort(f"MuJoCo warning {', '.join(bad)} (simulation invalid)")
            t_step = time.perf_counter()
            xb_true = controller.read(x)
            if k > 0:
                tr.prediction_error[k] = controller.prediction_error(xb_true)
            sensed = x if delay == 0 else _state_at(i - delay, tr, velocity)
            result = controller.sample(sensed + sigma * rng.standard_normal(12) if noisy else sensed)
            plan = result.plan
            mpc_time = time.perf_counter() - t_step
            pose = plant.pose()
            tr.t[k], tr.xbar[k], tr.z[k], tr.v[k] = plant.time, xb_true, result.z, controller.v
            tr.center_clearance[k] = plant.center_clearance(pose[:3])
            tr.geometric_clearance[k] = [plant.geometric_clearance(pose[:3], pose[3:], j) for j in range(o)]
            tr.margin[k], tr.slack[k] = plan.margin[0], plan.slack.max(axis=0, initial=0.0)
            tr.violation[k], tr.ok[k], tr.status[k] = plan.violation, plan.ok, plan.status
            tr.used_slack[k], tr.fallback[k] = plan.used_slack, plan.fallback
            tr.terminal_cbf[k] = controller.terminal_cbf(plan)
            tr.iterations[k], tr.qp_iterations[k] = plan.iterations, plan.qp_iterations
            tr.solve_time[k], tr.plan_position[k] = plan.solve_time, controller.plan_positions(plan)
            i0 = i
            # Wind, piecewise constant over the sample (the controller does not know it).
            plant.apply_force(np.asarray(dist.wind_force) + dist.gust_amplitude
                              * np.sin(2.0 * np.pi * plant.time / dist.gust_period + gust_phase))
            done, dfl_time, singular = substeps(i0, sub, h)
            i += done
            if not np.all(np.isfinite(tr.ctrl[i0:i])):
                raise _Abort(f"non-finite control from the DFL law at t = {plant.time:.3f} s")
            if singular is not None:
                raise SingularDecouplingError(singular)
            tr.u[k] = tr.ctrl[i0]
            tr.step_time[k] = mpc_time + dfl_time
            recorder.sample(tr, k, slice(i0, i))
            if progress is not None:
                progress(k + 1, n)
        else:
            k = n
        if bad := plant.warnings():
            raise _Abort(f"MuJoCo warning {', '.join(bad)} (simulation invalid)")
    except (SingularDecouplingError, _Abort) as err:
        reason = str(err)
    except KeyboardInterrupt as err:
        reason = f"interrupted ({err})" if str(err) else "interrupted"
    except Exception as err:  # noqa: BLE001 - a run always ends with a summary and a closed log
        log.exception("run aborted by an unexpected error")
        reason = f"{type(err).__name__}: {err}"
    wall = time.perf_counter() - wall_start
    pinned.__exit__(None, None, None)
    trace = tr.truncated(k, i)
    summary = summarize(sc, plant, trace, reason=reason, inflation=inflation, setup_time=setup_time, wall_time=wall)
    recorder.end(summary)
    return RunResult(summary, sc, trace)
