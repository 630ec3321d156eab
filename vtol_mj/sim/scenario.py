"""Scenario files: TOML, read with ``tomllib``, validated with pydantic.

Every field is typed and checked; unknown keys are rejected with a "did you
mean" hint. Any problem raises :class:`ScenarioError` with one line naming
``file: field``, which the CLI prints and exits 2 on. The types are strict: an
integer field takes a TOML integer, a float field an integer or a float, a
boolean only ``true``/``false``, a string only a string (``seed = true`` or
``horizon = "20"`` are refused, not converted). Positions and radii lie within
:data:`ARENA`, and the rates, weights and variances whose absurd values overflow
the numerics are bounded where they do.
"""

from __future__ import annotations

import difflib
import math
import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    field_validator,
    model_validator,
)

from ..control import registry
from ..control.options import NLP_SOLVER, FastPath, Method, libraries, method_name
from ..model.envelope import Agility
from ..model.motion import Motion, Obstacles
from ..model.problem import MpcSettings
from ..model.safety import Spheres
from .errors import ScenarioError
from .vehicles import PRESETS

__all__ = ["ScenarioError"]


#: Largest |coordinate| and radius [m] of a scenario's positions (start, goal, obstacles, bounds, floor):
#: squared distances overflow near 1e154 m (an obstacle at 1e300 m wrote Infinity into summary.json).
ARENA = 1e6
#: Largest weight, rate bound, variance and density: where 1e300 overflowed (the LQR's DARE, the
#: envelope's squared accelerations, the filter's noise covariance, MuJoCo's drag), 1e6 runs clean.
LARGE = 1e6


def _python_scalar(value: Any) -> Any:
    """A NumPy scalar as Python's (the Python API may pass ``np.int64``): still no bool for an integer."""
    return value.item() if isinstance(value, np.generic) else value


#: An integer: a TOML (or Python, or NumPy) integer, never a bool, a float or a string.
Int = Annotated[int, Strict(), BeforeValidator(_python_scalar)]  # Strict first: pydantic 2.6 refuses it after
Bool = Annotated[bool, Strict()]
Text = Annotated[str, Strict(), Field(min_length=1)]
FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Positive = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]
Coordinate = Annotated[float, Strict(), Field(ge=-ARENA, le=ARENA, allow_inf_nan=False)]
Vec3 = Annotated[tuple[Coordinate, Coordinate, Coordinate], Field()]
Force3 = Annotated[tuple[FiniteFloat, FiniteFloat, FiniteFloat], Field()]
Radius = Annotated[float, Strict(), Field(gt=0, le=ARENA, allow_inf_nan=False)]
#: A weight, a bound on a rate, a variance: 0 (or ``lo``) up to :data:`LARGE`.
Bounded = Annotated[float, Strict(), Field(ge=0, le=LARGE, allow_inf_nan=False)]
PositiveBounded = Annotated[float, Strict(), Field(gt=0, le=LARGE, allow_inf_nan=False)]
#: The weight on a chain's first state (position, yaw): the DARE needs it; below 1e-6 it failed.
LeadWeight = Annotated[float, Strict(), Field(ge=1e-6, le=LARGE, allow_inf_nan=False)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)


class Vehicle(_Section):
    """The vehicle flown: a preset of ``models/`` (default ``paper``), or a user's MJCF file (``mjcf``,
    relative to the scenario file; ``body`` names its free body when it has several)."""

    preset: Literal[tuple(PRESETS)] | None = None  # type: ignore[valid-type]
    mjcf: Text | None = None
    body: Text | None = None

    @model_validator(mode="after")
    def _one_source(self):
        if self.preset is not None and self.mjcf is not None:
            raise ValueError("give vehicle.preset or vehicle.mjcf, not both")
        if self.body is not None and self.mjcf is None:
            raise ValueError("vehicle.body names a free body of vehicle.mjcf, which is not given")
        return self

    @property
    def name(self) -> str:
        """What the summary calls it: the preset's name, or the MJCF file's."""
        return Path(self.mjcf).name if self.mjcf is not None else (self.preset or "paper")


