"""The physics-rate inner loop of a sample: control law, actuation, ``mj_step``, records.

For each of the sample's physics steps: read the plant state, apply the controller's
physics-rate law (the cascade's DFL law ``Abar^-1 (v - b)`` at the step's midpoint and the
thrust double integrator, or the NMPC's held input), step MuJoCo, and record the time, pose,
controls and vehicle-obstacle contacts into the trace.

:class:`CompiledSubsteps` runs the cascade's loop as C — the CasADi-generated DFL law and
MuJoCo's C API in one translation unit, built once into the cache of :mod:`vtol_mj.codegen` and
linked against the ``libmujoco`` the ``mujoco`` package ships — so a physics step costs about
``mj_step`` itself instead of ~40 us of Python. :class:`PythonSubsteps` is the same loop in
Python: for the NMPC baseline, and where no C compiler is found. Both give the same trajectory
(a test compares them to 1e-9).
"""

from __future__ import annotations

import ctypes
import glob
import os
import subprocess
import time
import warnings
from functools import lru_cache

import mujoco
import numpy as np

from .codegen import build_library, casadi_source, find_compiler
from .controller import Cascade
from .dfl import DFL, MIN_COS, SingularDecouplingError
from .plant import Plant
from .trace import Trace

#: The loop; appended to CasADi's source of ``dfl_held`` (which defines ``casadi_real``).
LOOP_SOURCE = r"""
#include <time.h>
#include <mujoco/mujoco.h>

static double py_mod(double a, double b) {  /* Python's float %: the result has the sign of b */
  double r = fmod(a, b);
  if (r != 0.0 && ((b < 0.0) != (r < 0.0))) r += b;
  return r;
}

static double wrap_angle(double a) { return py_mod(a + M_PI, 2.0 * M_PI) - M_PI; }

static double now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

/* n physics steps of the cascade. xbar (14, in/out): the controller's extended state (thrust
   states and unwrapped yaw kept across calls). geom_kind: 1 vehicle, 2 obstacle, else 0.
   Returns the number of steps done, or -(j + 1) if Abar is singular before step j (not taken). */
int vtol_substeps(const mjModel* m, mjData* d, int qa, int va, int n, double h, const double* v,
                  double* xbar, const unsigned char* geom_kind, double min_thrust, double min_cos,
                  double* w, long long* iw, double* t_out, double* pose_out, double* qvel_out,
                  double* ctrl_out, long long* contacts_out, double* law_time) {
  double ubar[4], hh = h;
  const casadi_real* arg[3] = {xbar, v, &hh};
  casadi_real* res[1] = {ubar};
  for (int j = 0; j < n; j++) {
    double t0 = now();
    const double* q = d->qpos + qa;
    const double* qv = d->qvel + va;
    double qw = q[3], qx = q[4], qy = q[5], qz = q[6];
    double s = 2.0 * (qw * qy - qz * qx);
    double psi = atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz));
    xbar[0] = q[0]; xbar[1] = q[1]; xbar[2] = q[2];
    xbar[3] = atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy));
    xbar[4] = asin(s < -1.0 ? -1.0 : (s > 1.0 ? 1.0 : s));
    xbar[5] = xbar[5] + wrap_angle(psi - xbar[5]);
    for (int i = 0; i < 3; i++) { xbar[6 + i] = qv[i]; xbar[11 + i] = qv[3 + i]; }
    if (!(xbar[9] > min_thrust && fabs(cos(xbar[4])) > min_cos && fabs(cos(xbar[3])) > min_cos))
      return -(j + 1);
    dfl_held(arg, res, iw, w, 0);
    double zeta = xbar[9], zeta_dot = xbar[10], U1 = ubar[0];
    d->ctrl[0] = zeta + 0.5 * h * zeta_dot + h * h / 6.0 * U1;
    d->ctrl[1] = ubar[1]; d->ctrl[2] = ubar[2]; d->ctrl[3] = ubar[3];
    xbar[9] = zeta + h * zeta_dot + 0.5 * h * h * U1;
    xbar[10] = zeta_dot + h * U1;
    *law_time += now() - t0;
    for (int i = 0; i < 4; i++) ctrl_out[4 * j + i] = d->ctrl[i];
    mj_step(m, d);
    t_out[j] = d->time;
    for (int i = 0; i < 7; i++) pose_out[7 * j + i] = d->qpos[qa + i];
    for (int i = 0; i < 6; i++) qvel_out[6 * j + i] = d->qvel[va + i];
    long long c = 0;
    for (int i = 0; i < d->ncon; i++) {
      int g1 = d->contact[i].geom[0], g2 = d->contact[i].geom[1];
      if (g1 >= 0 && g2 >= 0 &&
          ((geom_kind[g1] == 1 && geom_kind[g2] == 2) || (geom_kind[g1] == 2 && geom_kind[g2] == 1))) c++;
    }
    contacts_out[j] = c;
  }
  return n;
}
"""


