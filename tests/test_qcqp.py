"""QcqpMpc: the exact QCQP on IPOPT, against the unconstrained optimum and against the real-time iteration."""

import dataclasses

import numpy as np
import pytest
import scipy.linalg
from test_mpc import problem

from vtol_mj.control.checked import CheckedMpc
from vtol_mj.control.options import FastPath
from vtol_mj.control.qcqp import QcqpMpc
from vtol_mj.control.rti import RtiMpc
from vtol_mj.model.problem import cost, meets_constraints, prediction_matrices
from vtol_mj.model.safety import Spheres, tie_broken_points
from vtol_mj.model.state import Z_POSITION, goal_state

P = list(Z_POSITION)
START, ORIGIN = goal_state([7, 7, 0], 0.0), goal_state([0, 0, 0], 0.0)
CENTER, REAL_RADIUS, RADIUS = np.array([3.5, 3.5, 0.0]), 1.0, 1.42


def rti_sequence(pr, n, start=START):
    """States ``z_0..z_{n-1}`` and plans of RtiMpc fed back through the model from ``start``.

    With tighter settings than the closed loop's (QPs on OSQP, eps 1e-6; up to 10 convexifications a
    sample, SCP tolerance 1e-4 m) so that its plans are converged SCP fixed points, exact enough to
    compare with IPOPT's KKT points.
    """
    converged = FastPath("osqp", scp_iterations=10)
    mpc, z, states, plans = RtiMpc(pr, converged, eps=1e-6, scp_tol=1e-4), start, [], []
    for _ in range(n):
        plan = mpc.solve(z, ORIGIN, ORIGIN[P])
        states.append(z), plans.append(plan)
        z = plan.z[1]
    return states, plans


@pytest.mark.parametrize("safety", ["cbf", "ed"])
@pytest.mark.parametrize(
    "spheres",
    [Spheres(np.array([[90.0, 90.0, 90.0]]), np.array([1.0])), Spheres(np.zeros((0, 3)), np.zeros(0))],
    ids=["far", "none"],
)
def test_unconstrained_plan_is_the_condensed_optimum(safety, spheres):
    """Inactive safety: the plan solves ``(Gamma' Qb Gamma + Rb) V = -Gamma' Qb (Phi_N z_0 - z_ref)``.

    IPOPT stops at a KKT residual of ``tol = 1e-8`` on a cost whose Hessian in V has smallest
    eigenvalue ``2 * 0.01`` (``2 R``, condition ~135), so V (entries up to 16) is off by at most
    ~5e-7: asserted 1e-6, and 1e-7 on the states (measured 7e-8 and 8e-9 with a far obstacle,
    whose rows IPOPT's final barrier term still sees; 1e-9 with none).
    """
    pr = problem(safety, spheres=spheres)
    N = pr.horizon
    z0 = goal_state([1.0, -0.5, 0.3], 0.4)
    z0[[1, 6, 13]] = [0.5, -0.3, 0.2]
    z_ref = goal_state([0.2, 0.1, 0.0], 0.0)
    Phi_N, Gamma = prediction_matrices(pr)
    Gamma = Gamma.reshape(N * 14, N * 4)
    Qb = scipy.linalg.block_diag(*([pr.Q] * (N - 1) + [pr.Qbar]))
    H = Gamma.T @ Qb @ Gamma + np.kron(np.eye(N), pr.R)
    V = np.linalg.solve(H, -Gamma.T @ Qb @ ((Phi_N @ z0).ravel() - np.tile(z_ref, N))).reshape(N, 4)
    assert np.all(np.abs(V) < pr.v_max)  # the box is inactive too
    mpc = QcqpMpc(pr)
    plan = mpc.solve(z0, z_ref, z_ref[P])
    assert plan.ok and plan.iterations == 1 and plan.qp_iterations > 0 and mpc.previous is plan
    assert plan.z.shape == (N + 1, 14) and plan.v.shape == (N, 4)
    assert plan.slack.shape == plan.margin.shape == (N, spheres.count)
    np.testing.assert_allclose(plan.v, V, atol=1e-6)
    np.testing.assert_allclose(plan.z, mpc.predict(z0, V), atol=1e-7)
    assert plan.violation == 0.0 and np.all(plan.slack < 1e-8)


def _head_on(pr, path):
    return not np.array_equal(tie_broken_points(path, pr.spheres, ORIGIN[P])[:, 0], path)


