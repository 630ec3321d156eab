"""The closed loop: scenario -> (scene, plant, controller) -> a trace and its summary.

The loop owns the timing: ``substeps = dt / timestep`` physics steps per MPC sample. At each
sample the controller reads the (noisy, possibly delayed) state; at each physics step its
physics-rate law drives the actuators (:mod:`vtol_mj.sim.inner`). Every pose is kept, so the
safety metrics of :func:`~vtol_mj.sim.metrics.summarize` are measured at the physics rate.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..model.dfl import SingularDecouplingError
from ..model.readout import pose_to_state
from .build import Setup, build
from .inner import substeps_for
from .metrics import Summary, summarize
from .scenario import Scenario, ScenarioError, with_overrides
from .threads import single_threaded, thread_settings
from .trace import Recorder, Trace

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """A run's summary, its scenario and its :class:`Trace` (whose arrays are also attributes)."""

    summary: Summary
    scenario: Scenario
    trace: Trace

    def __getattr__(self, name):
        trace = self.__dict__.get("trace")
        if trace is None or name.startswith("_"):
            raise AttributeError(name)
        return getattr(trace, name)


class _Abort(Exception):
    pass


#: A run whose controller gave no plan of its own (every solve failed, or it raised) in this many samples from
#: the start is stopped: what it would go on to measure is the fallback chain, not the controller.
STALLED_SAMPLES = 10
#: The abort reason while the log writer's own report is not known yet (:func:`log_failure`).
LOG_STOPPED = "the log writer stopped"
#: What a full disk (or a file size limit, or a quota) says.
DISK_FULL = ("No space left on device", "File too large", "Disk quota exceeded")


def log_failure(recorder) -> str:
    """The reason a run stopped for its log: the writer's report (it is waited for), ``disk full`` first
    where the disk was."""
    if hasattr(recorder, "close"):
        recorder.close()
    error = str(getattr(recorder, "error", "") or "")
    return f"disk full ({error})" if any(s in error for s in DISK_FULL) else f"{LOG_STOPPED} ({error})"


#: Bytes of trace per physics step (time, pose, four controls, contacts, velocity; and per obstacle, its centre)
#: and per sample (control-rate fields besides the plan), for :func:`check_memory`.
STEP_BYTES, STEP_OBSTACLE_BYTES, SAMPLE_BYTES = 8 * (1 + 7 + 4 + 1 + 6), 8 * 3, 8 * 80


def trace_bytes(sc: Scenario) -> int:
    """What a run's trace takes in memory [bytes], from its duration, sample and physics rates."""
    n = sc.samples
    per_sample = SAMPLE_BYTES + 8 * (sc.controller.horizon + 1) * 3 + 8 * 6 * sc.spheres.count
    return n * (per_sample + sc.substeps * (STEP_BYTES + STEP_OBSTACLE_BYTES * sc.spheres.count))


def check_memory(sc: Scenario) -> None:
    """Refuse a run whose trace would not fit in half the machine's memory (one line, before allocating)."""
    need = trace_bytes(sc)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    if need > total // 2:
        raise ScenarioError(
            f"duration: {sc.duration:g} s needs {need / 1e9:.3g} GB for its trace, more than half of this "
            f"machine's {total / 1e9:.3g} GB; shorten it or raise controller.dt / physics.timestep"
        )


def _state_at(j: int, tr: Trace, velocity: np.ndarray, com) -> np.ndarray:
    """The plant state ``x`` (12) after ``j`` physics steps (before the first: the start, at rest)."""
    pose, qvel = (tr.pose[j - 1], velocity[j - 1]) if j > 0 else (tr.start_pose, np.zeros(6))
    return pose_to_state(pose, qvel, com)


