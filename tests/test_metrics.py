"""Error measures against hand-computed cases."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from maghand import metrics


def poses(n=1):
    p = np.zeros((n, 32))
    p[:, 6] = 1.0
    return p


def test_position_error_known_offset():
    a, b = poses(2), poses(2)
    b[0, :3] = (0.003, 0.004, 0.0)
    b[1, :3] = (0.0, 0.0, -0.001)
    np.testing.assert_allclose(metrics.palm_position_error_m(a, b), [0.005, 0.001])


def test_quaternion_sign_paper_vs_signless_vs_geodesic():
    a, b = poses(), poses()
    b[0, 3:7] = (0, 0, 0, -1)  # the same rotation, other sign
    assert metrics.quaternion_distance_paper(a, b)[0] == pytest.approx(2.0)
    assert metrics.quaternion_distance_signless(a, b)[0] == pytest.approx(0.0)
    assert metrics.palm_rotation_error_deg(a, b)[0] == pytest.approx(0.0, abs=1e-6)


def test_geodesic_angle_of_known_rotation():
    a, b = poses(), poses()
    b[0, 3:7] = Rotation.from_euler("y", 10, degrees=True).as_quat()
    assert metrics.palm_rotation_error_deg(a, b)[0] == pytest.approx(10.0)
    # |q - p| for a 10 degree turn: 2 sin(theta / 4)
    assert metrics.quaternion_distance_paper(a, b)[0] == pytest.approx(2 * np.sin(np.radians(10) / 4))


def test_finger_angle_wrap():
    a, b = poses(), poses()
    a[0, 7], b[0, 7] = 179.0, -179.0
    a[0, 8], b[0, 8] = 10.0, 40.0
    err = metrics.finger_angle_errors_deg(a, b)
    assert err.shape == (1, 25)
    assert err[0, 0] == pytest.approx(2.0) and err[0, 1] == pytest.approx(30.0) and err[0, 2] == 0


def test_summary_and_report_keys():
    s = metrics.summarize(np.arange(101.0))
    assert s["median"] == 50 and s["mean"] == 50 and s["p90"] == pytest.approx(90) and s["p99"] == pytest.approx(99)
    a, b = poses(10), poses(10)
    b[:, 7:] = 1.0
    report = metrics.summary_report(metrics.per_frame_errors(a, b), np.arange(10) >= 5)
    for key in ("palm_position_m", "palm_rotation_quat", "palm_rotation_deg", "finger_angle_deg"):
        assert set(report[key]) >= {"median", "mean", "p90", "p99"}
    assert report["finger_angle_deg_per_finger"]["thumb"]["median"] == pytest.approx(1.0)
    assert report["full_history"]["finger_angle_deg"]["n"] == 5 * 25