@pytest.mark.parametrize("safety", ["cbf", "ed"])
def test_exact_constraints_and_agreement_with_rti(safety):
    """IPOPT (cold) from the states of RtiMpc's sequence from (7, 6, 0), every other sample to 80.

    Compared where neither backend's head-on tie-break is engaged (OSQP's plan and IPOPT's
    cold guess both off the obstacle-goal line), so both solve the exact problem. Where OSQP's
    plan is exactly feasible (violation < 1e-6, no slack), so is IPOPT's, without slack, and
    its cost is not above OSQP's beyond what such a violation buys (multiplier ~1e3 per m^2,
    so ~1e-3 on costs ~2e3: relative 1e-6). OSQP's SCP fixed point is then a KKT point of the
    same exact problem: the positions agree to what its stopping rule leaves (the plan moved
    < 1e-4 m in the last iteration; the distance to the fixed point, largest at the horizon's end,
    measured up to 1.1e-3 m: asserted 2e-3 m).
    """
    pr = problem(safety)
    states, plans = rti_sequence(pr, 81, goal_state([7.0, 6.0, 0.0], 0.0))  # off the head-on line
    compared = active = 0
    for k in range(0, 81, 2):
        mpc = QcqpMpc(pr)
        plan, ref = mpc.solve(states[k], ORIGIN, ORIGIN[P]), plans[k]
        assert plan.ok, k
        cold_guess = mpc.predict(states[k], np.zeros((pr.horizon, 4)))[1:, P]
        if (
            ref.violation < 1e-6
            and ref.slack.max() == 0.0
            and not _head_on(pr, ref.z[1:, P])
            and not _head_on(pr, cold_guess)
        ):
            assert plan.violation < 1e-6 and np.all(plan.slack < 1e-8), k
            assert cost(pr, plan.z, plan.v, ORIGIN) <= cost(pr, ref.z, ref.v, ORIGIN) * (1 + 1e-6), k
            np.testing.assert_allclose(plan.z[:, P], ref.z[:, P], atol=2e-3)
            compared += 1
            active += plan.margin.min() < 1e-6
    # The comparison covers active safety constraints (ED's are active only right at the obstacle).
    assert compared >= 3 and active >= (3 if safety == "cbf" else 2)


def test_head_on_optimum_is_symmetric_without_the_tie_break():
    """On the obstacle-goal line the exact optimum brakes straight in front of the obstacle.

    At rest at (5.5, 5.5, 0) the CBF rows are active; from an initial guess pushed sideways the
    exact plan (tie-break off: ``goal`` given off the line) comes back to ``x_k = y_k``. With the
    tie-break (the real goal) the plan leaves the line counterclockwise, as RtiMpc's does.
    """
    pr, z0 = problem("cbf"), goal_state([5.5, 5.5, 0.0], 0.0)
    off_line = np.array([100.0, -100.0, 0.0])
    mpc = QcqpMpc(pr)
    plan = mpc.solve(z0, ORIGIN, off_line)
    assert plan.ok and plan.violation < 1e-6 and plan.margin.min() < 1e-6
    v = plan.v + np.array([0.0, 10.0, 0.0, 0.0])
    mpc.previous = dataclasses.replace(plan, v=v, z=mpc.predict(z0, v))
    again = mpc.solve(z0, ORIGIN, off_line)
    assert again.ok
    np.testing.assert_allclose(again.z[:, 0], again.z[:, 4], atol=1e-9)
    np.testing.assert_allclose(again.z, plan.z, atol=1e-6)
    broken = QcqpMpc(pr).solve(z0, ORIGIN, ORIGIN[P])
    assert broken.ok and broken.violation < 1e-6
    assert np.all(broken.z[-1, 4] - broken.z[-1, 0] > 0.01)  # counterclockwise: y > x seen from the goal


@pytest.mark.parametrize("safety", ["cbf", "ed"])
def test_closed_loop_clearance_matches_rti(safety):
    """The paper's sequence (150 samples fed back through the model), OSQP against IPOPT.

    Both backends apply the same head-on tie-break, so IPOPT runs from (7, 7, 0) too. Every
    IPOPT sample meets the exact constraint, so every fed-back position stays outside the
    constrained radius 1.42, and the two minimum clearances |p - c| - 1 agree within 0.02 m.
    """
    pr = problem(safety)
    states, _ = rti_sequence(pr, 150)
    clearance = np.linalg.norm(np.array(states)[:, P] - CENTER, axis=1) - REAL_RADIUS
    mpc, z, ours = QcqpMpc(pr), START, []
    for _ in range(150):
        ours.append(np.linalg.norm(z[P] - CENTER) - REAL_RADIUS)
        plan = mpc.solve(z, ORIGIN, ORIGIN[P])
        assert plan.ok and plan.violation < 1e-6 and np.all(plan.slack < 1e-8)
        z = plan.z[1]
    assert np.linalg.norm(z[P]) < 0.1  # past the obstacle, at the goal
    assert min(ours) >= RADIUS - REAL_RADIUS - 1e-6
    print(f"min clearance OSQP {clearance.min():.4f} m, IPOPT {min(ours):.4f} m")
    assert abs(min(ours) - clearance.min()) < 0.02


