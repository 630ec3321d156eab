"""The Kalman filter on the linear-equivalent chain (``[estimator] kind = "kalman"``)."""

from pathlib import Path

import numpy as np
import pytest

import vtol_mj
from vtol_mj.control.estimator import MEASURED, ChainKalman, SigmaPoints, kalman_update, moments, unscented
from vtol_mj.io.reader import read_log
from vtol_mj.io.writer import McapRecorder
from vtol_mj.model.state import XBAR_OF_X
from vtol_mj.sim.build import dfl_for, problem_for, scene_for
from vtol_mj.sim.scenario import from_dict, load_scenario

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"


def _scenario(**fields):
    sc = load_scenario(PAPER)
    data = sc.model_dump(mode="python")
    for section, values in fields.items():
        data[section].update(values)
    return from_dict(data, "test", sc.source_text, sc.source_dir)


@pytest.fixture(scope="module")
def clean_run():
    """The paper's task without noise, 8 s: the true chain states and the inputs held."""
    sc = _scenario()
    r = vtol_mj.run(sc, duration=8.0)
    dfl = dfl_for(scene_for(sc).vehicle)
    return sc, dfl, r.trace


def test_the_unscented_transform_is_exact_for_a_quadratic():
    """``f(x) = x' M x``: mean ``tr(M Sigma) + f(x)``; the covariance of the linear part plus the exact
    ``2 tr((M Sigma)^2)`` of the quadratic form need the fourth moments, so only the mean is checked."""
    rng = np.random.default_rng(0)
    M = rng.normal(size=(3, 3))
    M = M + M.T
    x, sigma = rng.normal(size=3), np.array([0.1, 0.3, 0.2])
    mean, cov = unscented(lambda p: np.array([p @ M @ p]), x, np.arange(3), sigma)
    assert mean[0] == pytest.approx(x @ M @ x + np.trace(M @ np.diag(sigma**2)), rel=1e-12)
    assert cov.shape == (1, 1) and cov[0, 0] > 0


def test_the_sigma_points_and_their_moments_are_the_formulas_bit_for_bit():
    """:class:`SigmaPoints` (offsets made once) gives ``x +- sqrt(n) sigma_j e_j`` exactly, and :func:`moments`
    the mean and covariance as written (NumPy's mean, ``d' d / 2n``): the filter's numbers are these formulas'."""
    rng = np.random.default_rng(2)
    x, sigma = rng.normal(size=14), rng.uniform(0.01, 0.5, len(XBAR_OF_X))
    n = len(XBAR_OF_X)
    expected = np.repeat(x[None], 2 * n, axis=0)
    for j, i in enumerate(XBAR_OF_X):
        expected[j, i] = x[i] + np.sqrt(n) * sigma[j]
        expected[n + j, i] = x[i] - np.sqrt(n) * sigma[j]
    points = SigmaPoints(XBAR_OF_X, sigma).at(x)
    assert np.array_equal(points, expected)
    y = rng.normal(size=(2 * n, 14))
    mean, cov = moments(y)
    assert np.array_equal(mean, y.mean(axis=0))
    assert np.array_equal(cov, (y - y.mean(axis=0)).T @ (y - y.mean(axis=0)) / (2 * n))


def test_the_update_is_the_textbook_one_on_the_measured_rows():
    rng = np.random.default_rng(1)
    L = rng.normal(size=(14, 14))
    P = L @ L.T + np.eye(14)
    R = np.diag(rng.uniform(0.1, 1.0, len(MEASURED)))
    z, y = rng.normal(size=14), rng.normal(size=len(MEASURED))
    S = np.eye(14)[MEASURED]
    K = P @ S.T @ np.linalg.inv(S @ P @ S.T + R)
    z1, P1 = kalman_update(z, P, y, R, MEASURED)
    np.testing.assert_allclose(z1, z + K @ (y - S @ z), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P1, (np.eye(14) - K @ S) @ P, rtol=1e-9, atol=1e-10)


def test_without_noise_the_filter_is_the_true_state_and_the_run_unchanged(clean_run):
    """Positions and velocities are read (to the 1e-6 resolution floor); accelerations and jerks are
    inferred through the chain, whose one-step error on this run is ~1e-5 (the physics step): they
    follow the truth to 1e-3. The flown path moves by less than a millimetre."""
    sc, dfl, trace = clean_run
    filtered = vtol_mj.run(_scenario(estimator={"kind": "kalman"}), duration=8.0)
    true_z = np.array([dfl.Phi(x) for x in filtered.trace.xbar])
    error = np.abs(filtered.trace.z - true_z).max(axis=0)
    assert np.all(error[MEASURED] < 1e-6) and np.all(error < 1e-3), error
    np.testing.assert_allclose(filtered.trace.position, trace.position, atol=1e-3)