class Pose(_Section):
    position: Vec3
    yaw: FiniteFloat = 0.0


class Goal(Pose):
    #: Radius [m] within which the goal counts as reached (and must stay).
    tolerance: Positive = 0.05


#: Most knots of an obstacle's ``path``.
MAX_PATH = 10_000
#: A path knot ``[t, x, y, z]``: a finite time [s] and a position within :data:`ARENA`.
Knot = Annotated[tuple[FiniteFloat, Coordinate, Coordinate, Coordinate], Field()]


class Obstacle(_Section):
    """A sphere: static at ``center``; moving at a constant ``velocity`` [m/s] from ``center`` at t = 0; or along a
    ``path`` of knots ``[t, x, y, z]`` (times strictly increasing, any sign; piecewise linear, held at its ends:
    at its first point before the first time, at its last after the last time; one point: static there), given
    instead of ``center`` (vtol_mj.model.motion; README: moving obstacles)."""

    center: Vec3 | None = None
    radius: Radius
    velocity: Vec3 | None = None
    path: Annotated[list[Knot], Field(min_length=1, max_length=MAX_PATH)] | None = None

    @model_validator(mode="after")
    def _one_motion(self):
        if self.path is not None:
            if self.center is not None or self.velocity is not None:
                raise ValueError("give center (and optionally velocity) or path, not both: a path gives the centre")
            times = [k[0] for k in self.path]
            bad = next((i for i in range(1, len(times)) if not times[i] > times[i - 1]), None)
            if bad is not None:
                raise ValueError(
                    f"path times must increase strictly: knot {bad} at t = {times[bad]:g} s follows "
                    f"t = {times[bad - 1]:g} s"
                )
        elif self.center is None:
            raise ValueError("give center (and optionally velocity) or path")
        return self

    @property
    def motion(self) -> Motion:
        """Its centre over time (vtol_mj.model.motion.Motion)."""
        if self.path is not None:
            return Motion.path(self.path)
        assert self.center is not None
        if self.velocity is not None:
            return Motion.constant_velocity(self.center, self.velocity)
        return Motion.static(self.center)

    @property
    def start(self) -> tuple[float, float, float]:
        """The centre at t = 0."""
        if self.center is not None:
            return self.center
        return tuple(float(x) for x in self.motion.centre(0.0))  # type: ignore[return-value]


#: The MPC's defaults (one set: the scenario's fields below take theirs from it).
_MPC = MpcSettings()


