"""MPC building blocks: ZOH discretization, DARE terminal weight, condensed prediction, QP rows."""

import math

import numpy as np
import pytest
import scipy.sparse as sp

from vtol_mj.control.options import FastPath
from vtol_mj.control.rti import RtiMpc
from vtol_mj.model.dfl import linear_equivalent
from vtol_mj.model.problem import (
    POSITION,
    POSITION_SLICE,
    MpcSettings,
    build_problem,
    cost,
    discretize,
    terminal_cbf_holds,
    terminal_constraints,
)
from vtol_mj.model.safety import Spheres, TieBreak, barrier, constraint_margin, linearize_barrier, tie_broken_points
from vtol_mj.model.state import Z_POSITION, goal_state

DT = 0.05


def problem(safety="cbf", horizon=20, spheres=None, gamma=0.1):
    spheres = spheres or Spheres(np.array([[3.5, 3.5, 0.0]]), np.array([1.42]))
    settings = MpcSettings(dt=DT, horizon=horizon, safety=safety, gamma=gamma, yaw_min=-7, yaw_max=7, acc_max=None)
    return build_problem(settings, spheres)


def test_zoh_discretization_closed_form():
    A, B = discretize(*linear_equivalent(), DT)
    chain = np.array([[DT**j / math.factorial(j) if j >= 0 else 0 for j in range(-i, 4 - i)] for i in range(4)])
    chain[np.tril_indices(4, -1)] = 0
    np.testing.assert_allclose(A[:4, :4], chain, atol=1e-15)
    np.testing.assert_allclose(B[:4, 0], [DT**4 / 24, DT**3 / 6, DT**2 / 2, DT], atol=1e-15)
    np.testing.assert_allclose(A[12:, 12:], [[1, DT], [0, 1]], atol=1e-15)
    np.testing.assert_allclose(B[12:, 3], [DT**2 / 2, DT], atol=1e-15)
    # The paper's I + delta A_z drops the higher-order terms: B_d would have no position entry.
    Az, Bz = linear_equivalent()
    assert (DT * Bz)[0, 0] == 0 and B[0, 0] > 0
    assert not np.allclose(np.eye(14) + DT * Az, A)


def test_terminal_ingredients():
    """Qbar solves eq. 56-1 for the stabilizing LQR gain K, and equals the DARE solution."""
    import scipy.linalg

    pr = problem()
    A, B, Q, R, Qbar, K = pr.A, pr.B, pr.Q, pr.R, pr.Qbar, pr.K
    A_K = A - B @ K
    assert np.max(np.abs(np.linalg.eigvals(A_K))) < 1.0
    np.testing.assert_allclose(Qbar - A_K.T @ Qbar @ A_K, Q + K.T @ R @ K, rtol=1e-7, atol=1e-9)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    np.testing.assert_allclose(Qbar, P, rtol=1e-6, atol=1e-8)
    # The full 14-state DARE couples the decoupled chains at rounding level (1e-14 here): compare
    # with an absolute floor far below the gains (1 to 20).
    np.testing.assert_allclose(K, np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A), rtol=1e-9, atol=1e-9)
    # Built chain by chain: exactly block-diagonal, the x, y and z blocks identical to the bit.
    for M in (A, Qbar):
        for a, b in ((slice(0, 4), slice(4, 14)), (slice(4, 8), slice(8, 14)), (slice(8, 12), slice(12, 14))):
            assert not M[a, b].any() and not M[b, a].any()
        np.testing.assert_array_equal(M[0:4, 0:4], M[4:8, 4:8])
        np.testing.assert_array_equal(M[0:4, 0:4], M[8:12, 8:12])
    blocks = np.zeros_like(K, dtype=bool)
    for j, (a, b) in enumerate(((0, 4), (4, 8), (8, 12), (12, 14))):
        blocks[j, a:b] = True
    assert not K[~blocks].any()
    np.testing.assert_array_equal(K[0, 0:4], K[1, 4:8])
    np.testing.assert_array_equal(K[0, 0:4], K[2, 8:12])


