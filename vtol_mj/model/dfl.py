"""Dynamic feedback linearization (Sec. IV) derived exactly by automatic differentiation.

Outputs ``h(xbar) = (x, y, z, psi)`` have vector relative degree ``r = (4, 4, 4, 2)``
on the extended model. With Lie derivatives ``L_f lambda = (d lambda / d xbar) f``:

* ``Phi(xbar) = [h_i, L_f h_i, ..., L_f^{r_i - 1} h_i]_{i=1..4}`` (eq. 26-1), the
  linearizing coordinates ``z`` (14 states);
* the decoupling matrix ``Abar_ij = L_{g_j} L_f^{r_i - 1} h_i`` (eq. 25-1);
* ``b_i = L_f^{r_i} h_i``, so that ``z^(r) = b + Abar ubar``  (eq. 27);
* the DFL law ``ubar = Abar^-1 (v - b)`` (eq. 25-1), which renders
  ``z_dot = A_z z + B_z v`` (eq. 28): four integrator chains.

Nothing is copied from the printed matrices, which contain typos.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from . import dynamics
from .codegen import compile_function
from .readout import extend, state_of_pose
from .state import N_V, N_XBAR, N_Z, OUTPUT_INDEX, RELATIVE_DEGREE, Z_OUTPUT, ZETA, ZETA_DOT
from .vehicle import Vehicle

#: Thrust below this fraction of hover makes Abar ill-conditioned (det ~ zeta^2).
MIN_THRUST_FRACTION = 1e-3
#: |cos(theta)| or |cos(phi)| below this is treated as the pi/2 singularity.
MIN_COS = 1e-3


class SingularDecouplingError(ValueError):
    """The decoupling matrix ``Abar`` is singular: thrust near 0 or |theta|, |phi| near pi/2."""


def lie_derivative(lam: ca.SX, x: ca.SX, vector_field: ca.SX) -> ca.SX:
    """``L_f lambda = (d lambda / d x) f`` (Sec. II)."""
    return ca.mtimes(ca.jacobian(lam, x), vector_field)


def linear_equivalent() -> tuple[np.ndarray, np.ndarray]:
    """``A_z, B_z`` of eq. 28: block-diagonal integrator chains of lengths (4, 4, 4, 2)."""
    A = np.zeros((N_Z, N_Z))
    B = np.zeros((N_Z, len(RELATIVE_DEGREE)))
    for j, (start, r) in enumerate(zip(Z_OUTPUT, RELATIVE_DEGREE)):
        A[start : start + r - 1, start + 1 : start + r] = np.eye(r - 1)
        B[start + r - 1, j] = 1.0
    return A, B


@dataclass(frozen=True)
class LieTerms:
    """Symbolic ``Phi``, ``Abar`` and ``b = L_f^r h`` of the extended model."""

    model: dynamics.AffineModel
    Phi: ca.SX
    Abar: ca.SX
    b: ca.SX


def lie_terms(vehicle: Vehicle) -> LieTerms:
    """Derive ``Phi``, ``Abar``, ``b`` for the extended model of ``vehicle`` (exact AD)."""
    model = dynamics.extended(vehicle)
    xbar = model.x
    chains, rows_A, rows_b = [], [], []
    for idx, r in zip(OUTPUT_INDEX, RELATIVE_DEGREE):
        lam = xbar[idx]
        for _ in range(r):
            chains.append(lam)
            lam_prev, lam = lam, lie_derivative(lam, xbar, model.f)
        rows_A.append(ca.mtimes(ca.jacobian(lam_prev, xbar), model.G))
        rows_b.append(lam)
    return LieTerms(model, ca.vertcat(*chains), ca.vertcat(*rows_A), ca.vertcat(*rows_b))


#: Layout of :meth:`DFL.step`'s output: the state read, the state after the step (thrust states
#: advanced), the two regularity flags, then the actuators' controls (as many as the vehicle has).
STEP_READ, STEP_NEXT = slice(0, N_XBAR), slice(N_XBAR, 2 * N_XBAR)
STEP_FLAGS, STEP_CTRL = slice(2 * N_XBAR, 2 * N_XBAR + 2), slice(2 * N_XBAR + 2, None)


def regularity(xbar: ca.SX, min_thrust: float) -> ca.SX:
    """The guard of the DFL law: ``[thrust_ok, attitude_ok]`` (1.0 or 0.0).

    ``det Abar = zeta^2 cos(phi) / (m^3 det(J) cos(theta))`` vanishes with the thrust
    ``zeta`` and with ``cos(phi)``; the ZYX kinematics ``W(eta)^-1`` need ``cos(theta) != 0``
    (Assumption 2). Regular: ``zeta > min_thrust`` and ``|cos phi|, |cos theta| > MIN_COS``.
    """
    phi, theta = xbar[3], xbar[4]
    return ca.vertcat(
        xbar[ZETA] > min_thrust, ca.logic_and(ca.fabs(ca.cos(theta)) > MIN_COS, ca.fabs(ca.cos(phi)) > MIN_COS)
    )


def thrust_integrator(zeta, zeta_dot, U1, h):
    """The dynamic extension's double integrator ``zeta_ddot = U1`` over a step of ``h`` with ``U1``
    held, exactly: the step's mean thrust (what MuJoCo is given) and ``(zeta, zeta_dot)`` after it::

        mean = zeta + h zeta_dot / 2 + h^2 U1 / 6
        zeta+ = zeta + h zeta_dot + h^2 U1 / 2,   zeta_dot+ = zeta_dot + h U1
    """
    return (zeta + 0.5 * h * zeta_dot + h * h / 6.0 * U1, zeta + h * zeta_dot + 0.5 * h * h * U1, zeta_dot + h * U1)


@dataclass(eq=False)
class DFL:
    """Numeric DFL for one vehicle: ``Phi``, ``Abar``, ``b`` and the law, compiled once.

    :meth:`step` is the whole physics-rate law and runs at every physics step; ``Phi`` a few
    times per sample. The law's wrench ``[u1, tau]`` goes to the actuators through the vehicle's
    inverse allocation ``B^+`` inside :meth:`step`. Both run as generated C code (see
    :mod:`vtol_mj.model.codegen`), so a call costs a few microseconds instead of a CasADi call's
    60-70; the compiled inner loop (:mod:`vtol_mj.sim.inner`) runs the C of :attr:`step_fn` itself.
    """

    vehicle: Vehicle
    terms: LieTerms = field(init=False, repr=False)

    def __post_init__(self):
        self.terms = lie_terms(self.vehicle)
        self.min_thrust = MIN_THRUST_FRACTION * self.vehicle.hover_thrust
        xbar = self.terms.model.x
        v = ca.SX.sym("v", N_V)
        ubar = ca.solve(self.terms.Abar, v - self.terms.b)
        self._phi = ca.Function("Phi", [xbar], [self.terms.Phi])
        self._decoupling = ca.Function("decoupling", [xbar], [self.terms.Abar, self.terms.b])
        self._law_fn = ca.Function("dfl_law", [xbar, v], [ubar])
        # Midpoint evaluation for a step of h s with the input held (MuJoCo's zero-order hold):
        # u = law(xbar + h/2 xbar_dot(xbar, law(xbar, v)), v), second-order accurate in h.
        h = ca.SX.sym("h")
        model = self.terms.model
        xbar_mid = xbar + 0.5 * h * ca.substitute(model.rhs(), model.u, ubar)
        ubar_mid = ca.substitute(ubar, xbar, xbar_mid)
        self.held_fn = ca.Function("dfl_held", [xbar, v, h], [ubar_mid])
        self._held = compile_function(self.held_fn)
        self._phi_c = compile_function(self._phi)
        self._phi_maps: dict[int, Callable[..., np.ndarray]] = {}  # Phi mapped over m points, by m (Phi_points)
        self._regularity = compile_function(ca.Function("dfl_regularity", [xbar], [regularity(xbar, self.min_thrust)]))
        # The physics-rate law in one function: read the centre of mass from the pose, guard, held law,
        # thrust integrator, allocation to the actuators.
        pose, qvel, xbar_prev = ca.SX.sym("pose", 7), ca.SX.sym("qvel", 6), ca.SX.sym("xbar_prev", N_XBAR)
        xr = extend(state_of_pose(pose, qvel, self.vehicle.com), xbar_prev)
        u_step = self.held_fn(xr, v, h)
        mean, zeta_next, zeta_dot_next = thrust_integrator(xr[ZETA], xr[ZETA_DOT], u_step[0], h)
        xn = ca.vertcat(xr[:ZETA], zeta_next, zeta_dot_next, xr[ZETA_DOT + 1 :])
        ctrl = ca.mtimes(ca.sparsify(ca.DM(self.vehicle.B_pinv)), ca.vertcat(mean, u_step[1:]))
        self.step_fn = ca.Function(
            "vtol_step_law", [pose, qvel, xbar_prev, v, h], [ca.vertcat(xr, xn, regularity(xr, self.min_thrust), ctrl)]
        )
        self._step = compile_function(self.step_fn)

    @cached_property
    def z_dot_fn(self) -> ca.Function:
        """``dz/dt = (d Phi / d xbar)(f + G ubar)`` as a function of ``(xbar, ubar)``, for tests."""
        t = self.terms
        return ca.Function("z_dot", [t.model.x, t.model.u], [lie_derivative(t.Phi, t.model.x, t.model.rhs())])

    def Phi(self, xbar: np.ndarray) -> np.ndarray:
        """Linearizing coordinates ``z = Phi(xbar)`` (eq. 26-1), shape (14,); generated C."""
        return self._phi_c(xbar).copy()

    def Phi_points(self, points: np.ndarray) -> np.ndarray:
        """``Phi`` of each row of ``points`` (m, 14) -> (m, 14): one call of the generated C of ``Phi`` mapped over
        the m points (the same numbers as :meth:`Phi` point by point, without m calls from Python)."""
        m = len(points)
        if m not in self._phi_maps:
            self._phi_maps[m] = compile_function(self._phi.map(m))
        return self._phi_maps[m](np.ascontiguousarray(points).ravel()).reshape(m, -1).copy()

    def decoupling(self, xbar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``Abar(xbar)`` (4, 4) and ``b(xbar) = L_f^r h`` (4,)."""
        A, b = self._decoupling(xbar)
        return np.asarray(A), np.asarray(b).ravel()

    def check_regular(self, xbar: np.ndarray) -> None:
        """Raise :class:`SingularDecouplingError` where :func:`regularity` fails, naming the cause."""
        thrust_ok, attitude_ok = self._regularity(xbar)
        zeta, phi, theta = xbar[ZETA], xbar[3], xbar[4]
        if not thrust_ok:
            raise SingularDecouplingError(
                f"decoupling matrix singular: thrust {zeta:.3g} N is below {self.min_thrust:.3g} N"
            )
        if not attitude_ok:
            raise SingularDecouplingError(
                f"decoupling matrix singular: roll {phi:.3f} rad / pitch {theta:.3f} rad at the pi/2 limit"
            )

    def law(self, xbar: np.ndarray, v: np.ndarray) -> np.ndarray:
        """DFL law ``ubar = Abar^-1 (v - b)`` (eq. 25-1), after the singularity guard."""
        self.check_regular(xbar)
        return np.asarray(self._law_fn(xbar, v)).ravel()

    def held_law(self, xbar: np.ndarray, v: np.ndarray, h: float) -> np.ndarray:
        """The DFL law for an input held over a step of ``h`` seconds: eq. 25-1 evaluated at the
        step's predicted midpoint state, so ``z`` follows the chain to O(h^2) per step rather
        than O(h). Generated C; returns a buffer that the next call overwrites.
        """
        self.check_regular(xbar)
        return self._held(xbar, v, h)

    def step(self, pose: np.ndarray, qvel: np.ndarray, xbar: np.ndarray, v: np.ndarray, h: float) -> np.ndarray:
        """The physics-rate law of one step: from the free joint's ``pose`` (7) and ``qvel`` (6) and
        the previous ``xbar`` (yaw to unwrap near, thrust states), the state read, the guard, the
        held law, the thrust integrator and the allocation. Returns a (30 + n_actuators,) buffer
        (reused), laid out as :data:`STEP_READ`, :data:`STEP_NEXT`, :data:`STEP_FLAGS`, :data:`STEP_CTRL`.
        """
        return self._step(pose, qvel, xbar, v, h)
