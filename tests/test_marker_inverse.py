"""The classical route's marker inverse (maghand.classical.inverse.MarkerInverse, the two-step baseline of
reproduce/compare.py) in its parts: the frame's schedule (a global search first, warm starts after, a global search
again for the markers a warm start failed, the better kept) with stand-in fits, the convergence flags at their
bounds, the reduced chi-square recomputed from the fitted poses, and the covariance's scale with the noise."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from maghand.classical.inverse import MarkerInverse, MarkerModel
from maghand.forward import ForwardModel
from maghand.forward.device import DeviceProfile
from maghand.sim.simulator import Simulator

SIGMA = 2.0**-20  # V: a power of two, so that 5 sigma / sigma is 5 exactly


def stand_in(inverse: MarkerInverse, warm_chi2, global_chi2, calls: list):
    """Replace the inverse's fits: a warm fit gives positions 1 and ``warm_chi2``, a global fit of markers idx
    positions 2 and ``global_chi2[idx]``; each call recorded (kind, markers)."""

    def fit_from(voltages, positions, axes, markers):
        calls.append(("warm", tuple(markers)))
        k = len(markers)
        return np.ones((k, 3)), np.tile([0.0, 0.0, -1.0], (k, 1)), np.asarray(warm_chi2, float)[markers].copy()

    def global_fit(voltages, markers):
        assert voltages.shape == (7, 32)  # the frame itself, searched again
        calls.append(("global", tuple(markers)))
        k = len(markers)
        return np.full((k, 3), 2.0), np.tile([0.0, 0.0, 1.0], (k, 1)), np.asarray(global_chi2, float)[markers].copy()

    inverse.fit_from, inverse.global_fit = fit_from, global_fit
    inverse.model.jacobian = lambda markers, p, n: np.ones((len(markers), 32, 5))


def strong(m: int = 7) -> np.ndarray:
    volts = np.zeros((m, 32))
    volts[:, 0] = 100 * SIGMA
    return volts


def test_the_first_frame_is_searched_globally_and_later_ones_start_from_the_last():
    inverse = MarkerInverse(ForwardModel(noise_v=SIGMA))
    calls: list = []
    stand_in(inverse, np.ones(7), np.ones(7), calls)
    first = inverse.fit(strong())
    second = inverse.fit(strong())
    assert calls == [("global", tuple(range(7))), ("warm", tuple(range(7)))]
    assert np.all(first.positions == 2.0) and np.all(second.positions == 1.0)
    np.testing.assert_array_equal(second.axes, np.tile([0.0, 0.0, 1.0], (7, 1)))  # flipped to n_z >= 0
    inverse.reset()
    inverse.fit(strong())
    assert calls[-1] == ("global", tuple(range(7)))


def test_the_markers_a_warm_start_failed_are_searched_again_and_the_better_fit_kept():
    """Markers 2 and 5 above the chi-square limit after the warm start: searched globally, those two only; marker
    2's global fit is better (kept), marker 5's worse (the warm fit stays); a marker exactly at the limit is not
    searched again."""
    inverse = MarkerInverse(ForwardModel(noise_v=SIGMA))
    calls: list = []
    warm = np.array([1.0, 1.0, 9.0, 4.0, 1.0, 6.0, 1.0])
    stand_in(inverse, np.ones(7), np.ones(7), calls)
    inverse.fit(strong())
    stand_in(inverse, warm, np.array([1, 1, 2.0, 1, 1, 8.0, 1]), calls)
    fit = inverse.fit(strong())
    assert calls[1:] == [("warm", tuple(range(7))), ("global", (2, 5))]
    np.testing.assert_array_equal(fit.chi2, [1.0, 1.0, 2.0, 4.0, 1.0, 6.0, 1.0])
    np.testing.assert_array_equal(fit.positions[:, 0], [1, 1, 2, 1, 1, 1, 1])
    np.testing.assert_array_equal(fit.converged, [True, True, True, True, True, False, True])  # 4.0 <= 4.0


def test_a_global_search_of_equal_chi_square_does_not_replace_the_warm_fit():
    inverse = MarkerInverse(ForwardModel(noise_v=SIGMA))
    calls: list = []
    stand_in(inverse, np.ones(7), np.ones(7), calls)
    inverse.fit(strong())
    stand_in(inverse, np.full(7, 6.0), np.full(7, 6.0), calls)
    assert np.all(inverse.fit(strong()).positions == 1.0)


@pytest.mark.parametrize(
    ("peak_sigmas", "chi2", "converged"),
    [(5.0, 4.0, True), (5.0, 4.0001, False), (4.999, 1.0, False), (5.5, 1.0, True), (100.0, 4.5, False)],
)
def test_a_marker_converges_at_most_four_in_reduced_chi_square_and_at_least_five_sigma_in_signal(
    peak_sigmas, chi2, converged
):
    """The defaults (chi2_limit 4, min_snr 5) at their bounds, each marker judged by its own peak voltage: one
    strong marker does not lend its signal to a weak one."""
    inverse = MarkerInverse(ForwardModel(noise_v=SIGMA))
    stand_in(inverse, np.ones(7), np.r_[chi2, np.ones(6)], [])
    volts = strong()
    volts[0, 0] = 0.0
    volts[0, 7] = -peak_sigmas * SIGMA  # the peak's magnitude counts, whatever its sign
    fit = inverse.fit(volts)
    assert fit.converged[0] == converged and fit.converged[1:].all()


def test_the_chi_square_is_each_markers_squared_residual_over_27_degrees_of_freedom():
    """A warm fit of a noisy frame: the reported reduced chi-square equals the fitted poses' noise-weighted
    squared residual over 32 - 5, recomputed from the model; a fit of the noise-free frame is better than it."""
    sim = Simulator()
    rec = sim.session("paper", 2, seed=3)
    inverse = MarkerInverse(sim)
    inverse.fit(sim.voltages(rec.pose_true, noise=False)[0])
    fit = inverse.fit(rec.voltages[1])
    model = MarkerModel(sim.forward_model())
    residual = (model.voltages(np.arange(7), fit.positions, fit.axes) - rec.voltages[1]) / inverse.sigma
    np.testing.assert_allclose(fit.chi2, np.sum(residual**2, axis=1) / 27, rtol=1e-9)
    assert 0.3 < np.mean(fit.chi2) < 3.0


def test_the_covariance_is_the_fits_inverse_information_and_scales_with_the_noise_squared():
    sim = Simulator()
    rec = sim.session("paper", 1, seed=4)
    clean = sim.voltages(rec.pose_true, noise=False)[0]
    base = sim.forward_model()
    fits = []
    for factor in (1.0, 2.0):
        inverse = MarkerInverse(ForwardModel(base.tracker, base.hand, base.device, base.noise_v * factor))
        fits.append(inverse.fit(clean))
    np.testing.assert_allclose(fits[1].covariance, 4.0 * fits[0].covariance, rtol=1e-6)
    jac = MarkerModel(base).jacobian(np.arange(7), fits[0].positions, fits[0].axes) / base.noise_v
    information = np.einsum("kja,kjb->kab", jac, jac)
    np.testing.assert_allclose(
        np.einsum("kab,kbc->kac", fits[0].covariance, information), np.broadcast_to(np.eye(5), (7, 5, 5)), atol=1e-6
    )


def test_the_inverse_fits_with_the_units_gains():
    unit = replace(
        DeviceProfile.nominal(7), coil_gains=np.linspace(0.9, 1.1, 32), marker_gains=np.linspace(0.95, 1.05, 7)
    )
    model = ForwardModel().with_device(unit)
    inverse = MarkerInverse(model)
    assert inverse.forward is model
    np.testing.assert_array_equal(inverse.model.coil_gains, unit.coil_gains)
    np.testing.assert_array_equal(inverse.sigma, np.full((7, 32), model.noise_v))


def test_the_global_search_keeps_three_candidates_per_marker_and_each_markers_best_refinement():
    """global_candidates' default is the best three grid candidates; global_fit keeps, marker by marker, the
    refinement of lowest chi-square with its own position and axis."""
    sim = Simulator()
    rec = sim.session("paper", 1, seed=6)
    inverse = MarkerInverse(sim)
    positions, axes = inverse.global_candidates(rec.voltages[0])
    assert positions.shape == (7, 3, 3) and axes.shape == (7, 3, 3)
    chi2_by_candidate = np.array([[3.0, 1.0, 2.0], [1.0, 2.0, 3.0], [2.0, 3.0, 1.0]])  # (candidate, marker)

    calls: list = []

    def fit_from(voltages, p, n, markers):  # the candidates refined in turn: 0, 1, 2
        c = len(calls)
        calls.append(c)
        np.testing.assert_array_equal(p, positions[markers, c])
        return p + c, n * (c + 1), chi2_by_candidate[c, : len(markers)].copy()

    inverse.fit_from = fit_from
    p, n, chi2 = inverse.global_fit(rec.voltages[0], np.arange(3))
    best = chi2_by_candidate.argmin(axis=0)  # candidates 1, 0, 2
    np.testing.assert_array_equal(chi2, [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(p, positions[np.arange(3), best] + best[:, None])
    np.testing.assert_array_equal(n, axes[np.arange(3), best] * (best[:, None] + 1))


def test_a_session_is_fitted_frame_by_frame_in_order_from_a_fresh_start():
    inverse = MarkerInverse(ForwardModel(noise_v=SIGMA))
    inverse._previous = (np.zeros((7, 3)), np.zeros((7, 3)))  # a warm start left from another session
    seen = []
    inverse.fit = lambda volts: seen.append((float(volts[0, 0]), inverse._previous)) or len(seen)
    frames = np.arange(3.0)[:, None, None] * np.ones((3, 7, 32))
    assert inverse.fit_session(frames) == [1, 2, 3]
    assert [v for v, _ in seen] == [0.0, 1.0, 2.0] and seen[0][1] is None