def run(
    scenario: Scenario,
    *,
    progress: Callable[[int, int], None] | None = None,
    recorder: Recorder | None = None,
    stop: Callable[[], str | None] | None = None,
    compiled: bool = True,
    ready: Callable[[], None] | None = None,
    trust_code: bool | None = None,
    **overrides,
) -> RunResult:
    """Run a scenario in MuJoCo; overrides as in :data:`vtol_mj.sim.scenario.OVERRIDES`.

    Raises :class:`~vtol_mj.sim.scenario.ScenarioError` before anything runs if the scenario
    cannot be flown (e.g. the airframe starts inside an obstacle). Once running, every
    ending — including Ctrl-C, ``stop()`` returning a reason (checked at every sample; what
    a signal handler should use, since an exception raised from a handler can land in a
    finalizer and be lost) and unexpected errors — gives a result with ``outcome``
    ``aborted`` and a ``reason``, and the recorder is always ended. ``compiled=False`` runs the
    physics-rate loop in Python (:mod:`vtol_mj.sim.inner`; the same trajectory, slower). ``ready()`` is
    called when the setup is done, before the recorder begins (the CLI's Ctrl-C cuts a setup short
    until then). Every
    thread pool is held at one thread for the whole run (:mod:`vtol_mj.sim.threads`). ``trust_code``: a
    ``module.py`` beside the scenario that ``controller.solver`` names is imported (its code runs) only with it
    (None: the environment's ``VTOL_MJ_TRUST_CODE=1``, :func:`vtol_mj.control.registry.trusted`).
    """
    sc = with_overrides(scenario, **overrides) if overrides else scenario
    check_memory(sc)
    with single_threaded():
        setup_start = time.perf_counter()
        setup = build(sc, trust_code)
        plant = setup.plant
        start_pose = plant.pose().copy()
        for j in range(sc.spheres.count):
            if (g := plant.geometric_clearance(start_pose, j)) < 0:
                at = " at t = 0" if j in plant.moving else ""
                raise ScenarioError(
                    f"start.position: the vehicle's collision geometry intersects obstacles.{j}{at} "
                    f"(clearance {g:.3f} m)"
                )
        if ready is not None:
            ready()
        recorder = recorder or Recorder()
        n = sc.samples
        recorder.begin(
            {
                "scenario": sc,
                "vehicle": setup.vehicle,
                "scene": setup.scene,
                "constrained": setup.problem.spheres,
                "inflation": setup.inflation,
                "start_pose": start_pose,
                "ctrl_range": plant.ctrl_range(),
                "samples": n,
                "substeps": sc.substeps,
                "threads": thread_settings(),
            }
        )
        setup_time = time.perf_counter() - setup_start
        # Libraries loaded during the setup (the solvers' plug-ins) are held at one thread too.
        with single_threaded():
            trace, reason, wall = _fly(setup, n, start_pose, recorder, progress, stop, compiled)
        if reason == LOG_STOPPED:
            reason = log_failure(recorder)

        def summary_of(reason: str | None) -> Summary:
            return summarize(
                sc, plant, trace, reason=reason, inflation=setup.inflation, setup_time=setup_time, wall_time=wall
            )

        summary = summary_of(reason)
        recorder.end(summary)
        if reason is None and getattr(recorder, "error", None):  # the writer failed after the last sample: it lagged
            summary = summary_of(log_failure(recorder))
        return RunResult(summary, sc, trace)


