"""The fast path's choices: the QP solver (DAQP, OSQP), the cap on convexifications, the exact
fallback, and the deadline metric."""

import numpy as np
import pytest
from conftest import BASE_SCENARIO

import vtol_mj
from vtol_mj.control import checked
from vtol_mj.control.checked import CheckedMpc
from vtol_mj.control.options import FastPath
from vtol_mj.control.rti import RtiMpc
from vtol_mj.model.problem import MpcSettings, build_problem, cost, meets_constraints
from vtol_mj.model.safety import Spheres
from vtol_mj.model.state import Z_POSITION, goal_state
from vtol_mj.sim.scenario import from_dict

P = list(Z_POSITION)
ORIGIN = goal_state([0.0, 0.0, 0.0], 0.0)


def _problem(**settings):
    base = dict(dt=0.05, horizon=20, safety="cbf", gamma=0.1)
    return build_problem(MpcSettings(**{**base, **settings}), Spheres(np.array([[3.5, 3.5, 0.0]]), np.array([1.42])))


def _sequence(mpc, n, start):
    """The plans of ``mpc`` fed back through the model from ``start`` (the sphere ahead)."""
    z, plans = start, []
    for _ in range(n):
        plans.append(mpc.solve(z, ORIGIN, ORIGIN[P]))
        z = plans[-1].z[1]
    return plans


def test_daqp_and_osqp_solve_the_same_qps():
    """On the same states, with the safety rows active, the two QP solvers give plans that meet the
    exact constraints and agree to their tolerances (DAQP is exact at its active set, OSQP stops at
    eps 1e-6): positions within 2 mm, costs within 1e-5 relative. Up to 10 convexifications a sample, so
    that both iterations converge: the comparison is of the QP libraries, not of a truncated iteration."""
    pr = _problem()
    start = goal_state([7.0, 6.0, 0.0], 0.0)
    daqp = _sequence(RtiMpc(pr, FastPath("daqp", scp_iterations=10)), 60, start)
    mpc = RtiMpc(pr, FastPath("osqp", scp_iterations=10))
    active = 0
    for plan in daqp[::3]:
        ref = mpc.solve(plan.z[0], ORIGIN, ORIGIN[P])
        assert plan.ok and meets_constraints(pr, plan.z, plan.margin)
        if ref.ok and ref.violation < 1e-6 and not ref.used_slack:
            np.testing.assert_allclose(plan.z[:, P], ref.z[:, P], atol=2e-3)
            assert cost(pr, plan.z, plan.v, ORIGIN) == pytest.approx(cost(pr, ref.z, ref.v, ORIGIN), rel=1e-5)
            active += plan.margin.min() < 1e-3
    assert active >= 3  # the comparison covered samples with the CBF active


def test_daqp_enforces_a_state_bound_the_relaxation_left_out():
    """The hard QP is first solved with the safety rows only; a plan that then breaks a state bound
    (here |acceleration| <= 1 m/s^2, which the default 6 m/s^2 lets the plans exceed head-on) is
    solved again with every row."""
    start = goal_state([7.0, 7.0, 0.0], 0.0)
    acc = [i + 2 for i in P]
    free = _sequence(RtiMpc(_problem()), 40, start)
    assert max(np.abs(p.z[1:, acc]).max() for p in free) > 1.5
    bounded = _sequence(RtiMpc(_problem(acc_max=(1.0, 1.0, 1.0))), 40, start)
    assert all(p.ok for p in bounded) and any(p.iterations > 0 for p in bounded)  # the safety rows were on
    assert max(np.abs(p.z[1:, acc]).max() for p in bounded) <= 1.0 + 1e-6


@pytest.mark.parametrize("exact_fallback", [False, True])
def test_a_plan_that_fails_the_exact_check(monkeypatch, exact_fallback):
    """On, IPOPT re-solves it; off (the default), the plan is returned failed for the fallback chain."""
    pr = _problem()
    mpc = CheckedMpc(pr, FastPath(exact_fallback=exact_fallback))
    monkeypatch.setattr(checked, "meets_constraints", lambda *a, **k: False)
    plan = mpc.solve(goal_state([7.0, 6.0, 0.0], 0.0), ORIGIN, ORIGIN[P])
    if exact_fallback:
        assert plan.ok and plan.fallback == "exact"
    else:
        assert not plan.ok and "failed the exact check" in plan.status and mpc.exact is None


def test_the_cap_bounds_the_convexifications():
    pr = _problem()
    for cap in (1, 3):
        plans = _sequence(RtiMpc(pr, FastPath(scp_iterations=cap)), 60, goal_state([7.0, 7.0, 0.0], 0.0))
        assert max(p.iterations for p in plans) <= cap
        assert any(p.iterations == cap for p in plans)


def test_deadline_misses_count_samples_longer_than_the_period(tmp_path):
    """A controller that takes 60 ms at every tenth sample misses the 50 ms period there."""
    (tmp_path / "slow.py").write_text(
        "import time\nimport numpy as np\n\n"
        "class Slow:\n    output = 'v'\n\n    def __init__(self, context):\n        self.k = 0\n\n"
        "    def __call__(self, obs):\n        self.k += 1\n        if self.k % 10 == 0:\n"
        "            time.sleep(0.06)\n        return np.zeros(4)\n"
    )
    data = {**BASE_SCENARIO, "duration": 1.0, "obstacles": [], "controller": {"solver": "slow:Slow"}}
    r = vtol_mj.run(from_dict(data, source_dir=str(tmp_path)), trust_code=True)
    late = set(np.flatnonzero(r.trace.step_time > 0.05))
    assert {9, 19} <= late  # the slow samples, whatever else a loaded machine adds
    assert r.summary.deadline_misses == len(late) and r.summary.step_time_ms.max > 50.0