def test_terminal_constraints_rows():
    """lo <= T z_N <= hi holds exactly when the terminal law keeps inputs and outputs in bounds."""
    settings = MpcSettings(
        dt=DT,
        horizon=10,
        safety="cbf",
        gamma=0.1,
        yaw_min=-7,
        yaw_max=7,
        acc_max=None,
        slack_penalty=1e4,
        terminal_horizon=5,
    )
    pr = build_problem(settings, Spheres(np.zeros((0, 3)), np.zeros(0)))
    z_ref = goal_state([1.0, -2.0, 3.0], 0.5)
    T, lo, hi = terminal_constraints(pr, z_ref)
    assert T.shape == (8 * 6, 14)
    rng = np.random.default_rng(3)
    seen = set()
    for trial in range(40):
        zN = z_ref + rng.normal(0, (0.02, 2.0)[trial % 2], 14)
        e, inside = zN - z_ref, True
        for _ in range(6):
            v = -pr.K @ e
            y = (e + z_ref)[[0, 4, 8, 12]]
            inside &= bool(
                np.all(v >= pr.v_min) and np.all(v <= pr.v_max) and np.all(y >= pr.z_lo) and np.all(y <= pr.z_hi)
            )
            e = pr.A_K @ e
        assert inside == bool(np.all(T @ zN >= lo - 1e-9) and np.all(T @ zN <= hi + 1e-9))
        seen.add(inside)
    assert seen == {True, False}
    assert terminal_constraints(problem(), z_ref)[0].shape == (0, 14)


def test_terminal_cbf_condition():
    pr = problem()
    z_ref = goal_state([0, 0, 0], 0)
    assert terminal_cbf_holds(pr, goal_state([7, 7, 0], 0), z_ref)  # far away, moving off slowly
    toward = goal_state([3.5 + 1.5, 3.5, 0], 0)
    toward[1] = -8.0  # 8 m/s straight at the sphere, 1.5 m from its centre
    assert not terminal_cbf_holds(pr, toward, goal_state([-10, 3.5, 0], 0))
    # As written: H(p_{N+1}) >= (1 - gamma) H(p_N), p_{N+1} the position of A_K (z_N - z_ref) + z_ref, at random
    # states on both sides of it (the check reads the position rows of A_K only, and z_N's positions as a slice).
    assert z_ref[POSITION_SLICE].tolist() == z_ref[POSITION].tolist()
    rng, c, r, seen = np.random.default_rng(5), pr.spheres.centers, pr.spheres.radii, set()
    for _ in range(300):
        zN = goal_state(rng.uniform(0, 7, 3) * [1, 1, 0.2], 0)
        zN[[1, 5, 9]] = rng.normal(scale=4.0, size=3)
        H0 = np.sum((zN[POSITION] - c) ** 2, axis=1) - r**2
        H1 = np.sum(((pr.A_K @ (zN - z_ref) + z_ref)[POSITION] - c) ** 2, axis=1) - r**2
        expected = bool(np.all(H1 - (1 - pr.gamma) * H0 >= -1e-9))
        assert terminal_cbf_holds(pr, zN, z_ref) == expected
        seen.add(expected)
    assert seen == {True, False}


def test_condensed_prediction_matches_recursion():
    pr = problem()
    mpc = RtiMpc(pr)
    rng = np.random.default_rng(0)
    z0, v = rng.normal(size=14), rng.normal(size=(pr.horizon, 4))
    z = [z0]
    for vk in v:
        z.append(pr.A @ z[-1] + pr.B @ vk)
    np.testing.assert_allclose(mpc.predict(z0, v), np.array(z), atol=1e-12)


