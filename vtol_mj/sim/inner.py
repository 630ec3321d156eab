"""The physics-rate inner loop of a sample: control law, actuation, ``mj_step``, records.

For each of the sample's physics steps: the controller's physics-rate law (the cascade's
:meth:`~vtol_mj.model.dfl.DFL.step`: the pose read into ``xbar``, the guard, the DFL law at the
step's midpoint and the thrust integrator; or a direct controller's held command), MuJoCo's
step, and the time, pose, controls and vehicle-obstacle contacts recorded into the trace. Moving
obstacles (mocap bodies) are put where their motion has them at each step's start time before it is
taken (:func:`obstacle_steps`), and their centres at the step's end, the recorded pose's time, go into the trace.

:class:`CompiledSubsteps` runs the cascade's loop as C: ``inner_loop.c`` around CasADi's C of
that same law, in one translation unit built once into the cache of
:mod:`vtol_mj.model.codegen` and linked against the ``libmujoco`` the ``mujoco`` package ships,
so a physics step costs about ``mj_step`` itself instead of ~40 us of Python.
:class:`PythonSubsteps` is the same loop in Python (for direct controllers, and where no C
compiler is found), calling the same generated law; a test compares their trajectories.
"""

from __future__ import annotations

import ctypes
import glob
import os
import subprocess
import time
import warnings
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from ..control.cascade import Cascade
from ..model.codegen import build_library, casadi_source, find_compiler
from ..model.dfl import DFL, STEP_CTRL, STEP_FLAGS, STEP_NEXT, STEP_READ, SingularDecouplingError
from ..model.state import N_XBAR
from .plant import Plant
from .trace import Trace

#: The loop around the generated law (appended to CasADi's source of ``vtol_step_law`` and :func:`loop_defines`).
LOOP_SOURCE = Path(__file__).with_name("inner_loop.c")
#: The most actuators the compiled loop drives (``VTOL_MAX_NU`` of ``inner_loop.c``).
MAX_ACTUATORS = 64


def loop_defines() -> str:
    """The ``#define`` lines ``inner_loop.c`` is compiled with, from the Python constants: the size of ``xbar``
    (:data:`~vtol_mj.model.state.N_XBAR`), where each part of the law's output starts
    (:data:`~vtol_mj.model.dfl.STEP_READ` .. :data:`~vtol_mj.model.dfl.STEP_CTRL`) and :data:`MAX_ACTUATORS`."""
    values = {
        "VTOL_NXBAR": N_XBAR,
        "VTOL_READ": STEP_READ.start,
        "VTOL_NEXT": STEP_NEXT.start,
        "VTOL_FLAGS": STEP_FLAGS.start,
        "VTOL_CTRL": STEP_CTRL.start,
        "VTOL_MAX_NU": MAX_ACTUATORS,
    }
    return "".join(f"#define {name} {int(value)}\n" for name, value in values.items())


def obstacle_steps(plant: Plant, trace: Trace, i0: int, n: int, h: float) -> np.ndarray | None:
    """For steps ``i0 .. i0 + n - 1`` from the plant's time: the ``mocap_pos`` rows (n, n_mocap * 3) at each
    step's start, and ``trace.obstacle_position`` filled at each step's end; None when no obstacle moves."""
    if plant.motion is None:
        return None
    times = np.cumsum(np.r_[plant.time, np.full(n, h)])  # MuJoCo's clock, t += h step by step (io.channels too)
    centres = plant.obstacle_centres(times)
    trace.obstacle_position[i0 : i0 + n] = centres[1:]
    return plant.mocap_positions(centres[:-1])


class PythonSubsteps:
    """The inner loop in Python, for any controller with ``actuation(pose, qvel, h)``.

    Besides the trace's physics-rate arrays it fills ``velocity`` (m, 6): the free joint's
    ``qvel`` after each step (for a delayed read of the state).
    """

    def __init__(self, plant: Plant, controller, trace: Trace, velocity: np.ndarray):
        self.plant, self.controller, self.trace, self.velocity = plant, controller, trace, velocity

    def __call__(self, i0: int, n: int, h: float) -> tuple[int, float, str | None]:
        """Run physics steps ``i0 .. i0 + n - 1``; returns (steps done, law time [s], singular reason or None).
        A step that raises a MuJoCo warning ends the call before it is recorded (fewer steps done)."""
        plant, tr, law = self.plant, self.trace, 0.0
        warned = plant.warning_count()
        mocap = obstacle_steps(plant, tr, i0, n, h)
        for j in range(n):
            t0 = time.perf_counter()
            try:
                u = self.controller.actuation(plant.pose(), plant.qvel(), h)
            except SingularDecouplingError as err:
                return j, law, str(err)
            law += time.perf_counter() - t0
            i = i0 + j
            plant.actuate(u)
            tr.ctrl[i] = u  # before the step, as the compiled loop: a step MuJoCo warns about keeps its controls
            if mocap is not None:
                plant.d.mocap_pos.flat[:] = mocap[j]
            plant.step()
            if plant.warning_count() != warned:
                return j, law, None
            tr.t_physics[i], tr.pose[i] = plant.time, plant.pose()
            self.velocity[i] = plant.qvel()
            tr.contacts[i] = plant.obstacle_contacts()
        return n, law, None