def _fly(setup: Setup, n: int, start_pose: np.ndarray, recorder: Recorder, progress, stop, compiled: bool):
    """The closed loop proper: ``n`` samples; returns the (truncated) trace, the abort reason or None,
    and the loop's wall time."""
    sc, plant, controller = setup.scenario, setup.plant, setup.controller
    dist = sc.disturbance
    h, sub, o = plant.timestep, sc.substeps, sc.spheres.count
    tr = Trace.empty(n, n * sub, o, controller.N, start_pose, setup.vehicle.com, plant.m.nu, sc.spheres.centers)
    velocity = np.full((n * sub, 6), np.nan)  # qvel after each physics step, for a delayed read
    substeps = substeps_for(plant, controller, tr, velocity, compiled=compiled)
    delay = dist.sensing_delay_steps
    rng = np.random.default_rng(sc.noise.seed)
    gust_phase = np.random.default_rng([sc.noise.seed, 1]).uniform(0.0, 2.0 * np.pi, 3)
    wind, gusty = np.asarray(dist.wind_force, dtype=float), dist.gust_amplitude != 0.0
    sigma = np.sqrt(sc.noise.variances())
    noisy = bool(np.any(sigma > 0))
    reason = None
    completed = i = 0  # samples and physics steps completed
    never_ok = True  # no sample so far had a plan of the controller's own
    wall_start = time.perf_counter()
    try:
        for k in range(n):
            if stop is not None and (why := stop()):
                raise _Abort(why)
            if getattr(recorder, "error", None):
                raise _Abort(LOG_STOPPED)
            x = plant.state()
            if not np.isfinite(x).all():
                raise _Abort("non-finite state read from MuJoCo")
            if bad := plant.warnings():
                raise _Abort(f"MuJoCo warning {', '.join(bad)} (simulation invalid)")
            t_step = time.perf_counter()
            xb_true = controller.read(x)
            if k > 0:
                tr.prediction_error[k] = controller.prediction_error(xb_true)
            sensed = x if delay == 0 else _state_at(i - delay, tr, velocity, setup.vehicle.com)
            z, plan = controller.sample(sensed + sigma * rng.standard_normal(12) if noisy else sensed, plant.time)
            mpc_time = time.perf_counter() - t_step
            pose = plant.pose()
            tr.t[k], tr.xbar[k], tr.z[k], tr.v[k] = plant.time, xb_true, z, controller.v
            at = None if plant.motion is None else plant.obstacle_centres(np.array([plant.time]))[0]
            tr.center_clearance[k] = plant.center_clearance(xb_true[:3], at)
            tr.geometric_clearance[k] = plant.geometric_clearances(pose, at)
            tr.margin[k], tr.slack[k] = plan.margin[0], plan.slack.max(axis=0, initial=0.0)
            tr.violation[k], tr.ok[k], tr.status[k] = plan.violation, plan.ok, plan.status
            tr.used_slack[k], tr.budget_cut[k], tr.fallback[k] = plan.used_slack, plan.budget_cut, plan.fallback
            tr.rejected[k], tr.error[k], tr.traceback[k] = plan.rejected, plan.error, plan.traceback
            tr.terminal_cbf[k] = controller.terminal_cbf(plan)
            tr.iterations[k], tr.qp_iterations[k] = plan.iterations, plan.qp_iterations
            tr.solve_time[k], tr.qp_time[k], tr.plan_position[k] = plan.solve_time, plan.qp_time, plan.positions
            tr.constrained_radius[k] = controller.constrained.at(0).radii
            i0 = i
            if plan.error and controller.output == "u":  # no fallback flies for it: the run stops here
                recorder.sample(tr, k, slice(i, i))
                completed = k + 1
                raise _Abort(f'the run stopped at t = {plant.time:.3f} s: a "u" controller has no fallback')
            # Wind, piecewise constant over the sample (the controller does not know it); a held force is not
            # written again (Plant.apply_force).
            plant.apply_force(
                wind + dist.gust_amplitude * np.sin(2.0 * np.pi * plant.time / dist.gust_period + gust_phase)
                if gusty
                else wind
            )
            t_sub = time.perf_counter()
            done, dfl_time, singular = substeps(i0, sub, h)
            tr.physics_time[k] = time.perf_counter() - t_sub - dfl_time
            i += done
            tr.u[k] = setup.vehicle.wrench(tr.ctrl[i0])
            tr.step_time[k] = mpc_time + dfl_time
            recorder.sample(tr, k, slice(i0, i))  # also a sample cut short below: the log holds what the trace does
            completed = k + 1
            if singular is not None:
                raise SingularDecouplingError(singular)
            if bad := plant.warnings():  # the step that raised it is not recorded (MuJoCo may have reset the state)
                step = f"the physics step to t = {(i + 1) * h:.3f} s"
                if not np.all(np.isfinite(tr.ctrl[i])):  # its controls, written before the step
                    raise _Abort(f"non-finite control from the DFL law in {step} (MuJoCo warning {', '.join(bad)})")
                raise _Abort(f"MuJoCo warning {', '.join(bad)} in {step} (simulation invalid)")
            never_ok = never_ok and not plan.ok
            if never_ok and completed >= STALLED_SAMPLES:
                raise _Abort(f"no plan of the controller's own in its first {completed} samples (its status: "
                             f"{plan.status}): the run stopped, it would measure the fallback chain alone")  # fmt: skip
            if progress is not None:
                progress(k + 1, n)
    except (SingularDecouplingError, _Abort) as err:
        reason = str(err)
    except KeyboardInterrupt as err:
        reason = f"interrupted ({err})" if str(err) else "interrupted"
    except Exception as err:
        log.exception("run aborted by an unexpected error")
        reason = f"{type(err).__name__}: {err}"
    return tr.truncated(completed, i), reason, time.perf_counter() - wall_start