def test_barrier_and_margins():
    s = Spheres(np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]), np.array([1.0, 2.0]))
    p = np.array([[2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    np.testing.assert_allclose(barrier(p, s), [[3.0, 5.0], [8.0, 0.0]])
    np.testing.assert_allclose(constraint_margin(p, s, "cbf", 0.5), [[8 - 1.5, 0 - 2.5]])
    np.testing.assert_allclose(constraint_margin(p, s, "ed", 0.5), [[8.0, 0.0]])


def test_linearized_barrier_is_a_lower_bound():
    s = Spheres(np.array([[1.0, 2.0, 0.5]]), np.array([0.7]))
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(30, 1, 3)) * 3
    g, h0 = linearize_barrier(pts, s)
    for p in rng.normal(size=(50, 3)) * 3:
        lin = np.einsum("noi,i->no", g, p) + h0
        assert np.all(lin <= barrier(p, s) + 1e-12)
    np.testing.assert_allclose(np.einsum("noi,noi->no", g, pts) + h0, barrier(pts[:, 0], s))


def test_tie_break_turns_only_head_on_points():
    s = Spheres(np.array([[3.5, 3.5, 0.0]]), np.array([1.0]))
    goal = np.zeros(3)
    pts = np.array([[7.0, 7.0, 0.0], [7.0, 6.0, 0.0], [0.0, 7.0, 1.0]])
    out = tie_broken_points(pts, s, goal)[:, 0]
    d0, d = pts[0] - s.centers[0], out[0] - s.centers[0]
    assert np.linalg.norm(d) == pytest.approx(np.linalg.norm(d0))
    turn = math.atan2(d[1], d[0]) - math.atan2(d0[1], d0[0])
    assert turn == pytest.approx(np.deg2rad(5.0))  # counterclockwise, seen from above
    np.testing.assert_allclose(out[1:], pts[1:])  # off the line: untouched


def test_the_tie_breaks_plane_read_as_columns_is_the_gathered_one():
    """Where every obstacle and stage turns in one plane, the tie-break slices the in-plane offsets as two columns
    instead of gathering them; the columns are the same numbers, contiguous as the gather's, so turned points and
    angles are the gathered computation's bit for bit on any CPU (the same loops on the same bytes), static and
    stage-wise, planes about world z and about world y (a goal straight above); mixed planes take the gather."""
    rng = np.random.default_rng(4)
    centres = rng.uniform(-3.0, 3.0, (4, 3))
    stages = centres + np.arange(6)[:, None, None] * rng.uniform(-0.2, 0.2, (1, 4, 3))
    above = np.array([centres[0, 0], centres[0, 1], 9.0])  # straight above obstacle 0 only: mixed planes
    cases = [
        (Spheres(centres, np.full(4, 0.5)), np.zeros(3)),
        (Spheres(stages, np.full((6, 4), 0.5)), np.zeros(3)),
        (Spheres(centres[:1], np.full(1, 0.5)), above),
        (Spheres(centres, np.full(4, 0.5)), above),
        (Spheres(np.zeros((0, 3)), np.zeros(0)), np.zeros(3)),  # no obstacle
    ]
    for spheres, goal in cases:
        tie = TieBreak(spheres, goal)
        gathered = TieBreak(spheres, goal)
        gathered._axes = None
        n = len(spheres.centers) if spheres.is_staged else 40
        # points near each far ray, so that some are turned
        away = spheres.centers - goal
        ray = away / np.linalg.norm(away, axis=-1, keepdims=True)
        if not spheres.count:
            base = np.zeros(3)
        elif spheres.is_staged:
            base = (spheres.centers + 1.5 * ray)[..., 0, :]
        else:
            base = (spheres.centers + 1.5 * ray)[0]
        pts = base + rng.normal(scale=0.05, size=(n, 3))
        assert tie.turns(pts).tobytes() == gathered.turns(pts).tobytes()
        assert tie.points(pts).tobytes() == gathered.points(pts).tobytes()
        assert tie.turns(pts).any() or not spheres.count
    assert TieBreak(*cases[3])._axes is None and TieBreak(*cases[2])._axes == (2, 0)


@pytest.mark.parametrize("safety", ["cbf", "ed"])
def test_qp_safety_rows_are_the_linearized_constraints(safety):
    """Read off OSQP's sparse matrix (DAQP's dense rows are the same: test_fast_path compares the solvers)."""
    pr = problem(safety)
    mpc = RtiMpc(pr, FastPath("osqp"))
    rng = np.random.default_rng(2)
    z0 = goal_state([7, 6.5, 0.3], 0.0)
    z0[[1, 5]] = -1.0
    v_bar = rng.normal(size=(pr.horizon, 4))
    z_bar = mpc.predict(z0, v_bar)
    p_free = mpc.predict(z0, np.zeros_like(v_bar))[:, list(Z_POSITION)]
    tie = TieBreak(pr.spheres, np.array([100.0, 0, 0]))  # goal far off the line: no tie-break
    coef, lower = mpc._linearize(p_free, z_bar[:, list(Z_POSITION)], tie)
    qp = mpc.hard
    data = qp.A_data.copy()
    data[qp.safe_idx] = coef
    A = sp.csc_matrix((data, qp.A.indices, qp.A.indptr), shape=qp.A.shape)
    v = v_bar + 1e-4 * rng.normal(size=v_bar.shape)
    rows = A[qp.row_safe :] @ v.ravel() - lower
    z = mpc.predict(z0, v)
    pts = z_bar[:, list(Z_POSITION)]
    a = 2 * np.linalg.norm(pts[1:] - pr.spheres.centers, axis=1)
    exact = constraint_margin(z[:, list(Z_POSITION)], pr.spheres, safety, pr.gamma)[:, 0] / a
    np.testing.assert_allclose(rows, exact, atol=1e-6)


def test_mpc_from_rest_is_feasible_without_slack():
    pr = problem()
    plan = RtiMpc(pr).solve(goal_state([7, 7, 0], 0), goal_state([0, 0, 0], 0), np.zeros(3))
    assert plan.ok and plan.status in ("solved", "solved (safety inactive)")
    assert plan.slack.max() == 0.0
    assert plan.violation < 1e-3
    # OSQP's primal tolerance: eps_abs + eps_rel * |v| = 1e-5 + 1e-5 * 40
    assert np.all(plan.v <= pr.v_max + 4.1e-4) and np.all(plan.v >= pr.v_min - 4.1e-4)


def test_tie_break_for_a_goal_straight_above():
    s = Spheres(np.array([[0.0, 0.0, 3.0]]), np.array([1.0]))
    out = tie_broken_points(np.array([[0.0, 0.0, 0.0]]), s, np.array([0.0, 0.0, 6.0]))[0, 0]
    d = out - s.centers[0]
    assert np.linalg.norm(d) == pytest.approx(3.0)
    assert d[1] == 0.0 and d[0] == pytest.approx(-3.0 * np.sin(np.deg2rad(5.0)))  # (z, x) turned about +y


@pytest.mark.parametrize("terminal_horizon", [0, 5])
def test_the_qp_minimizes_the_cost(terminal_horizon):
    """OSQP's condensed objective ``V' H V / 2 + q' V`` is ``cost / 2`` plus a constant, at random V."""
    pr = build_problem(
        MpcSettings(dt=DT, horizon=12, safety="cbf", gamma=0.1, terminal_horizon=terminal_horizon),
        Spheres(np.array([[3.5, 3.5, 0.0]]), np.array([1.42])),
    )
    mpc = RtiMpc(pr)
    rng = np.random.default_rng(11)
    z0, z_ref = rng.normal(size=14), goal_state(rng.normal(size=3), 0.3)
    q = mpc.linear_cost(z0, z_ref)
    offsets = []
    for _ in range(5):
        v = rng.normal(0, 5, (pr.horizon, 4))
        qp = 0.5 * v.ravel() @ mpc.H @ v.ravel() + q @ v.ravel()
        offsets.append(cost(pr, mpc.predict(z0, v), v, z_ref) - 2 * qp)
    np.testing.assert_allclose(offsets, offsets[0], rtol=1e-9, atol=1e-9 * abs(offsets[0]))
