"""Error measures between estimated and true pose vectors (N, 32), each a named function.

Units: metres for position, unitless for the paper's quaternion distance,
degrees for rotation angles and finger angles.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.angles import angle_difference_deg
from maghand.pose import FINGER_NAMES, FINGER_SLICE, FINGERS, PALM_POSITION_SLICE, PALM_QUATERNION_SLICE
from maghand.report import summarize


def palm_position_error_m(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean distance of palm positions (N,), m."""
    return np.linalg.norm(estimate[:, PALM_POSITION_SLICE] - truth[:, PALM_POSITION_SLICE], axis=1)


def quaternion_distance_paper(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The paper's palm rotation error: Euclidean distance |q - p| of the quaternions as given (N,), unitless."""
    return np.linalg.norm(estimate[:, PALM_QUATERNION_SLICE] - truth[:, PALM_QUATERNION_SLICE], axis=1)


def quaternion_distance_signless(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """min(|q - p|, |q + p|) (N,): the quaternion distance blind to the q ~ -q double cover."""
    q, p = estimate[:, PALM_QUATERNION_SLICE], truth[:, PALM_QUATERNION_SLICE]
    return np.minimum(np.linalg.norm(q - p, axis=1), np.linalg.norm(q + p, axis=1))


def palm_rotation_error_deg(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Geodesic angle of the rotation between estimate and truth (N,), degrees."""
    relative = Rotation.from_quat(estimate[:, PALM_QUATERNION_SLICE]).inv() * Rotation.from_quat(
        truth[:, PALM_QUATERNION_SLICE]
    )
    return np.degrees(relative.magnitude())


def finger_angle_errors_deg(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Absolute wrapped difference of each finger angle (N, 25), degrees (179 vs -179 is 2)."""
    return angle_difference_deg(estimate[:, FINGER_SLICE], truth[:, FINGER_SLICE])


def per_frame_errors(estimate: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """Every per-frame error, by name: palm measures (N,) and finger angles (N, 25)."""
    return {
        "palm_position_m": palm_position_error_m(estimate, truth),
        "palm_rotation_quat": quaternion_distance_paper(estimate, truth),
        "palm_rotation_quat_signless": quaternion_distance_signless(estimate, truth),
        "palm_rotation_deg": palm_rotation_error_deg(estimate, truth),
        "finger_angle_deg": finger_angle_errors_deg(estimate, truth),
    }


def summary_report(errors: dict[str, np.ndarray], full_history: np.ndarray) -> dict:
    """metrics.json content: top-level summaries, plus per-finger, per-DOF and full-history breakdowns.

    Args:
        errors: output of :func:`per_frame_errors`.
        full_history: (N,) bool, frames whose 5 previous frames exist in the session.
    """
    report: dict[str, dict] = {name: summarize(values) for name, values in errors.items()}
    fingers = errors["finger_angle_deg"]
    report["finger_angle_deg_per_finger"] = {
        finger: summarize(fingers[:, 5 * i : 5 * i + 5]) for i, finger in enumerate(FINGERS)
    }
    report["finger_angle_deg_per_dof"] = {name: summarize(fingers[:, k]) for k, name in enumerate(FINGER_NAMES)}
    report["full_history"] = {name: summarize(values[full_history]) for name, values in errors.items()}
    return report


def roc_curve(positive_scores: np.ndarray, negative_scores: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """False-alarm and detection rates of "score > t" for every threshold t (descending), and the area under the
    curve: the fraction of (positive, negative) pairs the score orders correctly (ties count half)."""
    pos, neg = np.asarray(positive_scores, float).ravel(), np.asarray(negative_scores, float).ravel()
    if not (pos.size and neg.size):
        return np.array([0.0, 1.0]), np.array([0.0, 1.0]), float("nan")
    thresholds = np.unique(np.concatenate([pos, neg]))[::-1]
    pos_sorted, neg_sorted = np.sort(pos), np.sort(neg)
    tpr = 1 - np.searchsorted(pos_sorted, thresholds, side="right") / pos.size
    fpr = 1 - np.searchsorted(neg_sorted, thresholds, side="right") / neg.size
    fpr, tpr = np.r_[0.0, fpr, 1.0], np.r_[0.0, tpr, 1.0]
    return fpr, tpr, float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))
