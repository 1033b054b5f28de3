"""Which of a unit's parameters a motion determines, and what motion determines the rest.

Self-calibration (maghand.classical.selfcal) fits the coil and marker gains, the backgrounds, the hand's size and
the markers' 1 / Q jointly with the poses of up to DEFAULT_FRAMES frames. How well a motion determines each
parameter follows from the poses alone: the Fisher information of the frames' voltages at the nominal unit (the
joint fit's own normal equations with no residual, the poses eliminated by the same Schur complement, the same
priors), whose inverse is the covariance the fit would state at a reduced chi-square of 1. A parameter is
determined where its predicted standard error is within its target (TARGET_SE); an undetermined one is named
with a motion that informs it (MOTIONS). The same measure serves a recorded file (the calibration report's
``coverage``) and a live session that asks for motion until all are determined (``maghand calibrate --live``,
maghand.live.guide). The backgrounds need no motion (an offset is seen in every frame) and are not listed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from maghand.classical.selfcal import DEFAULT_FRAMES, _Problem, select_frames
from maghand.forward.model import ForwardModel
from maghand.pose import FINGERS, MARKER_NAMES

#: The predicted standard error within which a parameter counts as determined: the gains and the hand's size
#: relative (0.005 = 0.5 %), 1 / Q absolute (0.001: Q 100 to about 10 %). A simulated minute of free motion
#: over the array reaches a half of each or better but for the palm markers' gains (PALM_MOTION).
TARGET_SE = {"coil_gain": 0.005, "marker_gain": 0.005, "hand_scale": 0.005, "inverse_quality": 0.001}

#: Up to this many undetermined coils are named with where they are; more, and the whole array is asked for.
FEW_COILS = 8
#: What determines the palm markers' gains: a tilted palm low over the array (predicted standard errors over simulated
#: minutes, the hand kept above the array: the free protocol's 15 degrees of tilt at 11-17 cm leave them at 0.5-0.8 %
#: in 5 of 5; 30 degrees, 9-17 cm and a wider sweep 0.30-0.45 % in 4 of 5, 0.6 % in the fifth).
PALM_MOTION = "tilt the palm (roll it left and right, pitch it up and down) and bring it low over the array"
#: The motion asked for where a marker's gain is undetermined (it trades against where the marker sits on its
#: finger: bending the finger moves the marker along a path the gain cannot mimic).
MOTIONS = {
    "thumb_marker": "pinch the thumb to each fingertip in turn",
    **{f"{finger}_marker": f"bend and straighten the {finger} finger (a fist, then spread)" for finger in FINGERS[1:]},
    "palm_marker_a": PALM_MOTION,
    "palm_marker_b": PALM_MOTION,
    "hand_scale": "raise and lower the hand with the fingers spread, then make a fist",
    "inverse_quality": "bring the fingertips together (a pinch, a fist) and apart",
}


@dataclass(frozen=True)
class Coverage:
    """Predicted standard errors of a motion's unit parameters (relative for gains and the hand's size, absolute
    for 1 / Q), over ``frames`` frames; ``coil_centers_m`` (32, 3) m place the coils for the prompts."""

    coil_gain_se: np.ndarray
    marker_gain_se: np.ndarray
    physics_se: dict
    frames: int
    coil_centers_m: np.ndarray

    def undetermined_coils(self) -> np.ndarray:
        """Indices of the coils whose gain's predicted standard error exceeds its target (NaN counts as above)."""
        return np.flatnonzero(~(self.coil_gain_se <= TARGET_SE["coil_gain"]))

    def undetermined(self) -> list[str]:
        """Parameters whose predicted standard error exceeds TARGET_SE: ``coil J``, marker names, physics names."""
        coils = [f"coil {j}" for j in self.undetermined_coils()]
        markers = [MARKER_NAMES[i] for i in np.flatnonzero(~(self.marker_gain_se <= TARGET_SE["marker_gain"]))]
        physics = [name for name, se in self.physics_se.items() if not se <= TARGET_SE[name]]
        return coils + markers + physics

    def complete(self) -> bool:
        """Every parameter determined."""
        return not self.undetermined()

    def prompts(self) -> list[str]:
        """What to do next, one line per motion, the coils first (where the hand has not been)."""
        lines = []
        coils = self.undetermined_coils()
        if coils.size > FEW_COILS:
            lines.append(f"move the hand over the whole array, low and high ({coils.size} coils not yet determined)")
        elif coils.size:
            x, y = self.coil_centers_m[coils, :2].mean(axis=0) * 1e3
            named = ", ".join(str(j) for j in coils)
            lines.append(f"move the hand over coils {named} (around x {x:.0f} mm, y {y:.0f} mm), low and high")
        for name in self.undetermined():
            if not name.startswith("coil ") and MOTIONS[name] not in lines:
                lines.append(MOTIONS[name])
        return lines

    def as_report(self) -> dict:
        """For a calibration report (JSON): the worst predicted errors, the undetermined and the prompts."""
        return {
            "frames": int(self.frames),
            "coil_gain_se_max": float(np.max(self.coil_gain_se)),
            "marker_gain_se": {name: float(se) for name, se in zip(MARKER_NAMES, self.marker_gain_se)},
            **{f"{name}_se": float(se) for name, se in self.physics_se.items()},
            "targets": dict(TARGET_SE),
            "undetermined": self.undetermined(),
            "prompts": self.prompts(),
        }


def predicted_coverage(
    model: ForwardModel,
    poses: np.ndarray,
    fit_scale: bool = True,
    fit_quality: bool = True,
    frames: int = DEFAULT_FRAMES,
) -> Coverage:
    """The coverage of the motion ``poses`` (N, 32; rows with NaN skipped) for a joint fit of ``frames`` frames
    picked across it as the fit picks them, of ``model``'s tracker and hand (its noise_v the noise, V), with the
    hand's size and 1 / Q fitted as ``fit_scale`` and ``fit_quality`` say. Fewer than two usable frames: nothing
    is determined (every standard error infinite)."""
    poses = np.asarray(poses, dtype=float)
    centers = np.asarray(model.tracker.coils.centers, dtype=float)
    usable = np.all(np.isfinite(poses), axis=1)
    physics = [name for name, on in (("hand_scale", fit_scale), ("inverse_quality", fit_quality)) if on]
    m, c = model.n_markers, centers.shape[0]
    if usable.sum() < 2:
        return Coverage(np.full(c, np.inf), np.full(m, np.inf), dict.fromkeys(physics, np.inf), 0, centers)
    chosen = poses[select_frames(usable, frames)]
    problem = _Problem(model, np.zeros((len(chosen), m, c)), chosen, fit_scale, fit_quality)
    unit = problem.start()
    residual, signal, jac_pose, jac_general = problem.linearise(chosen, unit)
    # the information alone: no residual (the measured voltages are the model's), every frame weighted 1
    blocks = problem.normal_equations(
        np.zeros_like(residual), signal, jac_pose, chosen, unit, np.ones(len(chosen)), jac_general
    )
    reduced = problem.solve(*blocks, 0.0)[2]
    se = np.sqrt(np.clip(np.diag(np.linalg.inv(reduced)), 0.0, None))
    physics_se = {}
    if fit_scale:
        physics_se["hand_scale"] = float(se[problem.index("log_hand_scale")])  # of the log: relative
    if fit_quality:
        physics_se["inverse_quality"] = float(se[problem.index("inverse_quality")])
    return Coverage(se[:c], se[c : c + m], physics_se, len(chosen), centers)
