"""Controllers by name: the built-in ones, and the user's (``module:Class`` or an entry point).

Built in (``controller.solver``, :class:`~vtol_mj.control.options.Method`): ``rti`` (the checked fast path:
the real-time iteration on ``qp_solver``, its plan checked exactly), ``qcqp`` (the exact QCQP on IPOPT) and the
``cbf-qp`` baseline give ``v`` to the DFL law, each inside the fallback chain; the ``nmpc`` baseline (on
``nlp_solver``) drives the actuators itself. Any other name is a user's controller
(:mod:`vtol_mj.control.protocol`).
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import inspect
import os
import sys
import time
import traceback
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..model.plan import Plan, one_step_plan
from ..model.problem import MpcProblem
from ..model.safety import Spheres, constraint_margin
from ..model.state import Z_YAW
from ..model.vehicle import Vehicle
from .options import NLP_SOLVER, FastPath, Method
from .protocol import Context, Observation

if TYPE_CHECKING:
    from ..model.dfl import DFL
    from .cascade import Cascade, Direct
    from .estimator import ChainKalman, CovarianceTightening
    from .fallback import MpcBackend
    from .nmpc import Nmpc


def _checked(problem: MpcProblem, fast_path: FastPath) -> MpcBackend:
    from .checked import CheckedMpc

    return CheckedMpc(problem, fast_path)


def _qcqp(problem: MpcProblem, fast_path: FastPath) -> MpcBackend:
    from .qcqp import QcqpMpc

    return QcqpMpc(problem)


def _cbfqp(problem: MpcProblem, fast_path: FastPath) -> MpcBackend:
    from .cbfqp import CbfQp

    return CbfQp(problem)


def _nmpc(vehicle: Vehicle, problem: MpcProblem, ctrl_range: np.ndarray, nlp_solver: str = NLP_SOLVER) -> Nmpc:
    from .nmpc import Nmpc

    return Nmpc(vehicle, problem, ctrl_range, nlp_solver=nlp_solver)


#: The cascade's built-in planners of ``v``: factories of a problem and the fast path's settings (the
#: solver libraries are imported when one is built, so that validating a scenario stays light).
BACKENDS: dict[str, Callable[[MpcProblem, FastPath], MpcBackend]] = {
    Method.RTI: _checked,
    Method.QCQP: _qcqp,
    Method.CBF_QP: _cbfqp,
}
#: Built-in controllers of the actuators.
DIRECT: dict[str, Callable[..., Nmpc]] = {Method.NMPC: _nmpc}
BUILTIN = (*BACKENDS, *DIRECT)
#: Entry-point group under which packages register controllers by name.
ENTRY_POINTS = "vtol_mj.controllers"


#: Set to 1 to trust the Python modules that scenarios name beside them (the CLI's ``--trust-code`` sets it, so
#: that a sweep's workers inherit it).
TRUST_ENV = "VTOL_MJ_TRUST_CODE"
#: The folder of the bundled scenarios: its modules (the example controller) are the package's own code.
PACKAGE_DIR = Path(__file__).resolve().parents[1]


def trusted(trust_code: bool | None) -> bool:
    """``trust_code``, or where it is None, the environment's :data:`TRUST_ENV`."""
    return bool(trust_code) if trust_code is not None else os.environ.get(TRUST_ENV) == "1"


def _parts(name: str) -> tuple[str, str]:
    """``module:Class`` split and checked: a dotted Python name and an identifier (never a path)."""
    module_name, sep, attr = name.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(
            f"{name!r} is neither a built-in controller ({', '.join(BUILTIN)}), an entry point of "
            f"{ENTRY_POINTS}, nor 'module:Class'"
        )
    if not all(part.isidentifier() for part in module_name.split(".")) or not attr.isidentifier():
        raise ValueError(f"{name!r}: 'module:Class' takes a dotted module name and a class name, not a path")
    return module_name, attr


def module_file(module_name: str, search_dir: str | Path | None) -> Path | None:
    """``module.py`` in the scenario's folder ``search_dir``, or the package ``module/__init__.py`` there, if
    there is one."""
    if not search_dir:
        return None
    stem = Path(search_dir) / module_name.replace(".", "/")
    return next((p for p in (stem.with_name(stem.name + ".py"), stem / "__init__.py") if p.is_file()), None)