class Controller(_Section):
    """MPC settings; see :class:`vtol_mj.model.problem.MpcSettings` for the weights' meaning."""

    safety: Literal["cbf", "ed"] = _MPC.safety
    #: The method (vtol_mj.control.options.Method): rti (the fast path) or qcqp (the exact QCQP), the
    #: cascade's MPCs; cbf-qp, nmpc: the baselines; or a user's controller, "module:Class" or an entry-point
    #: name (vtol_mj.control.registry). The old names osqp and ipopt are read as rti and qcqp, with a note.
    solver: Text = Method.RTI.value
    #: The folder a user's controller module ("module:Class") is looked for in, relative to the scenario
    #: file's folder (default: that folder); a falsification's best.toml names the searched scenario's.
    module_dir: Text | None = None
    horizon: Annotated[Int, Field(ge=1, le=500)] = _MPC.horizon
    gamma: Annotated[float, Strict(), Field(gt=0, le=1, allow_inf_nan=False)] = _MPC.gamma
    #: The sample period [s], at most a second.
    dt: Annotated[float, Strict(), Field(gt=0, le=1, allow_inf_nan=False)] = _MPC.dt
    inflate: Bool = True
    q_chain: tuple[LeadWeight, Bounded, Bounded, Bounded] = _MPC.q_chain
    q_yaw: tuple[LeadWeight, Bounded] = _MPC.q_yaw
    r: tuple[PositiveBounded, PositiveBounded] = _MPC.r
    #: Bounds on |snap| [m/s^4] and |yaw acceleration| [rad/s^2] (the chains' input v); default:
    #: derived from the vehicle's actuators (vtol_mj.model.envelope; README: motor limits).
    snap_max: PositiveBounded | None = None
    yaw_acc_max: PositiveBounded | None = None
    position_min: Vec3 = _MPC.position_min
    position_max: Vec3 = _MPC.position_max
    #: Bound on |x, y, z acceleration| [m/s^2] (z3, z7, z11): keeps the tilt below pi/2 and the
    #: thrust positive (Assumption 2). A very large value gives the paper's formulation. Default:
    #: derived from the vehicle's actuators, at most 6 (vtol_mj.model.envelope).
    acc_max: tuple[PositiveBounded, PositiveBounded, PositiveBounded] | None = None
    yaw_min: FiniteFloat = _MPC.yaw_min
    yaw_max: FiniteFloat = _MPC.yaw_max
    slack_penalty: Positive = _MPC.slack_penalty
    #: Constraint-checking horizon N_c of the terminal constraints (Theorem 1); 0 = none.
    terminal_horizon: Annotated[Int, Field(ge=0, le=500)] = _MPC.terminal_horizon
    #: Noise-aware tightening: the constrained spheres grow by ``noise_margin * sigma_position`` [m]
    #: on top of the vehicle's bounding radius (sigma_position: the largest position noise, [noise]);
    #: at most 1e3, so that the growth stays within the arena.
    noise_margin: Annotated[float, Strict(), Field(ge=0, le=1e3, allow_inf_nan=False)] = 0.0
    #: What the controller knows of a moving obstacle's motion (vtol_mj.control.obstacles; README: moving
    #: obstacles): ``known``, the scenario's trajectory over the horizon; ``constant-velocity``, the observed
    #: centres moved on at the velocity estimated from the centres observed at the last samples.
    obstacle_model: Literal["known", "constant-velocity"] = "known"
    #: How the constrained spheres are tightened against the estimate's error: "static" (by noise_margin alone,
    #: the same every sample), or "covariance" — a chance constraint from the Kalman filter's posterior covariance
    #: (needs [estimator] kind = "kalman"): at each sample every radius at stage k grows by
    #: q(1 - risk) sqrt(lambda_max(P_pos,k)) on top of the static inflation (vtol_mj.control.estimator;
    #: README: the chance constraint).
    tightening: Literal["static", "covariance"] = "static"
    #: The covariance tightening's probability that the true position lies beyond its margin, per obstacle and
    #: stage (0 < risk < 0.5).
    risk: Annotated[float, Strict(), Field(gt=0, lt=0.5, allow_inf_nan=False)] = 1e-3
    #: The covariance tightening propagates the posterior k stages along the chain (the filter's time update, its
    #: process noise) for stage k's margin (true), or grows every stage by the posterior's own margin (false).
    propagate: Bool = True
    #: Largest slack [m] a plan may use on a scaled safety row before the fallback chain replaces
    #: it (vtol_mj.control.fallback); inf = only failed solves fall back. Default: the vehicle's
    #: bounding radius less its hull's (vtol_mj.sim.build.max_slack_for; README: the slack rule).
    max_slack: Annotated[float, Strict(), Field(gt=0)] | None = None
    #: The fast path (solver = "rti"): the QP library of each convexification, the cap on
    #: convexification iterations per sample, the wall-time budget of a sample's iterations [s]
    #: (default none: a cut depends on the machine, and a run's path would too), and whether a plan
    #: that fails the exact check is re-solved on IPOPT inside the loop
    #: (vtol_mj.control.options.FastPath; README: performance).
    qp_solver: Literal["daqp", "osqp"] = FastPath.qp_solver  # type: ignore[assignment]
    scp_iterations: Annotated[Int, Field(ge=1, le=50)] = FastPath.scp_iterations
    time_budget: Annotated[float, Strict(), Field(gt=0)] = FastPath.time_budget
    exact_fallback: Bool = FastPath.exact_fallback
    #: The NLP library of the nmpc baseline: fatrop (structure exploiting, the faster one here: README,
    #: performance) or ipopt (the exact QCQP, qcqp, runs on ipopt only).
    nlp_solver: Literal["fatrop", "ipopt"] = NLP_SOLVER  # type: ignore[assignment]

    @field_validator("solver", mode="before")
    @classmethod
    def _method(cls, value: Any) -> Any:
        return method_name(str(value)) if isinstance(value, str) else value

    @model_validator(mode="after")
    def _bounds_ordered(self):
        if any(lo >= hi for lo, hi in zip(self.position_min, self.position_max)) or self.yaw_min >= self.yaw_max:
            raise ValueError("position_min/yaw_min must be below position_max/yaw_max")
        return self

    def libraries(self) -> tuple[str | None, str | None]:
        """The QP and NLP libraries the method runs on (vtol_mj.control.options.libraries)."""
        return libraries(self.solver, self.qp_solver, self.nlp_solver, self.exact_fallback)

    def fast_path(self) -> FastPath:
        """The fast path's part of this section."""
        return FastPath(self.qp_solver, self.scp_iterations, self.exact_fallback, self.time_budget)

    def mpc_settings(self, bounds: Agility) -> MpcSettings:
        """The MPC part of this section, with the agility ``bounds`` (vtol_mj.model.envelope.agility
        of these fields and the vehicle) in place of the ones not given."""
        fields = {f: getattr(self, f) for f in MpcSettings.__dataclass_fields__}
        fields.update(acc_max=bounds.acc_max, snap_max=bounds.snap_max, yaw_acc_max=bounds.yaw_acc_max)
        return MpcSettings(**fields)