class PythonSubsteps:
    """The inner loop in Python, for any controller with ``actuation(x, h)``.

    Besides the trace's physics-rate arrays it fills ``velocity`` (m, 6): the free joint's
    ``qvel`` after each step (for a delayed read of the state).
    """

    def __init__(self, plant: Plant, controller, trace: Trace, velocity: np.ndarray):
        self.plant, self.controller, self.trace, self.velocity = plant, controller, trace, velocity

    def __call__(self, i0: int, n: int, h: float) -> tuple[int, float, str | None]:
        """Run physics steps ``i0 .. i0 + n - 1``; returns (steps done, law time [s], singular reason or None)."""
        plant, tr, law = self.plant, self.trace, 0.0
        for j in range(n):
            t0 = time.perf_counter()
            try:
                u = self.controller.actuation(plant.state(), h)
            except SingularDecouplingError as err:
                return j, law, str(err)
            law += time.perf_counter() - t0
            plant.actuate(u)
            plant.step()
            i = i0 + j
            tr.t_physics[i], tr.pose[i], tr.ctrl[i] = plant.time, plant.pose(), u
            self.velocity[i] = plant.state()[6:12]
            tr.contacts[i] = plant.obstacle_contacts()
        return n, law, None


def _mujoco_flags() -> tuple[str, ...]:
    root = os.path.dirname(mujoco.__file__)
    libs = sorted(glob.glob(os.path.join(root, "libmujoco.so*")))
    if not libs:
        raise FileNotFoundError(f"no libmujoco.so* in {root}")
    return (f"-I{os.path.join(root, 'include')}", f"-L{root}", f"-l:{os.path.basename(libs[0])}",
            f"-Wl,-rpath,{root}")


@lru_cache(maxsize=8)
def _loop_function(dfl: DFL, compiler: str):
    """The compiled loop of one DFL (generated, built or found in the cache once per process)."""
    source = casadi_source(dfl.held_fn) + LOOP_SOURCE
    fn = ctypes.CDLL(str(build_library("vtol_substeps", source, compiler, _mujoco_flags()))).vtol_substeps
    fn.restype = ctypes.c_int
    return fn


def _ptr(a: np.ndarray, offset: int = 0) -> ctypes.c_void_p:
    return ctypes.c_void_p(a.ctypes.data + offset * a.strides[0])


class CompiledSubsteps:
    """The cascade's inner loop as C (see the module docstring); same call as :class:`PythonSubsteps`."""

    def __init__(self, plant: Plant, controller: Cascade, trace: Trace, velocity: np.ndarray, compiler: str):
        dfl = controller.dfl
        self._fn = _loop_function(dfl, compiler)
        self.plant, self.controller, self.trace, self.velocity = plant, controller, trace, velocity
        m = plant.m
        kind = np.zeros(m.ngeom, dtype=np.uint8)
        kind[np.asarray(plant.scene.vehicle_geoms, dtype=int)] = 1
        kind[np.asarray(plant.scene.obstacle_geoms, dtype=int)] = 2
        self._kind = kind
        self._w = np.zeros(max(dfl.held_fn.sz_w(), 1))
        self._iw = np.zeros(max(dfl.held_fn.sz_iw(), 1), dtype=np.int64)
        self._law = ctypes.c_double(0.0)
        free = plant.free_joint
        self._fixed = (ctypes.c_void_p(m._address), ctypes.c_void_p(plant.d._address),
                       ctypes.c_int(int(m.jnt_qposadr[free])), ctypes.c_int(int(m.jnt_dofadr[free])))
        self._limits = (ctypes.c_double(dfl.min_thrust), ctypes.c_double(MIN_COS))
        for name, a, dtype in (("t_physics", trace.t_physics, np.float64), ("pose", trace.pose, np.float64),
                               ("ctrl", trace.ctrl, np.float64), ("contacts", trace.contacts, np.int64),
                               ("velocity", velocity, np.float64)):
            if a.dtype != dtype or not a.flags.c_contiguous:
                raise TypeError(f"{name} must be C-contiguous {np.dtype(dtype).name}")

    def __call__(self, i0: int, n: int, h: float) -> tuple[int, float, str | None]:
        c, tr = self.controller, self.trace
        self._law.value = 0.0
        done = self._fn(*self._fixed, ctypes.c_int(n), ctypes.c_double(h), _ptr(c.v), _ptr(c.xbar),
                        _ptr(self._kind), *self._limits, _ptr(self._w), _ptr(self._iw), _ptr(tr.t_physics, i0),
                        _ptr(tr.pose, i0), _ptr(self.velocity, i0), _ptr(tr.ctrl, i0), _ptr(tr.contacts, i0),
                        ctypes.byref(self._law))
        c.sync_yaw()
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