def _installed(module_name: str) -> bool:
    """Whether an installed module of that name exists, found without importing anything (not even a
    parent package) and not in the working directory."""
    path = [p for p in sys.path if p and os.path.abspath(p) != os.getcwd()]
    parts = module_name.split(".")
    for depth in range(len(parts)):
        spec = importlib.machinery.PathFinder.find_spec(".".join(parts[: depth + 1]), path)
        if spec is None:
            return False
        path = list(spec.submodule_search_locations or [])
    return True


def _entry_point(name: str):
    return next((ep for ep in metadata.entry_points(group=ENTRY_POINTS) if ep.name == name), None)


def check(name: str, search_dir: str | Path | None = None) -> None:
    """``ValueError`` (one line) unless ``name`` is built in, an entry point, or ``module:Class`` whose module is
    a file in ``search_dir`` (the scenario's :attr:`~vtol_mj.sim.scenario.Scenario.controller_dir`) or installed.
    Nothing is imported (a scenario read from a log is checked too)."""
    if name in BUILTIN or _entry_point(name) is not None:
        return
    module_name, _ = _parts(name)
    if module_file(module_name, search_dir) is None and not _installed(module_name):
        stem = module_name.replace(".", "/")
        beside = f"no {stem}.py or {stem}/__init__.py in {search_dir}" if search_dir else "not found"
        raise ValueError(f"cannot import {module_name!r} ({beside}, and no installed module of that name)")


def _where(err: BaseException, cls_file: str | None) -> str:
    """``file.py:line`` of the innermost frame of the traceback in the controller's own file (else the last)."""
    frames = traceback.extract_tb(err.__traceback__)
    mine = [f for f in frames if cls_file and Path(f.filename) == Path(cls_file)]
    if not (mine or frames):
        return ""
    frame = (mine or frames)[-1]
    return f" ({Path(frame.filename).name}:{frame.lineno})"


def _one_line(text: str, limit: int = 200) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _raised(err: BaseException, cls_file: str | None) -> str:
    """What a user's code raised, one line: ``ValueError: message (file.py:line)``."""
    return _one_line(f"{type(err).__name__}: {err}") + _where(err, cls_file)


def resolve(name: str, search_dir: str | Path | None = None, trust_code: bool | None = None) -> type:
    """The class a user's controller name stands for; ``ValueError`` (one line) if there is none.

    ``name`` is an entry point of :data:`ENTRY_POINTS`, or ``module:Class`` — ``module.py`` or the package
    ``module/__init__.py`` in ``search_dir`` (the scenario file's folder: imported only with ``trust_code``,
    :func:`trusted`, or from the bundled scenarios; its folder is then put on ``sys.path``, for the modules it
    imports beside it; ``package.module`` is imported through its package, so its relative imports work), else
    an installed module (not one in the working directory).
    """
    if (ep := _entry_point(name)) is not None:
        return ep.load()
    module_name, attr = _parts(name)
    path = module_file(module_name, search_dir)
    if path is not None and not trusted(trust_code) and not path.resolve().is_relative_to(PACKAGE_DIR):
        raise ValueError(
            f"{name!r} is the Python file {path} beside the scenario: flying the scenario runs it. If you trust it, "
            f"pass --trust-code (vtol_mj.run(..., trust_code=True), or {TRUST_ENV}=1)"
        )
    top, _, rest = module_name.partition(".")
    package = module_file(top, search_dir) if rest and path is not None else None
    if package is not None and package.name != "__init__.py":
        package = None  # ``top.py`` and a folder ``top/``: the file is loaded alone, as before
    key = f"vtol_mj_user.{(package or path).resolve()}" if path is not None else module_name
    full = f"{key}.{rest}" if package is not None else key
    try:
        if full in sys.modules:
            module = sys.modules[full]
        elif path is not None:
            beside = package.parent.parent if package is not None else path.parent
            if (folder := str(beside.resolve())) not in sys.path:  # its own imports of modules beside it
                sys.path.insert(0, folder)
            module = sys.modules.get(key) or _load_file(key, package or path)
            if package is not None:  # a module of a package beside the scenario: imported through the package
                module = importlib.import_module(full)
        elif _installed(module_name):
            module = importlib.import_module(module_name)
        else:
            raise ModuleNotFoundError(f"no module named {module_name!r}")
    except (Exception, SystemExit) as err:  # a module that fails half-way is not kept (nor its package's)
        for loaded in [n for n in sys.modules if n == key or n.startswith(f"{key}.")]:
            sys.modules.pop(loaded, None)
        raise ValueError(f"cannot import {module_name!r} ({_raised(err, str(path) if path else None)})") from None
    cls = getattr(module, attr, None)
    if not isinstance(cls, type):
        raise ValueError(f"{module_name!r} has no class {attr!r}")
    if getattr(cls, "output", None) not in ("v", "u"):
        raise ValueError(f"{name}: the class needs output = 'v' (the chains' input) or 'u' (the actuators)")
    return cls