def test_the_scenario_chooses_the_fast_path():
    sc = from_dict({**BASE_SCENARIO, "controller": {"qp_solver": "osqp", "scp_iterations": 4, "time_budget": 0.02}})
    assert sc.controller.fast_path() == FastPath("osqp", 4, False, 0.02)
    assert from_dict(BASE_SCENARIO).controller.fast_path() == FastPath()
    with pytest.raises(vtol_mj.ScenarioError, match="controller.qp_solver"):
        from_dict({**BASE_SCENARIO, "controller": {"qp_solver": "hpipm"}})


def _qp_data(mpc, z0, z_ref=ORIGIN):
    """The QP of ``mpc`` at ``z0``, its safety rows expanded about the free path (no tie-break)."""
    from vtol_mj.model.safety import TieBreak

    z_free = mpc.Phi_N @ z0
    p_free = np.vstack([z0[P], z_free[:, P]])
    coef, lower = mpc._linearize(p_free, p_free, TieBreak(mpc.problem.spheres, np.array([100.0, 0.0, 0.0])))
    ref = mpc._reference(z_ref)
    zb, zt = mpc._Phi_b @ z0, mpc._T @ z_free[-1]
    q = mpc._GtQ @ (z_free.ravel() - ref.tiled)
    fixed = (
        q,
        *mpc._box,
        np.concatenate([mpc._lo_b - zb, ref.t_lo - zt]),
        np.concatenate([mpc._hi_b - zb, ref.t_hi - zt]),
    )
    return fixed, coef, lower


def test_an_infeasible_hard_qp_is_reported_and_its_soft_qp_matches_osqp():
    """Head-on at 3.5 m/s, 0.5 m from the inflated sphere: no plan of N = 10 keeps the CBF rows. DAQP
    says so (its presolve at the update proves it: the solve after it would return a meaningless
    "optimal" point), and its soft QP — no slack variables, DAQP's per-row weights — is OSQP's soft
    QP with explicit slacks: the same plan and slacks to 1e-6."""
    pr = _problem(horizon=10)
    z0 = goal_state([4.9, 4.7, 0.0], 0.0)
    z0[[1, 5]] = -2.5
    daqp, osqp = RtiMpc(pr), RtiMpc(pr, FastPath("osqp"), eps=1e-9, max_qp_iter=100000)
    fixed, coef, lower = _qp_data(daqp, z0)
    nv = pr.horizon * 4
    assert daqp.hard.solve(*fixed, coef, lower, np.zeros(nv)).status == "primal infeasible"
    assert osqp.hard.solve(*fixed, coef, lower, np.zeros(nv)).status == "primal infeasible"
    soft_d = daqp.soft.solve(*fixed, coef, lower, np.zeros(nv))
    soft_o = osqp.soft.solve(*fixed, coef, lower, np.zeros(nv))
    assert soft_d.status == soft_o.status == "solved"
    assert soft_d.x[nv:].max() > 0.1  # the slack is real
    np.testing.assert_allclose(soft_d.x[:nv], soft_o.x[:nv], atol=1e-6 * np.abs(soft_o.x[:nv]).max())
    np.testing.assert_allclose(soft_d.x[nv:], np.abs(soft_o.x[nv:]), atol=1e-6)
    # After the failed hard solve, the next one (from rest, feasible) starts cold and is right.
    fixed, coef, lower = _qp_data(daqp, goal_state([7.0, 6.0, 0.0], 0.0))
    hard_d, hard_o = (m.hard.solve(*fixed, coef, lower, np.zeros(nv)) for m in (daqp, osqp))
    assert hard_d.status == hard_o.status == "solved"
    np.testing.assert_allclose(hard_d.x, hard_o.x, atol=1e-5 * np.abs(hard_o.x).max())


def test_the_time_budget_stops_the_iterations():
    """A budget no iteration fits in: one convexification per sample, the plan marked."""
    from vtol_mj.control.options import TIME_BUDGET

    pr = _problem()
    plans = _sequence(RtiMpc(pr, FastPath(scp_iterations=10, time_budget=1e-9)), 40, goal_state([7.0, 6.5, 0.0], 0.0))
    assert max(p.iterations for p in plans) == 1
    cut = [p for p in plans if p.budget_cut]
    assert cut and all(p.ok and TIME_BUDGET in p.status for p in cut)
    assert not any(TIME_BUDGET in p.status for p in plans if not p.budget_cut)
    free = _sequence(RtiMpc(pr, FastPath(scp_iterations=10)), 40, goal_state([7.0, 6.5, 0.0], 0.0))
    assert max(p.iterations for p in free) > 1 and not any(p.budget_cut or TIME_BUDGET in p.status for p in free)


def test_budget_cuts_are_counted_from_the_plans_and_read_back_from_a_log(tmp_path):
    """A run with a budget no iteration fits in counts its cuts from ``Plan.budget_cut``; its log holds the
    flag, and a log written before the flag existed reads it from the status's mark."""
    from vtol_mj.io.reader import _missing, read_log, summary_from_log
    from vtol_mj.io.writer import McapRecorder

    sc = from_dict({**BASE_SCENARIO, "duration": 1.0, "controller": {"scp_iterations": 10, "time_budget": 1e-9}})
    result = vtol_mj.run(sc, recorder=McapRecorder(tmp_path, rrd=False))
    assert result.summary.time_budget_cuts == int(result.trace.budget_cut.sum()) > 0
    replayed = summary_from_log(read_log(tmp_path / "run.mcap"))
    assert replayed.time_budget_cuts == result.summary.time_budget_cuts
    assert _missing({"status": "solved (time budget)"}, "budget_cut") is True
    assert _missing({"status": "solved"}, "budget_cut") is False
