"""The Kalman filter on the linear-equivalent chain (``[estimator] kind = "kalman"``)."""

from pathlib import Path

import numpy as np
import pytest

import vtol_mj
from vtol_mj.control.estimator import MEASURED, ChainKalman, kalman_update, unscented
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