def _load_file(key: str, path: Path):
    """The module (a package if ``path`` is an ``__init__.py``: its relative imports work) of the file ``path``,
    under the name ``key`` in ``sys.modules``."""
    package = [str(path.parent)] if path.name == "__init__.py" else None
    spec = importlib.util.spec_from_file_location(key, path, submodule_search_locations=package)
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    sys.modules[key] = module
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def _source_file(cls: type) -> str | None:
    try:
        return inspect.getsourcefile(cls)
    except TypeError:
        return None


class PlugIn:
    """A user's controller, called so that its failure is data, not a crash: whatever it raises (``SystemExit``
    included; ``KeyboardInterrupt`` still stops the run) or returns that is not ``size`` finite numbers becomes a
    one-line error, and the first time each error is seen, its traceback."""

    def __init__(self, controller, size: int):
        self.controller, self.size = controller, size
        self._file = _source_file(type(controller))
        self._seen: set[str] = set()

    def __call__(self, obs: Observation) -> tuple[np.ndarray, str, str]:
        """``(output, error, traceback)``: the output (NaN where it failed), the error ("" if none) and its
        traceback ("" if none or already seen)."""
        try:
            out = self.controller(obs)
        except KeyboardInterrupt:
            raise
        except BaseException as err:
            error = f"raised {_raised(err, self._file)}"
            return self._failed(error, "".join(traceback.format_exception(err)))
        error = invalid_output(out, self.size)
        if error:
            return self._failed(error, "")
        return np.asarray(out, dtype=float).reshape(self.size), "", ""

    def _failed(self, error: str, trace: str) -> tuple[np.ndarray, str, str]:
        first = error not in self._seen
        self._seen.add(error)
        return np.full(self.size, np.nan), error, (trace or error) if first else ""


def invalid_output(out: Any, size: int) -> str:
    """Why ``out`` is not ``size`` finite numbers (one line), or "" if it is."""
    what = "None" if out is None else f"a {type(out).__name__}"
    if out is None or isinstance(out, (str, bytes, dict)):
        return f"returned {what} instead of {size} numbers"
    try:
        a = np.asarray(out, dtype=float)
    except (TypeError, ValueError):
        return f"returned {what} instead of {size} numbers"
    if a.size != size:
        return f"returned shape {a.shape} instead of {size} numbers"
    if not np.all(np.isfinite(a)):
        return f"returned non-finite numbers {_one_line(np.array2string(a.ravel(), precision=3))}"
    return ""


class UserChain:
    """A user's ``"v"`` controller as a backend of the fallback chain: one input, a one-step plan."""

    N = 1

    def __init__(self, controller, problem: MpcProblem):
        self.call, self.problem = PlugIn(controller, 4), problem
        self.obs: Observation | None = None

    def warm_start(self, plan: Plan | None) -> None:
        """Nothing to warm."""

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray, spheres: Spheres | None = None) -> Plan:
        t0 = time.perf_counter()
        v, error, trace = self.call(self.obs)  # type: ignore[arg-type]
        return one_step_plan(
            self.problem,
            z0,
            v,
            spheres,
            status="controller error" if error else "user",
            iterations=0,
            qp_iterations=0,
            solve_time=time.perf_counter() - t0,
            ok=not error,
            error=error,
            traceback=trace,
        )


