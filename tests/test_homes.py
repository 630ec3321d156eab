"""One home per small formula (issue 23): each checked against an independent recomputation, and the
places that had their own copy."""

import math
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from conftest import BASE_SCENARIO

from vtol_mj import cli
from vtol_mj.control.cbfqp import barrier_derivatives, tie_broken_nominal
from vtol_mj.control.fallback import rollout
from vtol_mj.model.dfl import STEP_CTRL, STEP_FLAGS, STEP_NEXT, STEP_READ
from vtol_mj.model.plan import shift_stages
from vtol_mj.model.problem import MpcSettings, build_problem, predict, prediction_matrices
from vtol_mj.model.safety import Spheres, TieBreak, barrier, scaled_margin, tie_break_plane
from vtol_mj.model.state import N_XBAR, N_Z, Z_POSITION, goal_state
from vtol_mj.sim import inner
from vtol_mj.sim.build import scene_for
from vtol_mj.sim.scenario import ScenarioError, from_dict, load_scenario
from vtol_mj.studies import report

ROOT = Path(__file__).resolve().parents[1]
SPHERES = Spheres(np.array([[3.5, 3.5, 0.0], [-1.0, 2.0, 1.0]]), np.array([1.4, 0.7]))


def problem(horizon=8):
    settings = MpcSettings(dt=0.05, horizon=horizon, safety="cbf", gamma=0.1, acc_max=None)
    return build_problem(settings, SPHERES)


def test_terminal_law_is_the_clipped_lqr_feedback():
    """``clip(-K (z - z_ref), v_min, v_max)`` entry by entry; the fallback's roll-out follows it."""
    pr = problem()
    rng = np.random.default_rng(1)
    z_ref = goal_state([1.0, -2.0, 0.5], 0.3)
    for scale in (1e-3, 1.0, 100.0):  # inside the bounds, some clipped, all clipped
        z = z_ref + scale * rng.normal(size=N_Z)
        v = pr.terminal_law(z, z_ref)
        for i in range(4):
            u = -sum(pr.K[i, k] * (z[k] - z_ref[k]) for k in range(N_Z))
            assert v[i] == pytest.approx(min(max(u, pr.v_min[i]), pr.v_max[i]), rel=1e-12, abs=1e-12)
    assert not pr.terminal_law(z_ref, z_ref).any()
    z, v = rollout(pr, z_ref + rng.normal(size=N_Z), np.zeros((0, 4)), z_ref, 3)
    for k in range(3):
        np.testing.assert_array_equal(v[k], pr.terminal_law(z[k], z_ref))
        np.testing.assert_array_equal(z[k + 1], pr.A @ z[k] + pr.B @ v[k])


def test_scaled_margin_is_the_distance_beyond_the_sphere_on_numbers_and_symbols():
    """Near the surface ``H / (2 r)`` is ``|p - c| - r`` to first order; CasADi gives NumPy's number."""
    c, r = SPHERES.centers[0], SPHERES.radii[0]
    for gap in (1e-4, -1e-4, 1e-3):
        p = c + (r + gap) * np.array([0.6, 0.0, 0.8])
        assert scaled_margin(barrier(p, SPHERES), SPHERES.radii)[0] == pytest.approx(gap, rel=1e-3)
    margins = np.random.default_rng(2).normal(size=(5, 2))
    scaled = scaled_margin(margins, SPHERES.radii)
    np.testing.assert_array_equal(scaled, margins / np.array([2.8, 1.4]))
    m = ca.SX.sym("m")
    fn = ca.Function("scaled", [m], [scaled_margin(m, SPHERES.radii[1])])
    assert float(fn(margins[0, 1])) == scaled[0, 1]


def test_predict_is_the_recursion():
    """``predict`` against ``z_{k+1} = A_d z_k + B_d v_k``; a given free response gives the same states."""
    pr = problem()
    Phi_N, Gamma = prediction_matrices(pr)
    Gamma = Gamma.reshape(pr.horizon * N_Z, -1)
    rng = np.random.default_rng(3)
    z0, v = rng.normal(size=N_Z), rng.normal(size=(pr.horizon, 4))
    z = [z0]
    for vk in v:
        z.append(pr.A @ z[-1] + pr.B @ vk)
    np.testing.assert_allclose(predict(Phi_N, Gamma, z0, v), np.array(z), atol=1e-12)
    np.testing.assert_array_equal(predict(Phi_N, Gamma, z0, v, Phi_N @ z0), predict(Phi_N, Gamma, z0, v))


def test_shift_stages_moves_each_block_by_one_stage():
    """Entry ``i`` of stage ``k`` of block ``b`` (the number ``100 b + 10 k + i``) becomes stage ``k - 1``'s."""
    N, widths = 4, (2, 3, 0, 1)
    x = np.array([100 * b + 10 * k + i for b, w in enumerate(widths) for k in range(N) for i in range(w)], float)
    shifted = [100 * b + 10 * min(k + 1, N - 1) + i for b, w in enumerate(widths) for k in range(N) for i in range(w)]
    np.testing.assert_array_equal(shift_stages(x, widths, N), shifted)