class Noise(_Section):
    """Gaussian feedback noise on the 12 states the MPC reads: ``variance`` on all of them, or per
    signal group where given (position [m^2], attitude [rad^2], velocity [(m/s)^2], rates [(rad/s)^2]),
    each at most :data:`LARGE`."""

    variance: Bounded = 0.0
    position: Bounded | None = None
    attitude: Bounded | None = None
    velocity: Bounded | None = None
    rates: Bounded | None = None
    seed: Annotated[Int, Field(ge=0, lt=2**63)] = 0

    def variances(self) -> np.ndarray:
        """Per-state variances (12,) in the plant's state order ``[p, eta, v, omega]``."""
        groups = (self.position, self.attitude, self.velocity, self.rates)
        return np.repeat([self.variance if g is None else g for g in groups], 3).astype(float)


class Estimator(_Section):
    """What the MPC reads: the measured ``z`` (``none``, the paper's), or a Kalman filter's estimate on
    the linear-equivalent chain (``kalman``, :mod:`vtol_mj.control.estimator`; the cascade only),
    which knows the feedback noise of ``[noise]``."""

    kind: Literal["none", "kalman"] = "none"
    #: Unmodelled snap of the x, y, z chains [m/s^4] and yaw acceleration [rad/s^2], standard deviations.
    process_std: tuple[PositiveBounded, PositiveBounded, PositiveBounded, PositiveBounded] = (1.0, 1.0, 1.0, 1.0)


class Disturbance(_Section):
    """Plant-side disturbances and model mismatch: MuJoCo has them, the controller's model does not."""

    #: Constant force on the vehicle in the world frame [N].
    wind_force: Force3 = (0.0, 0.0, 0.0)
    #: Gusts: on each world axis ``gust_amplitude * sin(2 pi t / gust_period + phase)`` [N], phases
    #: drawn from ``noise.seed``.
    gust_amplitude: NonNegative = 0.0
    gust_period: Positive = 2.0
    #: Plant mass and inertia relative to the preset the controller uses [%].
    mass_error_percent: Annotated[float, Strict(), Field(gt=-90, le=200, allow_inf_nan=False)] = 0.0
    inertia_error_percent: Annotated[float, Strict(), Field(gt=-90, le=200, allow_inf_nan=False)] = 0.0
    #: First-order lag of all four actuators, ``act_dot = (ctrl - act) / motor_tau`` [s]; 0 = none.
    motor_tau: Annotated[float, Strict(), Field(ge=0, le=1, allow_inf_nan=False)] = 0.0
    #: The MPC reads the state of this many physics steps ago (the DFL law reads the current one).
    sensing_delay_steps: Annotated[Int, Field(ge=0, le=10000)] = 0


