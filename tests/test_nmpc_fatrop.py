"""Nmpc on fatrop: the same NLP as on IPOPT, in stage order (the module docstring of vtol_mj.control.nmpc).

fatrop's plan is compared with IPOPT's from the same state: ``|u_fatrop - u_ipopt| <= 1e-4 max|u_ipopt|``
over the horizon, elementwise (both solve to ``tol = 1e-6``; measured: 8.6e-6 at worst, from the unsafe start,
3.1e-6 along the closed loop, 5e-7 from the cold starts).
"""

import numpy as np
import pytest
from test_nmpc import GOAL, PAPER, START, hover, paper_problem

from vtol_mj.control.nmpc import Nmpc

#: Tolerance on the inputs of fatrop's plan, relative to the largest input of IPOPT's.
U_RTOL = 1e-4


def assert_same_plan(fatrop, ipopt) -> None:
    """Same inputs within U_RTOL; the slacks within U_RTOL relative to the largest (when there are any)."""
    assert fatrop.ok and ipopt.ok and fatrop.softened == ipopt.softened
    assert np.abs(fatrop.v - ipopt.v).max() <= U_RTOL * np.abs(ipopt.v).max()
    assert np.abs(fatrop.slack - ipopt.slack).max() <= U_RTOL * max(ipopt.slack.max(), 1.0)


def test_unknown_solver_is_refused():
    with pytest.raises(ValueError, match="nlp_solver must be one of fatrop, ipopt, not 'snopt'"):
        Nmpc(PAPER, paper_problem(), PAPER.ranges, nlp_solver="snopt")


def test_a_solve_writes_no_file(tmp_path, monkeypatch):
    """casadi 3.6.6-3.6.7's fatrop plugin dumped its Hessian (``nlp_hess_l.casadi``, 14 MB) into the working
    folder at every setup (hence ``casadi>=3.7``)."""
    monkeypatch.chdir(tmp_path)
    assert Nmpc(PAPER, paper_problem(), PAPER.ranges, nlp_solver="fatrop").solve(hover(START), GOAL, 0.0).ok
    assert list(tmp_path.iterdir()) == []


def test_matches_ipopt_along_a_closed_loop():
    """35 samples of IPOPT's closed loop from hover at (7, 7, 0), each solver warm started from its own
    previous plan: the same plan at every sample, with the CBF row active throughout.

    Measured (IPOPT's plans): the smallest CBF margin of the plan is 0 (-2.8e-8) at samples 0 to 32, and
    that of the first step, the one applied, from sample 26 on, as the path skirts the inflated sphere.
    """
    pr = paper_problem()
    ipopt = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="ipopt")
    fatrop = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="fatrop")
    x = hover(START)
    active, active_first = 0, 0
    for _ in range(35):
        a, b = ipopt.solve(x, GOAL, 0.0), fatrop.solve(x, GOAL, 0.0)
        assert b.status == "fatrop Success" and b.iterations > 0 and not b.used_slack and fatrop.previous is b
        assert_same_plan(b, a)
        np.testing.assert_array_equal(b.x[0], x)
        np.testing.assert_allclose(b.x, fatrop.rollout(x, b.v), atol=1e-12)
        assert b.margin.min() >= -1e-6 and b.violation <= 1e-6
        active += abs(a.margin.min()) <= 1e-6
        active_first += abs(a.margin[0, 0]) <= 1e-6
        x = np.asarray(ipopt.step(x, a.v[0])).ravel()
    assert active >= 30 and active_first >= 5


@pytest.mark.parametrize(("horizon", "safety"), [(20, "ed"), (10, "cbf")])
def test_matches_ipopt_from_cold_starts(horizon, safety):
    """Fresh solves (the hover roll-out as the initial guess) from hover at (7, 7, 0) and from 6 random
    states around the sphere, moving and tilted: the same plans (measured: 40 of 40 such states at N = 20
    with the CBF, another seed, 5 of them softened)."""
    pr = paper_problem(horizon=horizon, safety=safety)
    ipopt = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="ipopt")
    fatrop = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="fatrop")
    rng = np.random.default_rng(3)
    c, r = pr.spheres.centers[0], pr.spheres.radii[0]
    states = [hover(START)]
    while len(states) < 7:
        x = hover(c + [1.5, 1.5, 0.0] + rng.normal(0.0, 1.0, 3) * [2.0, 2.0, 0.5])
        x[3:5], x[6:9] = rng.normal(0.0, 0.2, 2), rng.normal(0.0, 2.0, 3)
        if np.linalg.norm(x[:3] - c) > r + 0.3:
            states.append(x)
    for x in states:
        ipopt.previous = fatrop.previous = None
        ipopt._multipliers = {}
        assert_same_plan(fatrop.solve(x, GOAL, 0.0), ipopt.solve(x, GOAL, 0.0))


def test_unsafe_start_falls_back_to_slack_as_ipopt():
    """At 5 m/s straight at the sphere, 2 m from its centre (tests/test_nmpc.py): the hard problem fails on
    both, and the softened one gives the same plan and slack (measured: 8.6e-6 relative on u; fatrop 38
    iterations in all, IPOPT 90)."""
    pr = paper_problem()
    x0 = hover(pr.spheres.centers[0] + [2.0, 0.0, 0.0])
    x0[6] = -5.0
    a = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="ipopt").solve(x0, GOAL, 0.0)
    b = Nmpc(PAPER, pr, PAPER.ranges, nlp_solver="fatrop").solve(x0, GOAL, 0.0)
    assert a.softened and b.softened and b.status == "fatrop Success"
    assert b.slack.max() > 0.0 and b.margin[0, 0] < 0.0
    assert_same_plan(b, a)
    lo, hi = PAPER.ranges.T
    assert np.all((lo <= b.v) & (b.v <= hi))