def test_tie_break_plane_and_its_users():
    """(x, y) about z; (z, x) about y for a goal straight above or below; the MPC's and the filter's
    tie-breaks turn in that plane."""
    spheres = Spheres(np.array([[0.0, 0.0, 5.0], [3.0, 1.0, 0.0]]), np.array([1.0, 1.0]))
    goal = np.zeros(3)  # straight below the first sphere
    i, j = tie_break_plane(spheres, goal)
    assert list(i) == [2, 0] and list(j) == [0, 1]
    # Beyond the first sphere on its axis (away from the goal): the MPC's point turns in the z-x plane.
    point = TieBreak(spheres, goal).points(np.array([[0.0, 0.0, 7.0]]))[0, 0]
    assert point[0] != 0.0 and point[1] == 0.0 and np.linalg.norm(point - spheres.centers[0]) == pytest.approx(2.0)
    # Heading straight at the first sphere from below: the filter's snap turns in the z-x plane only.
    v = np.array([0.0, 0.0, 10.0, 0.0])
    turned = tie_broken_nominal(v, np.array([0.0, 0.0, 1.0]), spheres, goal, -np.full(4, 40.0), np.full(4, 40.0))
    assert turned[0] != 0.0 and turned[1] == 0.0 and math.hypot(turned[0], turned[2]) == pytest.approx(10.0)


def test_cbfqp_barrier_is_h():
    z = np.zeros(N_Z)
    z[list(Z_POSITION)] = p = np.array([1.0, 2.0, -0.5])
    H = barrier_derivatives(z, SPHERES)[0][0]
    np.testing.assert_allclose(H, [np.sum((p - c) ** 2) - r**2 for c, r in zip(SPHERES.centers, SPHERES.radii)])


def test_the_c_loop_is_compiled_with_the_python_layout():
    """``inner_loop.c`` types none of the numbers: its #defines come from the Python constants."""
    source = inner.LOOP_SOURCE.read_text()
    assert not re.search(r"^\s*#define", source, re.M) and not re.search(r"\b(14|28|30|64)\b", source)
    defines = dict(re.findall(r"#define (\w+) (\d+)", inner.loop_defines()))
    assert {k: int(v) for k, v in defines.items()} == {
        "VTOL_NXBAR": N_XBAR,
        "VTOL_READ": STEP_READ.start,
        "VTOL_NEXT": STEP_NEXT.start,
        "VTOL_FLAGS": STEP_FLAGS.start,
        "VTOL_CTRL": STEP_CTRL.start,
        "VTOL_MAX_NU": inner.MAX_ACTUATORS,
    }
    assert STEP_READ.stop == STEP_NEXT.start and STEP_NEXT.stop == STEP_FLAGS.start == 2 * N_XBAR
    assert STEP_FLAGS.stop - STEP_FLAGS.start == 2 and STEP_FLAGS.stop == STEP_CTRL.start


def test_samples_is_the_run_s_count():
    for duration, dt, n in ((5.0, 0.05, 100), (0.5, 0.05, 10), (1.0, 0.3, 3), (0.07, 0.05, 1)):
        sc = from_dict({**BASE_SCENARIO, "duration": duration, "controller": {"dt": dt, "horizon": 5}})
        assert sc.samples == n


@pytest.mark.parametrize(
    "change, field", [({"duration": 1e308}, "duration"), ({"physics": {"timestep": 1e-320}}, "physics.timestep")]
)
def test_a_count_too_large_to_be_a_number_is_refused(change, field):
    """``duration / dt`` or ``dt / timestep`` beyond the floats was an OverflowError (a traceback)."""
    with pytest.raises(ScenarioError, match=re.escape(field)):
        from_dict({**BASE_SCENARIO, **change})


def test_run_refuses_a_duration_of_uncountable_samples_in_one_line(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli.main(["run", "paper", "--duration", "1e308", "--no-rrd", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vtol-mj: ") and err.count("\n") == 1 and "duration" in err and not out.exists()


def test_report_draws_the_inflation_the_runs_constrain(tmp_path, monkeypatch):
    """The report's inflation is the runs' own, noise tightening included (it was the bounding radius alone)."""
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    text = text.replace("dt = 0.05\n", "dt = 0.05\nnoise_margin = 2.0\n").replace("variance = 0.0", "variance = 0.01")
    path = tmp_path / "noisy.toml"
    path.write_text(text)
    drawn = []
    monkeypatch.setattr(report, "run_set", lambda *a, **k: [])
    monkeypatch.setattr(report, "run_campaign", lambda *a, **k: ({}, []))
    monkeypatch.setattr(report, "write", lambda r, sc, inflation, *a, **k: drawn.append(inflation) or
                        report.Report(sc.name, (), [], {}, None, None))  # fmt: skip
    assert cli.main(["report", "--quick", "--scenario", str(path), "--out", str(tmp_path / "out")]) == 0
    radius = scene_for(load_scenario(path)).bounding_radius
    assert drawn == [pytest.approx(radius + 2.0 * math.sqrt(0.01), rel=1e-12)]
