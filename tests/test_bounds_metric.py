"""The bound in the paper's metric: Monte-Carlo medians against closed forms, window models against regression."""

import numpy as np
import pytest
from scipy import stats

from maghand.classical.crlb import paper_metric_bounds, window_covariances


def _spd(rng, n=31):
    a = rng.standard_normal((n, n))
    return a @ a.T + n * np.eye(n)


def test_medians_match_closed_forms_for_isotropic_and_independent_errors():
    sigma_p, sigma_r, sigma_f = 1e-3, 0.01, 2.0  # m, rad, degrees: the parameters' units
    cov = np.diag([sigma_p**2] * 3 + [sigma_r**2] * 3 + [sigma_f**2] * 25)[None].repeat(4, axis=0)
    out = paper_metric_bounds(cov)
    assert out["palm_position_m"] == pytest.approx(sigma_p * stats.chi(3).median(), rel=0.03)
    assert out["palm_rotation_quat"] == pytest.approx(sigma_r * stats.chi(3).median() / 2, rel=0.03)
    assert out["finger_angle_deg"] == pytest.approx(2.0 * stats.halfnorm.median(), rel=0.03)
    assert out["palm_position_sqrt_trace_m"] == pytest.approx(np.sqrt(3) * sigma_p, rel=1e-12)


def test_a_flat_error_ellipsoid_has_the_median_of_its_long_axis():
    cov = np.zeros((1, 31, 31))
    cov[0, 0, 0] = (2e-3) ** 2  # all the error along x: median |x| of a 1-D Gaussian
    cov[0, 1, 1] = cov[0, 2, 2] = 1e-18
    np.fill_diagonal(cov[0, 3:, 3:], 1e-6)
    assert paper_metric_bounds(cov)["palm_position_m"] == pytest.approx(2e-3 * stats.halfnorm.median(), rel=0.04)


def test_window_models_match_least_squares_over_six_frames():
    fisher = _spd(np.random.default_rng(0))
    fishers = np.repeat(fisher[None], 8, axis=0)
    single = np.linalg.inv(fisher)
    static = window_covariances(fishers, motion="static")
    moving = window_covariances(fishers, motion="constant_velocity")
    np.testing.assert_allclose(static[0], single, rtol=1e-6)  # the first frame has no history
    np.testing.assert_allclose(static[7], single / 6, rtol=1e-6)
    # Straight-line fit through 6 equally weighted frames, value at the last: var = 1/n + (t_end - mean)^2 / Sxx
    lags = np.arange(-5, 1.0)
    factor = 1 / 6 + (0 - lags.mean()) ** 2 / np.sum((lags - lags.mean()) ** 2)
    np.testing.assert_allclose(moving[7], single * factor, rtol=1e-6)
    with pytest.raises(ValueError, match="motion model"):
        window_covariances(fishers, motion="teleport")
