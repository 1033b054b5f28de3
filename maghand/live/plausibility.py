"""Is a live pose believable? Checks of the frame that went in and of the pose that came out.

A network returns a pose for any input: an all-zero frame (no hand over the
array) or a frame from a misconfigured device still produces plausible-looking
numbers. Every emitted record therefore carries ``valid`` and the reasons in
``warnings``; a consumer that ignores them gets what the network said, one that
reads them can hold the last good pose.
"""

from __future__ import annotations

import math

import numpy as np

from maghand.pose import PALM_POSITION_SLICE, PALM_QUATERNION_SLICE

#: Default smallest peak voltage (V) over all markers and coils that counts as a hand being present:
#: a hand anywhere in the working volume gives at least 0.5 mV at the strongest coil (simulated
#: generalist distribution, 1st percentile 0.6 mV); noise alone at 40 dB peaks near 0.3 mV.
MIN_SIGNAL_V = 2e-4
#: The working volume the models know (array frame, m): beyond it a pose is an extrapolation.
WORKING_VOLUME_M = ((-0.25, 0.25), (-0.25, 0.25), (0.0, 0.35))
#: Largest deviation of the emitted quaternion's norm from 1.
QUATERNION_NORM_TOLERANCE = 1e-3
#: Warnings that make a record invalid (the others are information).
INVALIDATING = {"no signal", "outside working volume", "non-unit quaternion", "non-finite output", "field distortion"}


def input_warnings(volts: np.ndarray, min_signal_v: float = MIN_SIGNAL_V) -> list[str]:
    """Warnings about one frame's voltages (M, 32) V."""
    if float(np.max(np.abs(volts))) < min_signal_v:
        return ["no signal"]
    return []


def output_warnings(pose: np.ndarray) -> list[str]:
    """Warnings about one pose vector (32,): non-finite values, a palm outside the working volume, a bad quaternion."""
    if not np.isfinite(pose).all():
        return ["non-finite output"]
    out = []
    position = pose[PALM_POSITION_SLICE].tolist()  # Python floats: a per-frame check, numpy scalars cost more
    if any(not lo <= p <= hi for p, (lo, hi) in zip(position, WORKING_VOLUME_M)):
        out.append("outside working volume")
    if abs(math.sqrt(sum(q * q for q in pose[PALM_QUATERNION_SLICE].tolist())) - 1.0) > QUATERNION_NORM_TOLERANCE:
        out.append("non-unit quaternion")
    return out


def finite_list(values: np.ndarray, decimals: int) -> list:
    """Values rounded for JSON, with None where a value is not finite (strict JSON has no NaN)."""
    rounded = np.round(np.asarray(values, dtype=float), decimals)
    if np.isfinite(rounded).all():  # every frame's case: one call, not one per value
        return rounded.tolist()
    return [float(v) if np.isfinite(v) else None for v in rounded]


#: Default threshold on the frame's reduced chi-square (noise units) above which a frame reads "field
#: distortion", for a calibrated unit (its profile corrects the frames) or the nominal simulated one: clean
#: simulated sessions score 1.0 (median) and 1.5 at the 99th percentile (results/distortion/).
DISTORTION_THRESHOLD = 3.0
#: The default without a device profile: an uncalibrated unit's gain spread (+-3 % coils, +-10 % markers) alone
#: scores about 6 (median) with a long tail (99th percentile 30-1000: the fits lose track more often), so only
#: gross distortion (a plate close under the array, steel in the hand) is called distortion.
UNCALIBRATED_THRESHOLD = 50.0