def _user_direct(controller, problem: MpcProblem, size: int):
    call = PlugIn(controller, size)

    def plan(obs: Observation) -> Plan:
        t0 = time.perf_counter()
        u, error, trace = call(obs)
        x = np.vstack([obs.x, obs.x])  # no prediction: the measured state, held
        margin = constraint_margin(x[:, :3], obs.constrained, problem.safety, problem.gamma)
        return Plan(u[None, :], np.zeros_like(margin), margin, 0.0, "controller error" if error else "user",
                    0, 0, time.perf_counter() - t0, not error, x=x, error=error, traceback=trace)  # fmt: skip

    return plan


def build_user(name: str, context: Context, search_dir: str | Path | None, trust_code: bool | None):
    """The user's controller, built as ``Class(context)``; what its constructor raises is a one-line ValueError."""
    cls = resolve(name, search_dir, trust_code)
    try:
        return cls(context)
    except KeyboardInterrupt:
        raise
    except BaseException as err:
        raise ValueError(
            f"{name}: building it, {cls.__name__}(context), raised {_raised(err, _source_file(cls))}"
        ) from None


def controller_for(
    name: str,
    *,
    dfl: DFL,
    problem: MpcProblem,
    vehicle: Vehicle,
    ctrl_range: np.ndarray,
    obstacles: Spheres,
    goal_position,
    goal_yaw: float,
    start_yaw: float,
    max_slack: float,
    search_dir: str | Path | None = None,
    fast_path: FastPath | None = None,
    estimator: ChainKalman | None = None,
    tightening: CovarianceTightening | None = None,
    nlp_solver: str = NLP_SOLVER,
    trust_code: bool | None = None,
    moving: bool = False,
) -> Cascade | Direct:
    """The closed loop's controller for ``controller.solver = name``; ``estimator``: what the cascade's
    planner reads instead of the measured ``z`` (a direct controller reads the measured state); ``tightening``:
    the cascade's covariance tightening of the constrained spheres (None: static); ``moving``: some obstacle moves
    (a user's ``"v"`` controller's fallback chain then replans with the fast path, :class:`FallbackChain`)."""
    from .cascade import Cascade, Direct
    from .fallback import FallbackChain

    common = dict(
        problem=problem, obstacles=obstacles, goal_position=goal_position, goal_yaw=goal_yaw, start_yaw=start_yaw
    )
    if name in DIRECT:
        nmpc = DIRECT[name](vehicle, problem, ctrl_range, nlp_solver)
        return Direct(
            dfl,
            lambda obs: nmpc.solve(obs.x, obs.goal, obs.z_ref[Z_YAW], obs.constrained),
            ctrl_range=ctrl_range,
            stages=nmpc.N,
            **common,
        )
    if name in BACKENDS:
        chain = FallbackChain(BACKENDS[name](problem, fast_path or FastPath()), max_slack, moving=moving)
        return Cascade(dfl, lambda obs: chain.solve(obs.z, obs.z_ref, obs.goal, obs.constrained), stages=chain.N,
                       estimator=estimator, tightening=tightening, **common)  # fmt: skip
    user = build_user(name, Context(problem, vehicle, np.asarray(ctrl_range, float), obstacles), search_dir, trust_code)
    if user.output == "u":
        return Direct(dfl, _user_direct(user, problem, vehicle.n_actuators), ctrl_range=ctrl_range, stages=1, **common)
    backend = UserChain(user, problem)
    replan = BACKENDS[Method.RTI](problem, fast_path or FastPath()) if moving else None
    chain = FallbackChain(backend, max_slack, replan, moving)

    def planner(obs: Observation) -> Plan:
        backend.obs = obs
        return chain.solve(obs.z, obs.z_ref, obs.goal, obs.constrained)

    return Cascade(dfl, planner, stages=chain.N, estimator=estimator, tightening=tightening, **common)