class Physics(_Section):
    """MuJoCo's settings. The timestep and the RK4 integrator are the harness's (a vehicle file's own are
    replaced, and the summary says so); the air's ``density`` [kg/m^3] and ``viscosity`` [Pa s] (MuJoCo's
    fluid drag) are the vehicle file's ``<option>`` unless given here."""

    timestep: Annotated[float, Strict(), Field(gt=0, le=0.05, allow_inf_nan=False)] = 0.002
    floor_height: Coordinate | None = None
    density: Bounded | None = None
    viscosity: Bounded | None = None


#: Largest scenario file read [bytes]: a scenario is a few kB; anything larger is not one.
MAX_FILE_BYTES = 4 << 20


class Scenario(_Section):
    name: Annotated[str, Strict(), Field(min_length=1, max_length=100)]
    duration: Positive
    vehicle: Vehicle = Vehicle()
    start: Pose
    goal: Goal
    obstacles: list[Obstacle] = []
    controller: Controller = Controller()
    noise: Noise = Noise()
    estimator: Estimator = Estimator()
    disturbance: Disturbance = Disturbance()
    physics: Physics = Physics()
    #: The file's text, kept for logs; not a TOML key.
    source_text: str = Field(default="", exclude=True)
    #: The file's folder, where a user's controller module may sit; not a TOML key.
    source_dir: str = Field(default="", exclude=True)
    #: The ``[falsify]`` table (the search space and the requirement of ``vtol-mj falsify``, read by
    #: vtol_mj.studies.falsify): not flown, and not part of the resolved configuration.
    falsify: dict[str, Any] | None = Field(default=None, exclude=True)

    @field_validator("name")
    @classmethod
    def _name_is_plain(cls, v: str) -> str:
        if not all(ch.isalnum() or ch in "-_." for ch in v):
            raise ValueError("use letters, digits, '-', '_' or '.'")
        return v

    @model_validator(mode="after")
    def _consistent(self):
        ratio = self.controller.dt / self.physics.timestep
        if not math.isfinite(ratio) or abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ValueError(
                f"controller.dt ({self.controller.dt}) must be an integer multiple of "
                f"physics.timestep ({self.physics.timestep})"
            )
        if not math.isfinite(self.duration / self.controller.dt):
            raise ValueError(f"duration ({self.duration:g} s) holds too many controller.dt samples to count")
        c = self.controller
        for label, pose in (("start", self.start), ("goal", self.goal)):
            lo, hi = c.position_min, c.position_max
            if any(not a <= p <= b for p, a, b in zip(pose.position, lo, hi)):
                raise ValueError(f"{label}.position lies outside controller.position_min/position_max ({lo}, {hi})")
            for i, ob in enumerate(self.obstacles):
                if label == "goal" and ob.motion.moving:  # where a moving one is at the run's end: below
                    continue
                if math.dist(pose.position, ob.start) <= ob.radius:
                    at = " at t = 0" if ob.motion.moving else ""
                    raise ValueError(f"{label}.position lies inside obstacles.{i}{at}")
        for i, ob in enumerate(self.obstacles):
            motion = ob.motion
            if not motion.moving:
                continue
            end = motion.centre(self.duration)
            if ob.velocity is not None and np.abs(end).max() > ARENA:
                raise ValueError(
                    f"obstacles.{i}.velocity: the obstacle leaves the arena (|coordinate| <= {ARENA:g} m) "
                    f"before duration ({self.duration:g} s)"
                )
            if math.dist(self.goal.position, end) <= ob.radius:
                raise ValueError(f"goal.position lies inside obstacles.{i} at the run's end (t = {self.duration:g} s)")
        if c.tightening == "covariance" and self.estimator.kind == "none":
            raise ValueError(
                "controller.tightening: 'covariance' tightens by the Kalman filter's posterior covariance: "
                'give [estimator] kind = "kalman"'
            )
        try:
            registry.check(self.controller.solver, self.controller_dir or None)
        except ValueError as err:
            raise ValueError(f"controller.solver: {err}") from None
        return self

    @property
    def controller_dir(self) -> str:
        """The folder a user's controller module is looked for in: ``controller.module_dir`` from the scenario's
        folder, or that folder ("" for a scenario without a file)."""
        named = self.controller.module_dir
        return os.path.normpath(os.path.join(self.source_dir, named)) if named else self.source_dir

    @property
    def spheres(self) -> Spheres:
        """The real obstacles as arrays (a moving one's centre at t = 0)."""
        return Spheres(
            np.array([o.start for o in self.obstacles], dtype=float).reshape(-1, 3),
            np.array([o.radius for o in self.obstacles], dtype=float),
        )

    @property
    def motion(self) -> Obstacles:
        """The real obstacles' motions (vtol_mj.model.motion.Obstacles)."""
        return Obstacles(tuple(o.motion for o in self.obstacles), self.spheres.radii)

    @property
    def moving(self) -> bool:
        """Whether any obstacle moves."""
        return any(o.motion.moving for o in self.obstacles)

    @property
    def samples(self) -> int:
        """MPC samples of the run: ``round(duration / controller.dt)``."""
        return round(self.duration / self.controller.dt)

    @property
    def substeps(self) -> int:
        """Physics steps per MPC sample."""
        return round(self.controller.dt / self.physics.timestep)

    def config(self) -> dict[str, Any]:
        """The resolved configuration (every default filled in) as plain data."""
        return self.model_dump(mode="json")