def test_failure_keeps_the_iterate():
    """An iteration limit is a failure (ok False) that still returns IPOPT's finite iterate."""
    plan = QcqpMpc(problem(), max_iter=1).solve(START, ORIGIN, ORIGIN[P])
    assert not plan.ok and plan.status == "Maximum_Iterations_Exceeded"
    assert np.all(np.isfinite(plan.z)) and np.all(plan.slack >= 0.0)


def test_relaxation_shortcut_is_the_scp_fixed_point():
    """Far from a tie-break, a plan returned by the relaxation (no safety rows) is what the full
    iteration returns when started at it: the shortcut changes no plan, only its cost."""
    pr = dataclasses.replace(problem(), spheres=Spheres(np.array([[3.5, -3.5, 0.0]]), np.array([1.42])))
    z0 = goal_state([7.0, 6.0, 0.0], 0.0)
    fast = RtiMpc(pr)
    plan = fast.solve(z0, ORIGIN, ORIGIN[P])
    assert plan.status == "solved (safety inactive)" and plan.iterations == 0
    assert np.all(plan.margin >= 0) and plan.violation < 1e-5
    full = RtiMpc(pr)
    full.free = None  # the iteration alone
    ref = full.solve(z0, ORIGIN, ORIGIN[P])
    assert ref.iterations >= 1
    np.testing.assert_allclose(plan.v, ref.v, atol=1e-3)


def test_checked_path_falls_back_to_the_exact_solve():
    """A plan that misses the exact constraints is replaced by IPOPT's, counted as a fallback;
    a tolerance no plan can meet forces it at every sample, and IPOPT's plan is exact."""
    pr = problem()
    checked = CheckedMpc(pr, FastPath(exact_fallback=True))
    z, fallbacks = START, 0
    for _ in range(30):
        plan = checked.solve(z, ORIGIN, ORIGIN[P])
        fallbacks += plan.fallback == "exact"
        assert plan.fallback in ("", "exact")
        assert plan.ok and (plan.fallback or meets_constraints(pr, plan.z, plan.margin))
        z = plan.z[1]
    strict = CheckedMpc(
        pr, FastPath(exact_fallback=True), verify_tol=-1.0
    )  # nothing passes: every sample goes to IPOPT
    plan = strict.solve(START, ORIGIN, ORIGIN[P])
    assert plan.fallback == "exact" and plan.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert plan.violation < 1e-6 and strict.fast.previous is plan
    ref = QcqpMpc(pr).solve(START, ORIGIN, ORIGIN[P])
    np.testing.assert_allclose(plan.z[:, P], ref.z[:, P], atol=1e-5)


def test_the_exact_nlp_minimizes_the_cost():
    """The IPOPT problem's objective is :func:`cost` (slacks at zero), at random states and inputs."""
    import casadi as ca

    from vtol_mj.control.qcqp import exact_nlp, sphere_parameters

    pr = problem("cbf")
    N, o = pr.horizon, pr.spheres.count
    nlp, bounds = exact_nlp(pr)
    f = ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"]])
    rng = np.random.default_rng(12)
    n_slack = len(bounds["lbx"]) - N * (14 + 4)
    for _ in range(5):
        z, v, z_ref = rng.normal(size=(N + 1, 14)), rng.normal(0, 5, (N, 4)), goal_state(rng.normal(size=3), 0.1)
        x = np.concatenate([z[1:].ravel(), v.ravel(), np.zeros(n_slack)])
        p = np.concatenate([z[0], z_ref, np.zeros(N * o), np.zeros(3 * N * o), np.zeros(N * o),
                            sphere_parameters(pr.spheres, N)])  # fmt: skip
        assert float(f(x, p)) == pytest.approx(cost(pr, z, v, z_ref), rel=1e-12)