def _mujoco_flags() -> tuple[str, ...]:
    root = os.path.dirname(mujoco.__file__)
    libs = sorted(glob.glob(os.path.join(root, "libmujoco.so*")))
    if not libs:
        raise FileNotFoundError(f"no libmujoco.so* in {root}")
    return (f"-I{os.path.join(root, 'include')}", f"-L{root}", f"-l:{os.path.basename(libs[0])}", f"-Wl,-rpath,{root}")


@lru_cache(maxsize=8)
def _loop_function(dfl: DFL, compiler: str):
    """The compiled loop of one DFL (generated, built or found in the cache once per process)."""
    source = casadi_source(dfl.step_fn) + loop_defines() + LOOP_SOURCE.read_text()
    fn = ctypes.CDLL(str(build_library("vtol_substeps", source, compiler, _mujoco_flags()))).vtol_substeps
    fn.restype = ctypes.c_int
    return fn


def _ptr(a: np.ndarray, offset: int = 0) -> ctypes.c_void_p:
    return ctypes.c_void_p(a.ctypes.data + offset * a.strides[0])


class CompiledSubsteps:
    """The cascade's inner loop as C (see the module docstring); same call as :class:`PythonSubsteps`."""

    def __init__(self, plant: Plant, controller: Cascade, trace: Trace, velocity: np.ndarray, compiler: str):
        dfl = controller.dfl
        if plant.m.nu > MAX_ACTUATORS:
            raise OSError(f"the compiled loop drives at most {MAX_ACTUATORS} actuators, not {plant.m.nu}")
        self._fn = _loop_function(dfl, compiler)
        self.plant, self.controller, self.trace, self.velocity = plant, controller, trace, velocity
        m = plant.m
        kind = np.zeros(m.ngeom, dtype=np.uint8)
        kind[np.asarray(plant.scene.vehicle_geoms, dtype=int)] = 1
        kind[np.asarray(plant.scene.obstacle_geoms, dtype=int)] = 2
        self._kind = kind
        self._w = np.zeros(max(dfl.step_fn.sz_w(), 1))
        self._iw = np.zeros(max(dfl.step_fn.sz_iw(), 1), dtype=np.int64)
        self._law = ctypes.c_double(0.0)
        free = plant.free_joint
        self._fixed = (
            ctypes.c_void_p(m._address),
            ctypes.c_void_p(plant.d._address),
            ctypes.c_int(int(m.jnt_qposadr[free])),
            ctypes.c_int(int(m.jnt_dofadr[free])),
            ctypes.c_int(int(m.nu)),
        )
        outputs = (
            ("t_physics", trace.t_physics, np.float64),
            ("pose", trace.pose, np.float64),
            ("velocity", velocity, np.float64),
            ("ctrl", trace.ctrl, np.float64),
            ("contacts", trace.contacts, np.int64),
        )
        for name, a, dtype in outputs:
            if a.dtype != dtype or not a.flags.c_contiguous:
                raise TypeError(f"{name} must be C-contiguous {np.dtype(dtype).name}")
        # Addresses taken once (the arrays live as long as the trace): a step's rows are at base + i0 * stride.
        self._outputs = [(a.ctypes.data, a.strides[0]) for _, a, _ in outputs]
        self._buffers = (_ptr(self._kind), _ptr(self._w), _ptr(self._iw))

    def __call__(self, i0: int, n: int, h: float) -> tuple[int, float, str | None]:
        c = self.controller
        self._law.value = 0.0
        mocap = obstacle_steps(self.plant, self.trace, i0, n, h)
        done = self._fn(
            *self._fixed,
            ctypes.c_int(n),
            ctypes.c_double(h),
            _ptr(c.v),
            _ptr(c.xbar),
            *self._buffers,
            *(ctypes.c_void_p(base + i0 * stride) for base, stride in self._outputs),
            ctypes.c_void_p(None) if mocap is None else _ptr(mocap),
            ctypes.c_int(0 if mocap is None else self.plant.m.nmocap),
            ctypes.byref(self._law),
        )
        if done < 0:
            try:
                c.dfl.check_regular(c.xbar)
            except SingularDecouplingError as err:
                return -done - 1, self._law.value, str(err)
            raise RuntimeError("the compiled loop and DFL.check_regular disagree on regularity")
        return done, self._law.value, None


def substeps_for(plant: Plant, controller, trace: Trace, velocity: np.ndarray, *, compiled: bool = True):
    """The compiled loop for the cascade where a C compiler is found, else the Python one."""
    if compiled and isinstance(controller, Cascade):
        compiler = find_compiler()
        if compiler is not None:
            try:
                return CompiledSubsteps(plant, controller, trace, velocity, compiler)
            except (OSError, subprocess.CalledProcessError) as err:
                warnings.warn(f"compiled inner loop unavailable ({err}); using Python", stacklevel=2)
    return PythonSubsteps(plant, controller, trace, velocity)