#: The one registry of short override names (the CLI's flags, ``run(**overrides)``, sweep grid keys)
#: and the scenario fields they set; any field can also be named by its dotted path.
OVERRIDES = {
    "safety": "controller.safety",
    "solver": "controller.solver",
    "qp_solver": "controller.qp_solver",
    "nlp_solver": "controller.nlp_solver",
    "horizon": "controller.horizon",
    "gamma": "controller.gamma",
    "noise_var": "noise.variance",
    "seed": "noise.seed",
    "duration": "duration",
    "terminal_horizon": "controller.terminal_horizon",
}


def _field_names(model: type[BaseModel], loc: tuple) -> list[str]:
    """Allowed keys at the location of an unknown key."""
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        ann: Any = model.model_fields[part].annotation
        ann = getattr(ann, "__args__", (ann,))[0] if getattr(ann, "__origin__", None) is list else ann
        if not (isinstance(ann, type) and issubclass(ann, BaseModel)):
            return []
        model = ann
    return [n for n in model.model_fields if n not in ("source_text", "source_dir")]


#: The longest list of allowed keys an unknown key's message spells out [characters]; the rest are counted.
ALLOWED_CHARS = 160


def unknown_key(key: str, names: list[str]) -> str:
    """The message for an unknown ``key`` where ``names`` are allowed: the closest name, if one is close, and the
    allowed names, as many as fit :data:`ALLOWED_CHARS` (then ``... and N more``), so that the line stays short."""
    hint = difflib.get_close_matches(key, names, n=1)
    shown: list[str] = []
    for name in names:
        if len(", ".join([*shown, name])) > ALLOWED_CHARS:
            break
        shown.append(name)
    more = f", ... and {len(names) - len(shown)} more" if len(shown) < len(names) else ""
    return f"unknown key{'; did you mean ' + repr(hint[0]) + '?' if hint else ''} (allowed: {', '.join(shown)}{more})"


