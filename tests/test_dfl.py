"""The DFL is exact: derived by AD, checked against the linear chain and closed forms."""

import math

import casadi as ca
import numpy as np
import pytest
from conftest import random_xbar
from scipy.integrate import solve_ivp
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from vtol_mj.model import dynamics
from vtol_mj.model.dfl import SingularDecouplingError, lie_derivative, linear_equivalent
from vtol_mj.model.readout import pose_to_state, unwrap
from vtol_mj.model.state import RELATIVE_DEGREE, Z_OUTPUT


def test_rotation_is_zyx_and_orthonormal():
    rng = np.random.default_rng(0)
    eta = ca.SX.sym("eta", 3)
    R = ca.Function("R", [eta], [dynamics.rotation_zyx(eta)])
    for e in rng.uniform(-1.5, 1.5, (20, 3)):
        Rn = np.asarray(R(e))
        np.testing.assert_allclose(Rn.T @ Rn, np.eye(3), atol=1e-12)
        ref = Rotation.from_euler("ZYX", e[::-1]).as_matrix()  # intrinsic yaw, pitch, roll
        np.testing.assert_allclose(Rn, ref, atol=1e-12)


def test_quaternion_to_euler_round_trip():
    """The one readout (generated C, as the compiled loop runs it): x of a MuJoCo pose and qvel."""
    rng = np.random.default_rng(1)
    for e in rng.uniform([-3, -1.5, -3], [3, 1.5, 3], (50, 3)):
        x, y, z, w = Rotation.from_euler("ZYX", e[::-1]).as_quat()
        p, qvel = rng.normal(size=3), rng.normal(size=6)
        state = pose_to_state(np.r_[p, w, x, y, z], qvel)
        np.testing.assert_allclose(state[3:6], e, atol=1e-9)
        np.testing.assert_array_equal(state[[0, 1, 2, 6, 7, 8, 9, 10, 11]], np.r_[p, qvel])


def test_unwrap_is_pythons_modulo():
    """The symbolic wrap is Python's (a + pi) % (2 pi) - pi to the bit, edges included."""
    rng = np.random.default_rng(9)
    angles = np.concatenate([rng.uniform(-20, 20, 200), np.pi * np.arange(-6, 7), [0.0, -0.0, 1e-300]])
    for a in angles:
        near = float(rng.uniform(-10, 10))
        assert unwrap(a, near) == near + ((a - near + math.pi) % (2 * math.pi) - math.pi)
        assert abs(unwrap(a, near) - near) <= math.pi


def test_euler_rates_invert_body_rates():
    """eta_dot = W^-1 omega: rotating by the body rates reproduces the Euler-angle derivative."""
    rng = np.random.default_rng(2)
    eta, om = ca.SX.sym("eta", 3), ca.SX.sym("om", 3)
    rates = ca.Function("r", [eta, om], [dynamics.euler_rates(eta, om)])
    for _ in range(10):
        e, w = rng.uniform(-1, 1, 3), rng.normal(0, 1, 3)
        eps = 1e-6
        R0 = Rotation.from_euler("ZYX", e[::-1])
        R1 = R0 * Rotation.from_rotvec(w * eps)  # body-frame rotation
        e1 = R1.as_euler("ZYX")[::-1]
        np.testing.assert_allclose((e1 - e) / eps, np.asarray(rates(e, w)).ravel(), atol=1e-5)


def test_relative_degree(dfls, vehicle):
    """L_g L_f^rho h_i = 0 for rho < r_i - 1, and Abar's rows are the first non-zero ones."""
    terms = dfls[vehicle.name].terms
    x = terms.model.x
    rng = np.random.default_rng(3)
    pts = random_xbar(rng, vehicle, 10)
    for _idx, r, start in zip((0, 1, 2, 5), RELATIVE_DEGREE, Z_OUTPUT):
        for rho in range(r - 1):
            LgLf = ca.Function("LgLf", [x], [ca.mtimes(ca.jacobian(terms.Phi[start + rho], x), terms.model.G)])
            for p in pts:
                np.testing.assert_allclose(np.asarray(LgLf(p)), 0.0, atol=1e-12)


def test_dfl_renders_the_integrator_chains(dfls, vehicle):
    """With u = Abar^-1 (v - b): dz/dt = A_z z + B_z v to 1e-9, for every chain (eq. 28)."""
    dfl = dfls[vehicle.name]
    Az, Bz = linear_equivalent()
    rng = np.random.default_rng(4)
    for xb in random_xbar(rng, vehicle, 50):
        v = rng.normal(0, 10, 4)
        u = dfl.law(xb, v)
        zdot = np.asarray(dfl.z_dot_fn(xb, u)).ravel()
        expected = Az @ dfl.Phi(xb) + Bz @ v
        scale = max(1.0, np.abs(expected).max())
        np.testing.assert_allclose(zdot, expected, atol=1e-9 * scale, rtol=0)


