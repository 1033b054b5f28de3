import numpy as np

from maghand.angles import to_leap_degrees
from maghand.net.preprocess import OutputScaler, Standardizer, unwrap_leap_angles


def test_standardizer_fits_per_channel_and_round_trips():
    rng = np.random.default_rng(0)
    scale = rng.uniform(1e-6, 1e-2, size=(7, 32))
    v = rng.normal(size=(500, 7, 32)) * scale + 3 * scale
    st = Standardizer.fit(v)
    z = st.transform(v)
    np.testing.assert_allclose(z.mean(axis=0), 0, atol=1e-5)
    np.testing.assert_allclose(z.std(axis=0), 1, atol=1e-4)
    np.testing.assert_allclose(st.inverse(z), v, rtol=1e-4, atol=1e-12)  # float32 output


def test_dead_channel_is_centred_not_amplified():
    v = np.ones((10, 7, 32))
    z = Standardizer.fit(v).transform(v)
    assert np.all(z == 0)


def test_output_scaling_eq2_corrected_maps_to_unit_interval():
    rng = np.random.default_rng(1)
    y = rng.uniform(-50, 120, size=(300, 25))
    sc = OutputScaler.fit(y)
    z = sc.transform(y)
    np.testing.assert_allclose(z.min(axis=0), -1, atol=1e-6)
    np.testing.assert_allclose(z.max(axis=0), 1, atol=1e-6)
    np.testing.assert_allclose(sc.inverse(z), y, rtol=1e-6, atol=1e-4)
    # unclamped: a value beyond the training range maps beyond 1 and back to itself
    beyond = y.max(axis=0) + 10
    assert np.all(sc.transform(beyond[None]) > 1)
    np.testing.assert_allclose(sc.inverse(sc.transform(beyond[None]))[0], beyond, rtol=1e-6)


def test_leap_unwrap_restores_signed_angles():
    angles = np.linspace(-179, 180, 400)
    np.testing.assert_allclose(unwrap_leap_angles(to_leap_degrees(angles)), angles, atol=1e-9)
    assert unwrap_leap_angles(np.array([359.0]))[0] == -1.0


def test_constant_outputs_get_a_unit_range_and_every_transform_returns_float32():
    y = np.zeros((50, 4))
    y[:, 0] = 7.0  # constant
    y[:, 1] = np.linspace(-2.0, 2.0, 50)
    y[:, 2] = 1e-14 * np.arange(50)  # a span below the 1e-12 flatness threshold: constant too
    y[:, 3] = 4e-14 * np.arange(50)  # 1.96e-12: a real range, however small
    sc = OutputScaler.fit(y)
    np.testing.assert_allclose(sc.span, [1.0, 4.0, 1.0, 1.96e-12])
    np.testing.assert_allclose(sc.low, [7.0, -2.0, 0.0, 0.0])
    z = sc.transform(y)
    assert z.dtype == np.float32
    np.testing.assert_allclose(z[:, 0], -1.0)
    np.testing.assert_allclose(sc.inverse(z)[:, 0], 7.0)
    ints = OutputScaler.fit(np.array([[0, 10], [4, 30]]))  # integer targets: float arithmetic
    np.testing.assert_allclose(ints.transform(np.array([[1, 15]])), [[-0.5, -0.5]])
    v = np.random.default_rng(3).normal(size=(40, 7, 32)) * 1e-3
    st = Standardizer.fit(v)
    assert st.transform(v).dtype == np.float32 and st.inverse(st.transform(v)).dtype == np.float64


def test_output_flatness_threshold_is_strict():
    y = np.array([[0.0], [1e-12]])  # a span of exactly the threshold is a real range
    assert OutputScaler.fit(y).span[0] == 1e-12


def test_statistics_and_maps_are_float64_whatever_the_inputs_type():
    """float32 voltages and targets (as a dataset may store them) are fitted in float64, and a network's float32
    output maps back through the float64 range: each equal to the float64 formula on the same values."""
    rng = np.random.default_rng(4)
    v32 = (rng.normal(size=(300, 7, 32)) * 1e-3 + 2e-3).astype(np.float32)
    st = Standardizer.fit(v32)
    v64 = v32.astype(float)
    np.testing.assert_array_equal(st.mean, v64.mean(axis=0))
    np.testing.assert_array_equal(st.std, v64.std(axis=0))
    np.testing.assert_allclose(st.inverse(np.float32([[1.5]])), 1.5 * st.std + st.mean, rtol=1e-15)
    y32 = rng.uniform(-50, 120, size=(200, 25)).astype(np.float32)
    sc = OutputScaler.fit(y32)
    low, high = y32.astype(float).min(axis=0), y32.astype(float).max(axis=0)
    out32 = rng.uniform(-1.2, 1.2, size=(5, 25)).astype(np.float32)
    expected = (out32.astype(float) + 1.0) / 2.0 * (high - low) + low
    assert sc.inverse(out32).dtype == np.float64
    np.testing.assert_allclose(sc.inverse(out32), expected, rtol=1e-13, atol=1e-12)
    np.testing.assert_allclose(sc.transform(y32), 2 * (y32.astype(float) - low) / (high - low) - 1, atol=1e-7)
