"""Rigid-body quadrotor model and its dynamic extension, as CasADi expressions.

State (12), as the plant reports it::

    x = [p (world, m), eta = (phi, theta, psi) ZYX Euler (rad),
         v (world, m/s), omega (body, rad/s)]

of the centre of mass. Input ``u = [u1, tau]``: thrust u1 [N] along body z and the torque tau
[N m] about the centre of mass in body axes (the paper's ``d [u2, u3, u4]``; the actuators' controls
make it through the vehicle's allocation, :mod:`vtol_mj.model.vehicle`). Newton-Euler (paper eqs.
18-19), written in body rates rather than the printed mix of Euler and body rates, with the full
inertia tensor ``J`` (off-diagonal terms where the principal axes are not the body axes)::

    p_dot     = v
    eta_dot   = W(eta)^-1 omega
    v_dot     = -g e3 + R(eta) e3 u1 / m
    omega_dot = J^-1 (tau - omega x J omega)

Dynamic extension (Sec. IV-B): thrust becomes the state ``zeta = u1`` with
``zeta_ddot = U1``, giving the 14-state ``xbar = [p, eta, v, zeta, zeta_dot, omega]``
and input ``ubar = [U1, tau]``. Both models are control affine,
``x_dot = f(x) + G(x) u``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .state import ETA, N_U, N_X, N_XBAR, OMEGA, X_ETA, X_OMEGA, X_V, ZETA, ZETA_DOT, V
from .vehicle import GRAVITY, Vehicle


def rotation_zyx(eta: ca.SX) -> ca.SX:
    """Body-to-world rotation ``R = Rz(psi) Ry(theta) Rx(phi)`` (eq. 1-2, corrected)."""
    phi, theta, psi = eta[0], eta[1], eta[2]
    cf, sf, ct, st, cp, sp = ca.cos(phi), ca.sin(phi), ca.cos(theta), ca.sin(theta), ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        ca.horzcat(cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
        ca.horzcat(sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
        ca.horzcat(-st, ct * sf, ct * cf),
    )


def euler_rates(eta: ca.SX, omega: ca.SX) -> ca.SX:
    """ZYX Euler-angle rates from body rates, ``eta_dot = W(eta)^-1 omega``.

    Singular at ``cos(theta) = 0`` (gimbal lock).
    """
    phi, theta = eta[0], eta[1]
    p, q, r = omega[0], omega[1], omega[2]
    s = q * ca.sin(phi) + r * ca.cos(phi)
    return ca.vertcat(p + s * ca.tan(theta), q * ca.cos(phi) - r * ca.sin(phi), s / ca.cos(theta))


@dataclass(frozen=True)
class AffineModel:
    """Symbolic control-affine model ``x_dot = f(x) + G(x) u``."""

    x: ca.SX
    u: ca.SX
    f: ca.SX
    G: ca.SX

    def rhs(self) -> ca.SX:
        return self.f + ca.mtimes(self.G, self.u)


def _rigid_body_terms(vehicle: Vehicle, eta, omega):
    """``-g e3``, the acceleration per newton of thrust ``R e3 / m``, ``J^-1`` and the free rotation
    ``-J^-1 (omega x J omega)``. Constant matrices enter sparse: a diagonal ``J`` gives the diagonal model."""
    J = ca.sparsify(ca.DM(vehicle.J))
    Jinv = ca.sparsify(ca.DM(np.linalg.inv(vehicle.J)))
    gravity = ca.DM([0.0, 0.0, -GRAVITY])
    thrust_dir = ca.mtimes(rotation_zyx(eta), ca.DM([0.0, 0.0, 1.0])) / vehicle.mass
    omega_dot_free = -ca.mtimes(Jinv, ca.cross(omega, ca.mtimes(J, omega)))
    return gravity, thrust_dir, Jinv, omega_dot_free


def rigid_body(vehicle: Vehicle) -> AffineModel:
    """12-state rigid-body model of the centre of mass (eq. 201, derived from eqs. 18-19)."""
    x = ca.SX.sym("x", N_X)
    u = ca.SX.sym("u", N_U)
    eta, v, omega = x[X_ETA], x[X_V], x[X_OMEGA]
    gravity, thrust_dir, Jinv, omega_dot_free = _rigid_body_terms(vehicle, eta, omega)
    f = ca.vertcat(v, euler_rates(eta, omega), gravity, omega_dot_free)
    G = ca.SX.zeros(N_X, N_U)
    G[X_V, 0] = thrust_dir
    G[X_OMEGA, 1:4] = Jinv
    return AffineModel(x, u, f, G)


def extended(vehicle: Vehicle) -> AffineModel:
    """14-state dynamic extension with thrust ``zeta`` and input ``U1 = zeta_ddot``."""
    x = ca.SX.sym("xbar", N_XBAR)
    u = ca.SX.sym("ubar", N_U)
    eta, v, zeta, zeta_dot, omega = x[ETA], x[V], x[ZETA], x[ZETA_DOT], x[OMEGA]
    gravity, thrust_dir, Jinv, omega_dot_free = _rigid_body_terms(vehicle, eta, omega)
    f = ca.vertcat(v, euler_rates(eta, omega), gravity + thrust_dir * zeta, zeta_dot, 0, omega_dot_free)
    G = ca.SX.zeros(N_XBAR, N_U)
    G[ZETA_DOT, 0] = 1.0
    G[OMEGA, 1:4] = Jinv
    return AffineModel(x, u, f, G)