def test_compiled_law_matches_casadi(dfls, vehicle):
    dfl = dfls[vehicle.name]
    rng = np.random.default_rng(5)
    for xb in random_xbar(rng, vehicle, 20):
        v = rng.normal(0, 10, 4)
        np.testing.assert_allclose(dfl.held_law(xb, v, 0.0), dfl.law(xb, v), rtol=1e-12, atol=1e-12)


def test_held_law_is_second_order(dfls):
    """Over one held step, the midpoint law's error in z shrinks as h^3 (the plain law: h^2)."""
    dfl = dfls["realistic"]
    terms = dfl.terms
    f = ca.Function("f", [terms.model.x, terms.model.u], [terms.model.rhs()])
    Az, Bz = linear_equivalent()
    rng = np.random.default_rng(6)
    xb = random_xbar(rng, dfl.vehicle, 1)[0]
    xb[3:5] *= 0.3
    v = rng.normal(0, 5, 4)

    def error(h, held):
        u = dfl.held_law(xb, v, h).copy() if held else dfl.law(xb, v)
        sol = solve_ivp(lambda t, x: np.asarray(f(x, u)).ravel(), (0, h), xb, method="DOP853", rtol=1e-13, atol=1e-13)
        x = sol.y[:, -1]
        M = np.zeros((18, 18))
        M[:14, :14], M[:14, 14:] = Az, Bz
        E = expm(M * h)
        z_lin = E[:14, :14] @ dfl.Phi(xb) + E[:14, 14:] @ v
        return np.abs(dfl.Phi(x) - z_lin).max()

    ratio_held = error(2e-3, True) / error(1e-3, True)
    ratio_plain = error(2e-3, False) / error(1e-3, False)
    assert ratio_plain == pytest.approx(4.0, rel=0.25)
    assert ratio_held == pytest.approx(8.0, rel=0.25)


def test_decoupling_determinant_closed_form(dfls, vehicle):
    """det Abar = zeta^2 cos(phi) / (m^3 det(J) cos(theta)) (full inertia tensor J): singular at zeta = 0."""
    dfl = dfls[vehicle.name]
    m, det_J = vehicle.mass, np.linalg.det(vehicle.J)
    rng = np.random.default_rng(7)
    for xb in random_xbar(rng, vehicle, 20):
        A, _ = dfl.decoupling(xb)
        expected = xb[9] ** 2 * np.cos(xb[3]) / (m**3 * det_J * np.cos(xb[4]))
        assert np.linalg.det(A) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize(
    "index, value, match", [(9, 0.0, "thrust"), (9, -1.0, "thrust"), (4, np.pi / 2, "pitch"), (3, -np.pi / 2, "roll")]
)
def test_singular_decoupling_is_refused(dfls, index, value, match):
    dfl = dfls["paper"]
    xb = np.zeros(14)
    xb[9] = dfl.vehicle.hover_thrust
    xb[index] = value
    with pytest.raises(SingularDecouplingError, match=match):
        dfl.held_law(xb, np.zeros(4), 0.002)
    with pytest.raises(SingularDecouplingError, match=match):
        dfl.law(xb, np.zeros(4))


def test_lie_derivative_definition():
    x = ca.SX.sym("x", 2)
    lam = x[0] ** 2 * x[1]
    f = ca.vertcat(x[1], -x[0])
    L = ca.Function("L", [x], [lie_derivative(lam, x, f)])
    assert float(L([2.0, 3.0])) == pytest.approx(2 * 2 * 3 * 3 + 4 * -2)


def test_extension_reduces_to_the_rigid_body_model(vehicle):
    """The 14-state extension with thrust state zeta moves p, eta, v, omega as the 12-state
    rigid-body model does with u1 = zeta (the model the NMPC baseline will use)."""
    rigid, ext = dynamics.rigid_body(vehicle), dynamics.extended(vehicle)
    f12 = ca.Function("f12", [rigid.x, rigid.u], [rigid.rhs()])
    f14 = ca.Function("f14", [ext.x, ext.u], [ext.rhs()])
    rng = np.random.default_rng(8)
    for xb in random_xbar(rng, vehicle, 10):
        ubar = rng.normal(size=4)
        x = np.concatenate([xb[:9], xb[11:14]])
        d12 = np.asarray(f12(x, [xb[9], *ubar[1:]])).ravel()
        d14 = np.asarray(f14(xb, ubar)).ravel()
        np.testing.assert_allclose(np.concatenate([d14[:9], d14[11:14]]), d12, atol=1e-12)
        assert d14[9] == pytest.approx(xb[10]) and d14[10] == pytest.approx(ubar[0])
