"""Controllers by name: the built-in ones, and the user's (``module:Class`` or an entry point).

Built in (``controller.solver``): ``osqp`` (the checked fast path: OSQP, and the exact QCQP on
IPOPT when its plan fails the exact check), ``ipopt`` (the exact QCQP) and the ``cbf-qp``
baseline give ``v`` to the DFL law, each inside the fallback chain; the ``nmpc`` baseline drives
the actuators itself. Any other name is a user's controller (:mod:`vtol_mj.control.protocol`).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..model.plan import Plan, one_step_plan
from ..model.problem import MpcProblem
from ..model.safety import Spheres, constraint_margin
from ..model.state import Z_YAW
from ..model.vehicle import Vehicle
from .options import FastPath
from .protocol import Context, Observation

if TYPE_CHECKING:
    from ..model.dfl import DFL
    from .cascade import Cascade, Direct
    from .estimator import ChainKalman


def _checked(problem: MpcProblem, fast_path: FastPath) -> Any:
    from .checked import CheckedMpc

    return CheckedMpc(problem, fast_path)


def _ipopt(problem: MpcProblem, fast_path: FastPath) -> Any:
    from .ipopt_mpc import IpoptMpc

    return IpoptMpc(problem)


def _cbfqp(problem: MpcProblem, fast_path: FastPath) -> Any:
    from .cbfqp import CbfQp

    return CbfQp(problem)


def _nmpc(vehicle: Vehicle, problem: MpcProblem, ctrl_range: np.ndarray, nlp_solver: str = "fatrop") -> Any:
    from .nmpc import Nmpc

    return Nmpc(vehicle, problem, ctrl_range, nlp_solver=nlp_solver)


#: The cascade's built-in planners of ``v``: factories of a problem and the fast path's settings (the
#: solver libraries are imported when one is built, so that validating a scenario stays light).
BACKENDS = {"osqp": _checked, "ipopt": _ipopt, "cbf-qp": _cbfqp}
#: Built-in controllers of the actuators.
DIRECT = {"nmpc": _nmpc}
BUILTIN = (*BACKENDS, *DIRECT)
#: Entry-point group under which packages register controllers by name.
ENTRY_POINTS = "vtol_mj.controllers"


def resolve(name: str, search_dir: str | Path | None = None) -> type:
    """The class a user's controller name stands for; ``ValueError`` (one line) if there is none.

    ``name`` is an entry point of :data:`ENTRY_POINTS`, or ``module:Class`` — an installed
    module, else ``module.py`` in ``search_dir`` (the scenario file's folder).
    """
    for ep in metadata.entry_points(group=ENTRY_POINTS):
        if ep.name == name:
            return ep.load()
    module_name, sep, attr = name.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(
            f"{name!r} is neither a built-in controller ({', '.join(BUILTIN)}), an entry point of "
            f"{ENTRY_POINTS}, nor 'module:Class'"
        )
    path = module_path(module_name, search_dir)
    key = f"vtol_mj_user.{path.resolve()}"
    try:
        if key in sys.modules:
            module = sys.modules[key]
        elif path.is_file():
            spec = importlib.util.spec_from_file_location(key, path)
            module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
            sys.modules[key] = module
            spec.loader.exec_module(module)  # type: ignore[union-attr]
        else:
            module = importlib.import_module(module_name)
    except Exception as err:
        sys.modules.pop(key, None)
        raise ValueError(f"cannot import {module_name!r} ({type(err).__name__}: {err})") from None
    cls = getattr(module, attr, None)
    if not isinstance(cls, type):
        raise ValueError(f"{module_name!r} has no class {attr!r}")
    if getattr(cls, "output", None) not in ("v", "u"):
        raise ValueError(f"{name}: the class needs output = 'v' (the chains' input) or 'u' (the actuators)")
    return cls


def module_path(module_name: str, search_dir: str | Path | None = None) -> Path:
    """Where a user's module sits beside the scenario: ``search_dir/a/b.py`` for ``a.b`` (loaded from there
    by :func:`resolve` when that file exists)."""
    return Path(search_dir or ".") / (module_name.replace(".", "/") + ".py")


def check(name: str, search_dir: str | Path | None = None) -> None:
    """``ValueError`` (one line) unless ``name`` is built in or resolves to a controller class."""
    if name not in BUILTIN:
        resolve(name, search_dir)


class UserChain:
    """A user's ``"v"`` controller as a backend of the fallback chain: one input, a one-step plan."""

    N = 1

    def __init__(self, controller, problem: MpcProblem):
        self.controller, self.problem = controller, problem
        self.obs: Observation | None = None

    def warm_start(self, plan: Plan | None) -> None:
        """Nothing to warm."""

    def solve(self, z0: np.ndarray, z_ref: np.ndarray, goal: np.ndarray) -> Plan:
        t0 = time.perf_counter()
        v = np.asarray(self.controller(self.obs), dtype=float).reshape(4)
        ok = bool(np.all(np.isfinite(v)))
        return one_step_plan(
            self.problem,
            z0,
            v,
            status="user" if ok else "non-finite input",
            iterations=0,
            qp_iterations=0,
            solve_time=time.perf_counter() - t0,
            ok=ok,
        )


def _user_direct(controller, problem: MpcProblem):
    def plan(obs: Observation) -> Plan:
        t0 = time.perf_counter()
        u = np.asarray(controller(obs), dtype=float).reshape(1, 4)
        x = np.vstack([obs.x, obs.x])  # no prediction: the measured state, held
        margin = constraint_margin(x[:, :3], problem.spheres, problem.safety, problem.gamma)
        ok = bool(np.all(np.isfinite(u)))
        return Plan(
            u,
            np.zeros_like(margin),
            margin,
            0.0,
            "user" if ok else "non-finite input",
            0,
            0,
            time.perf_counter() - t0,
            ok,
            x=x,
        )

    return plan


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
    nlp_solver: str = "fatrop",
) -> Cascade | Direct:
    """The closed loop's controller for ``controller.solver = name``; ``estimator``: what the cascade's
    planner reads instead of the measured ``z`` (a direct controller reads the measured state)."""
    from .cascade import Cascade, Direct
    from .fallback import FallbackChain

    common = dict(
        problem=problem, obstacles=obstacles, goal_position=goal_position, goal_yaw=goal_yaw, start_yaw=start_yaw
    )
    if name in DIRECT:
        nmpc = DIRECT[name](vehicle, problem, ctrl_range, nlp_solver)
        return Direct(
            dfl,
            lambda obs: nmpc.solve(obs.x, obs.goal, obs.z_ref[Z_YAW]),
            ctrl_range=ctrl_range,
            stages=nmpc.N,
            **common,
        )
    if name in BACKENDS:
        chain = FallbackChain(BACKENDS[name](problem, fast_path or FastPath()), max_slack)
        return Cascade(dfl, lambda obs: chain.solve(obs.z, obs.z_ref, obs.goal), stages=chain.N, estimator=estimator,
                       **common)  # fmt: skip
    user = resolve(name, search_dir)(Context(problem, vehicle, np.asarray(ctrl_range, float), obstacles))
    if user.output == "u":
        return Direct(dfl, _user_direct(user, problem), ctrl_range=ctrl_range, stages=1, **common)
    backend = UserChain(user, problem)
    chain = FallbackChain(backend, max_slack)

    def planner(obs: Observation) -> Plan:
        backend.obs = obs
        return chain.solve(obs.z, obs.z_ref, obs.goal)

    return Cascade(dfl, planner, stages=chain.N, estimator=estimator, **common)