def test_with_noise_the_filter_lowers_the_error_of_z0(clean_run):
    """On the noise-free path with feedback noise of variance 0.05 added (seeded), the filter's RMS
    error on every chain coordinate is below the raw measurement's: positions at most 0.6x, the
    accelerations and jerks (measured through the attitude, amplified by g) at most 0.2x."""
    sc, dfl, trace = clean_run
    pr = problem_for(sc)
    variances = np.full(12, 0.05)
    kf = ChainKalman(dfl, pr.A, pr.B, variances, np.ones(4))
    rng = np.random.default_rng(7)
    est, raw, v_held = [], [], np.zeros(4)
    for xbar, v in zip(trace.xbar, trace.v):
        measured = xbar.copy()
        measured[XBAR_OF_X] += np.sqrt(variances) * rng.standard_normal(12)
        truth = dfl.Phi(xbar)
        est.append(kf.estimate(measured, v_held) - truth)
        raw.append(dfl.Phi(measured) - truth)
        v_held = v
    ratio = np.sqrt(np.mean(np.square(est[20:]), axis=0) / np.mean(np.square(raw[20:]), axis=0))
    positions, higher = [0, 4, 8], [2, 3, 6, 7]
    assert np.all(ratio < 1.0), ratio
    assert np.all(ratio[positions] < 0.6) and np.all(ratio[higher] < 0.2), ratio


def test_the_filter_needs_a_cascade():
    with pytest.raises(vtol_mj.ScenarioError, match="estimator.kind"):
        vtol_mj.run(_scenario(estimator={"kind": "kalman"}, controller={"solver": "nmpc"}), duration=0.1)


def test_the_chance_margin_is_the_gaussian_quantile():
    """``q(1 - risk) sqrt(n' P n)`` with ``q = scipy.stats.norm.ppf``; the direction-free form is the largest."""
    from scipy.stats import norm

    from vtol_mj.control.estimator import chance_margin

    P = np.diag([0.04, 0.01, 0.0025])
    for risk in (1e-3, 0.02, 0.3):
        q = norm.ppf(1 - risk)
        assert chance_margin(P, risk) == pytest.approx(q * 0.2, rel=1e-12)
        assert chance_margin(P, risk, np.array([0.0, 0.0, 1.0])) == pytest.approx(q * 0.05, rel=1e-12)
    rng = np.random.default_rng(2)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.all(chance_margin(P, 0.01, n) <= chance_margin(P, 0.01) * (1 + 1e-12))


def test_the_propagated_covariance_is_the_time_update():
    from vtol_mj.control.estimator import kalman_predict, propagated_position_covariance
    from vtol_mj.model.state import Z_POSITION

    pr = problem_for(load_scenario(PAPER))
    rng = np.random.default_rng(4)
    L = rng.normal(size=(14, 14))
    P, W = L @ L.T, pr.B @ np.diag([1.0, 2.0, 3.0, 4.0]) @ pr.B.T
    out = propagated_position_covariance(P, pr.A, W, 6)
    pos = list(Z_POSITION)
    for k in range(7):
        np.testing.assert_allclose(out[k], P[np.ix_(pos, pos)], rtol=1e-12, atol=1e-12)
        P = kalman_predict(np.zeros(14), P, pr.A, pr.B, np.zeros(4), W)[1]


def test_the_chance_margin_holds_on_a_monte_carlo_of_the_filter():
    """20000 linear-Gaussian chains filtered by ``kalman_predict`` / ``kalman_update`` (the filter's own model:
    process noise ``B_d diag(process_std^2) B_d'``, measurement noise on the rows it reads) for 30 samples, then
    predicted open loop 0, 5 and 20 samples ahead: the fraction of runs whose true position lies beyond the
    directional margin along a fixed unit ``n`` is ``risk`` within 4 binomial standard deviations (0.02 +/- 0.004),
    and beyond the direction-free margin (the one flown) at most that."""
    from vtol_mj.control.estimator import chance_margin, kalman_predict, propagated_position_covariance
    from vtol_mj.model.state import Z_POSITION

    pr = problem_for(load_scenario(PAPER))
    A, B, M, risk, N = pr.A, pr.B, 20000, 0.02, 20
    rng = np.random.default_rng(11)
    std = np.array([1.0, 1.0, 1.0, 1.0])
    W = B @ np.diag(std**2) @ B.T
    R = np.diag(np.tile([0.05, 0.02], 4))  # position, velocity (x, y, z), yaw, yaw rate: the rows it reads
    P = np.eye(14) * 0.1
    z_hat = np.zeros((14, M))
    z = z_hat + np.sqrt(0.1) * rng.standard_normal((14, M))
    zero = np.zeros((4, M))

    def step(z):
        return A @ z + B @ (std[:, None] * rng.standard_normal((4, M)))

    for _ in range(30):
        z = step(z)
        z_hat, P = kalman_predict(z_hat, P, A, B, zero, W)
        y = z[MEASURED] + np.linalg.cholesky(R) @ rng.standard_normal((len(MEASURED), M))
        z_hat, P = kalman_update(z_hat, P, y, R, MEASURED)
    P_pos = propagated_position_covariance(P, A, W, N)
    n = np.array([0.6, -0.8, 0.0])
    tol = 4 * np.sqrt(risk * (1 - risk) / M)
    pos = list(Z_POSITION)
    for k in range(N + 1):
        if k in (0, 5, 20):
            beyond = n @ (z[pos] - z_hat[pos])
            assert abs(np.mean(beyond > chance_margin(P_pos[k], risk, n)) - risk) <= tol, k
            assert np.mean(beyond > chance_margin(P_pos[k], risk)) <= risk + tol, k
        z, z_hat = step(z), A @ z_hat