def _one_line(err: ValidationError, origin: str) -> str:
    errors = sorted(err.errors(), key=lambda e: e["type"] != "extra_forbidden")
    e = errors[0]
    loc = tuple(e["loc"])
    field = ".".join(str(p) for p in loc)
    if e["type"] == "extra_forbidden":
        msg = unknown_key(str(loc[-1]), _field_names(Scenario, loc))
    else:
        msg = e["msg"].replace("Value error, ", "")
        if e["type"] == "missing":
            msg = "required field is missing"
    return f"{origin}: {field}: {msg}" if field else f"{origin}: {msg}"


def from_dict(
    data: dict[str, Any], origin: str = "<scenario>", source_text: str = "", source_dir: str = ""
) -> Scenario:
    """Validate a scenario given as a dict (as parsed from TOML)."""
    try:
        return Scenario.model_validate({"source_text": source_text, "source_dir": source_dir, **data})
    except ValidationError as err:
        raise ScenarioError(_one_line(err, origin)) from None


#: The scenarios that come with the package (``vtol_mj/scenarios``, also ``scenarios/`` in a checkout).
BUNDLED = Path(str(resources.files("vtol_mj") / "scenarios"))


def bundled() -> list[str]:
    """Names of the bundled scenarios (``paper``, ``paper-rotors``, ...), for ``load_scenario(name)``."""
    return sorted(p.stem for p in BUNDLED.glob("*.toml"))


def scenario_path(path: str | Path) -> Path:
    """``path`` itself, or for a bare name that is no file here (``paper``, ``paper.toml``) the bundled
    scenario of that name."""
    path = Path(path)
    if not path.exists() and len(path.parts) == 1 and path.suffix in ("", ".toml"):
        candidate = BUNDLED / f"{path.stem}.toml"
        if candidate.is_file():
            return candidate
    return path


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (or a bundled scenario by name: :func:`bundled`)."""
    path = scenario_path(path)
    if not path.is_file():
        why = "no such file" if not path.exists() else "not a regular file"
        hint = f" (bundled scenarios: {', '.join(bundled())})" if len(path.parts) == 1 and not path.exists() else ""
        raise ScenarioError(f"{path}: cannot read: {why}{hint}")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise ScenarioError(
            f"{path}: {path.stat().st_size} bytes: larger than a scenario ({MAX_FILE_BYTES >> 20} MB at most)"
        )
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark (Windows editors write one) dropped
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(f"{path}: cannot read: {getattr(err, 'strerror', None) or err}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: invalid TOML: {err}") from None
    except RecursionError:  # tomllib nests by recursion
        raise ScenarioError(f"{path}: invalid TOML: arrays or tables nested too deeply") from None
    for private in ("source_text", "source_dir"):
        if private in data:
            raise ScenarioError(f"{path}: {private}: unknown key")
    return from_dict(data, str(path), text, str(path.resolve().parent))


def set_field(data: dict, dotted: str, value: Any) -> None:
    """Set ``data[a][b]...`` for a dotted field name ``"a.b..."`` (list indices are integers);
    :class:`ScenarioError` if there is no such place."""
    *path, last = dotted.split(".")
    node: Any = data
    for i, part in enumerate(path):
        try:
            node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
        except (IndexError, ValueError):
            raise ScenarioError(f"{dotted}: no such field ({'.'.join(path[: i + 1])})") from None
    if isinstance(node, list):
        try:
            node[int(last)] = value
        except (IndexError, ValueError):
            raise ScenarioError(f"{dotted}: no such field") from None
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ScenarioError(f"{dotted}: no such field")


def with_overrides(scenario: Scenario, origin: str = "override", **overrides: Any) -> Scenario:
    """A copy of ``scenario`` with the named overrides (see :data:`OVERRIDES`), re-validated."""
    data = scenario.model_dump(mode="python")
    for key, value in overrides.items():
        if value is None:
            continue
        if key not in OVERRIDES:
            raise ScenarioError(f"{origin}: {key}: unknown override (allowed: {', '.join(OVERRIDES)})")
        set_field(data, OVERRIDES[key], value)
    return from_dict(data, origin, scenario.source_text, scenario.source_dir)