def test_the_covariance_tightening_needs_the_filter():
    with pytest.raises(vtol_mj.ScenarioError, match="controller.tightening: 'covariance' tightens by the Kalman"):
        _scenario(controller={"tightening": "covariance"})
    with pytest.raises(vtol_mj.ScenarioError, match="controller.risk"):
        _scenario(controller={"risk": 0.5}, estimator={"kind": "kalman"})


def test_the_covariance_tightening_in_the_closed_loop(tmp_path):
    """paper-chance.toml, 2 s: a user's ``"v"`` controller is given stage-wise constrained spheres whose radii grow
    along the horizon and shrink from sample to sample as the estimate settles; in the static scenario it is given
    the problem's static spheres."""
    import sys
    import textwrap

    (tmp_path / "spy.py").write_text(
        textwrap.dedent("""
        import numpy as np

        SEEN = []

        class Spy:
            output = "v"

            def __init__(self, context):
                self.K, self.problem = context.problem.K, context.problem

            def __call__(self, obs):
                SEEN.append(obs.constrained)
                return np.clip(-self.K @ (obs.z - obs.z_ref), self.problem.v_min, self.problem.v_max)
        """)
    )
    chance = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "paper-chance.toml")
    seen, traces, summaries = {}, {}, {}
    for name, sc in (("chance", chance), ("static", _scenario())):
        data = sc.model_dump(mode="python")
        data["controller"]["solver"] = "spy:Spy"
        (tmp_path / name).mkdir()
        recorder = McapRecorder(tmp_path / name)
        r = vtol_mj.run(from_dict(data, "t", "", str(tmp_path)), duration=2.0, trust_code=True, recorder=recorder)
        spy = sys.modules[f"vtol_mj_user.{(tmp_path / 'spy.py').resolve()}"]  # as the registry loads it
        seen[name] = list(spy.SEEN)
        spy.SEEN.clear()
        assert r.summary.samples == 40
        traces[name] = (r.trace, read_log(tmp_path / name / "run.mcap"))
        summaries[name] = r.summary
    static = seen["static"]
    assert all(not s.is_staged for s in static) and all(s is static[0] for s in static)
    staged = seen["chance"]
    horizon = chance.controller.horizon
    assert all(s.is_staged and s.radii.shape == (horizon + 1, 1) and s.centers.shape == (horizon + 1, 1, 3)
               for s in staged)  # fmt: skip
    grow = np.array([s.radii[:, 0] for s in staged])  # (samples, stages)
    assert np.all(np.diff(grow, axis=1) >= 0)  # the margin grows along the horizon
    assert grow[-1, 0] < grow[1, 0] and grow[-1, -1] < grow[1, -1]  # and shrinks as the estimate settles
    base = problem_for(chance).spheres.radii[0]
    assert grow.min() > base
    # The trace and the log say which radius each sample was constrained at (stage 0), not the static one: the
    # chance run's, sample by sample as given; the static run's, the inflated radius; both read back as recorded,
    # and the log's scene draws the chance run's spheres again where their radii moved.
    for trace, log in traces.values():
        np.testing.assert_array_equal(log.trace.constrained_radius, trace.constrained_radius)
    np.testing.assert_array_equal(traces["chance"][0].constrained_radius[:, 0], grow[:, 0])
    np.testing.assert_array_equal(traces["static"][0].constrained_radius, np.full((40, 1), base))
    # The summary states the chance margin at stage 0 on top of the inflation (none where the tightening is static).
    margin = grow[:, 0] - base
    assert summaries["chance"].chance_margin == pytest.approx(
        {"min": margin.min(), "median": np.median(margin), "max": margin.max()}, abs=1e-12
    )
    assert summaries["chance"].chance_margin["min"] > 0 and summaries["static"].chance_margin is None
    scenes = {name: _count(tmp_path / name / "run.mcap", "/scene/obstacles") for name in traces}
    assert scenes["static"] == 1 and scenes["chance"] == 1 + len(np.unique(grow[:, 0]))
    from rerun.chunk import RrdReader  # and the recording: the constrained spheres at every sample, or once

    for name, rows in (("static", 1), ("chance", 40)):
        store = RrdReader(tmp_path / name / "run.rrd").store().stream()
        assert sum(c.num_rows for c in store if c.entity_path == "/world/obstacles_constrained") == rows, name


def _count(path: Path, topic: str) -> int:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return sum(1 for _, channel, _ in make_reader(f).iter_messages() if channel.topic == topic)
