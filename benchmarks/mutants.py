"""Mutation check: realistic one-line bugs, each put into a copy of the tree, and the tests that should catch it.

    python benchmarks/mutants.py                  # every mutant (10-20 minutes on 2 cores)
    python benchmarks/mutants.py --only 3 7       # some of them

The tree (code, tests, the committed runs) is copied once to a temporary folder; each mutant replaces one
exact piece of one file there, runs its tests with that copy first on the path (``pytest -x -q``), and puts the
file back. A mutant is *killed* when a test fails, *survived* when all pass. One line per mutant, then
``killed K of N mutants``. A kill counts only when the test that failed passes again at once on the unmutated
copy (a test that fails for another reason, such as a busy machine, catches nothing). Each mutant lists the
test modules of its own part, so every kill comes from the part the bug is in. A benchmark, not part of CI:
the suite itself is what it checks.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    """A bug: in ``path``, ``old`` (which must occur exactly once) becomes ``new``; ``tests`` should catch it."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


MUTANTS = (
    # physics
    Mutant(
        "skin effect: marker resistance as f instead of sqrt(f)",
        "maghand/forward/physics.py",
        "resistance = self.r_ac * np.sqrt(f / 100e3)",
        "resistance = self.r_ac * (f / 100e3)",
        ("tests/test_independent_references.py", "tests/test_physics.py"),
    ),
    Mutant(
        "feed-through from the wrong field component",
        "maghand/forward/physics.py",
        "self.excitation.field(points.reshape(-1, 3), self.kernel)[:, 2]",
        "self.excitation.field(points.reshape(-1, 3), self.kernel)[:, 0]",
        ("tests/test_device.py",),
    ),
    Mutant(
        "every voltage's sign flipped",
        "maghand/forward/physics.py",
        "out[sl] = flux.reshape(-1, m, self.coils.n_coils) * scale",
        "out[sl] = -flux.reshape(-1, m, self.coils.n_coils) * scale",
        ("tests/test_physics.py", "tests/test_independent_references.py"),
    ),
    Mutant(
        "loop field: a^2 - r^2 written a^2 + r^2",
        "maghand/forward/kernels.py",
        "num = (a * a - r2) * e + alpha2 * k",
        "num = (a * a + r2) * e + alpha2 * k",
        ("tests/test_objects.py", "tests/test_physics.py"),
    ),
    Mutant(
        "noise referred to the lowest-frequency marker, not the median one",
        "maghand/forward/model.py",
        "np.argsort(tracker.markers.frequencies_hz)[m // 2]",
        "np.argsort(tracker.markers.frequencies_hz)[0]",
        ("tests/test_physics.py", "tests/test_independent_references.py"),
    ),
    # objects near the tracker
    Mutant(
        "sphere response: 2 mu_r + 1 written 2 mu_r - 1",
        "maghand/sim/objects.py",
        "return ((2 * mu_r + 1) * p - 1) / ((mu_r - 1) * p + 1)",
        "return ((2 * mu_r - 1) * p - 1) / ((mu_r - 1) * p + 1)",
        ("tests/test_objects.py",),
    ),
    Mutant(
        "plate: the coils' image at d below the array instead of 2d",
        "maghand/sim/objects.py",
        "positions.reshape(-1, 3) - (0.0, 0.0, 2 * z_plate))",
        "positions.reshape(-1, 3) - (0.0, 0.0, z_plate))",
        ("tests/test_objects.py",),
    ),
    Mutant(
        "an object's direct term put in phase",
        "maghand/sim/objects.py",
        "direct = direct + 1j * (markers.omega * factor)[:, None] * flux[:, None, :]",
        "direct = direct + (markers.omega * factor)[:, None] * flux[:, None, :]",
        ("tests/test_objects.py",),
    ),
    # a real unit
    Mutant(
        "device correction adds the background instead of removing it",
        "maghand/forward/device.py",
        "return (np.asarray(volts, dtype=float) - offset) / gains",
        "return (np.asarray(volts, dtype=float) + offset) / gains",
        ("tests/test_device.py", "tests/test_calibration.py"),
    ),
    # kinematics and ground truth
    Mutant(
        "the left hand mirrored in y instead of x",
        "maghand/forward/hand.py",
        "mirror = np.array([-1.0, 1.0, 1.0])",
        "mirror = np.array([1.0, -1.0, 1.0])",
        ("tests/test_hand.py", "tests/test_augment.py"),
    ),
    Mutant(
        "optical dropouts: the loss probability without its 1 / (1 - f)",
        "maghand/sim/groundtruth.py",
        "p_lose = p_recover * self.dropout_fraction / (1 - self.dropout_fraction)",
        "p_lose = p_recover * self.dropout_fraction",
        ("tests/test_dataset.py",),
    ),
    # preprocessing and export
    Mutant(
        "history windows padded with zeros where the contract says edge",
        "maghand/io/recording.py",
        'if padding == "zeros":\n        windows[index < 0] = 0',
        'if padding != "zeros":\n        windows[index < 0] = 0',
        ("tests/test_dataset.py", "tests/test_preprocess.py"),
    ),
    Mutant(
        "the in-graph inverse of Eq. 2 loses its factor 1/2",
        "maghand/net/layers.py",
        "return (x + 1.0) * 0.5 * self.span + self.low",
        "return (x + 1.0) * self.span + self.low",
        ("tests/test_independent_references.py", "tests/test_model.py"),
    ),
    # metrics
    Mutant(
        "rotation error without the inverse",
        "maghand/metrics.py",
        "Rotation.from_quat(estimate[:, PALM_QUATERNION_SLICE]).inv() * Rotation.from_quat(",
        "Rotation.from_quat(estimate[:, PALM_QUATERNION_SLICE]) * Rotation.from_quat(",
        ("tests/test_metrics.py", "tests/test_independent_references.py"),
    ),
    Mutant(
        "angles wrapped into [-180, 180) without the 180 fix",
        "maghand/angles.py",
        "return np.where(wrapped == -180.0, 180.0, wrapped)",
        "return wrapped",
        ("tests/test_metrics.py", "tests/test_dataset.py"),
    ),
    # the live path
    Mutant(
        "the live window fed newest-first",
        "maghand/live/window.py",
        "        return buf, lost",
        "        return buf[::-1], lost",
        ("tests/test_live_protocol.py", "tests/test_runtimes.py"),
    ),
    Mutant(
        "the left hand reads the right hand's channels",
        "maghand/live/estimate.py",
        "first = self.hands[-1].channels.stop if self.hands else 0",
        "first = 0",
        ("tests/test_twohands.py", "tests/test_independent_references.py"),
    ),
    Mutant(
        "rejected frames counted as lost on the link",
        "maghand/io/frames.py",
        "lost = max(gap - self._unread - (packets - self._packets_at_last_accepted), 0)",
        "lost = max(gap - (packets - self._packets_at_last_accepted), 0)",
        ("tests/test_live_protocol.py",),
    ),
    Mutant(
        "CRC check skipped",
        "maghand/io/protocol.py",
        "if zlib.crc32(content) != crc:",
        "if False:",
        ("tests/test_live_protocol.py",),
    ),
    Mutant(
        "FFT demodulation amplitude 1/n instead of 2/n",
        "maghand/io/demodulate.py",
        "return (2.0 / n) * spectrum[:, bins].real.T * volts_per_lsb",
        "return (1.0 / n) * spectrum[:, bins].real.T * volts_per_lsb",
        ("tests/test_live_protocol.py", "tests/test_independent_references.py"),
    ),
    Mutant(
        "field check: chi-square per 32 channels, not per 27 degrees of freedom",
        "maghand/forward/kernels.py",
        "chi2[k] = np.sum((resid - predicted) ** 2) / (n_coils - 5)",
        "chi2[k] = np.sum((resid - predicted) ** 2) / n_coils",
        ("tests/test_edges_consistency.py", "tests/test_consistency.py"),
    ),
    # the forward model and the refined estimator
    Mutant(
        "loop gradient: dK/dm with (E + (1 - m) K)",
        "maghand/forward/kernels.py",
        "dk = (e - (1.0 - m) * k) / (2.0 * m * (1.0 - m))",
        "dk = (e + (1.0 - m) * k) / (2.0 * m * (1.0 - m))",
        ("tests/test_forward.py",),
    ),
    Mutant(
        "loop gradient on the axis: dB_x/dz at half its value",
        "maghand/forward/kernels.py",
        "du_dz = 3.0 * MU0 * current",
        "du_dz = 1.5 * MU0 * current",
        ("tests/test_forward.py",),
    ),
    Mutant(
        "kinematic Jacobian: intermediate flexion about the bone instead of -x",
        "maghand/forward/kernels.py",
        "axes_w[f, 3] = -prox[:, 0]",
        "axes_w[f, 3] = -prox[:, 1]",
        ("tests/test_forward.py",),
    ),
    Mutant(
        "kinematic Jacobian: the left hand's derivatives not mirrored",
        "maghand/forward/kernels.py",
        "lx = (w[1] * rz - w[2] * ry) * DEG * mirror_x",
        "lx = (w[1] * rz - w[2] * ry) * DEG",
        ("tests/test_forward.py",),
    ),
    Mutant(
        "free gains: dg/dq without the factor 2",
        "maghand/classical/lm.py",
        "acc += (data[i, j] - 2.0 * g * unit[i, j]) * jac[i, j, columns[c]]",
        "acc += (data[i, j] - g * unit[i, j]) * jac[i, j, columns[c]]",
        ("tests/test_refined.py",),
    ),
    Mutant(
        "finger prior: gradient without its 1/sigma",
        "maghand/classical/lm.py",
        "gradient[6 + k] += r / prior_deg",
        "gradient[6 + k] += r",
        ("tests/test_refined.py",),
    ),
    Mutant(
        "tracking filter: the prediction's pose covariance without the velocity's",
        "maghand/classical/filter.py",
        "covariance[:n, :n] = pp + pv + pv.T + vv",
        "covariance[:n, :n] = pp + vv",
        ("tests/test_filter.py",),
    ),
    Mutant(
        "tracking filter: the velocity not corrected by the pose's innovation",
        "maghand/classical/filter.py",
        "prediction.velocity + gain @ innovation",
        "prediction.velocity",
        ("tests/test_filter.py",),
    ),
    Mutant(
        "refined position std: the variance, not its square root",
        "maghand/classical/refined.py",
        "return float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0)))",
        "return float(max(np.trace(cov[:3, :3]), 0.0))",
        ("tests/test_refined.py",),
    ),
    Mutant(
        "refined residual: chi-square per 224 channels, not per degree of freedom",
        "maghand/classical/refined.py",
        "self.dof = model.n_markers * model.n_coils - N_PARAMS - (model.n_markers if free_gains else 0)",
        "self.dof = model.n_markers * model.n_coils",
        ("tests/test_refined.py",),
    ),
    Mutant(
        "hand size: the parabola's vertex at +b/2a",
        "maghand/classical/refined.py",
        "return float(np.clip(-b / (2 * a), x[0], x[-1]))",
        "return float(np.clip(b / (2 * a), x[0], x[-1]))",
        ("tests/test_refined.py",),
    ),
    # the recorder and the file format
    Mutant(
        "recordings with non-increasing time accepted",
        "maghand/io/recording.py",
        "    if np.any(steps <= 0):",
        "    if np.any(steps < 0):",
        ("tests/test_dataset.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "recordings with non-unit quaternions accepted (tolerance 1e-1)",
        "maghand/io/recording.py",
        "np.max(np.abs(norms - 1)) > 1e-3",
        "np.max(np.abs(norms - 1)) > 1e-1",
        ("tests/test_dataset.py",),
    ),
    Mutant(
        "the recorder interpolates finger angles without unwrapping",
        "maghand/record/align.py",
        "unwrapped = np.unwrap(values[:, idx], period=360.0, axis=0)",
        "unwrapped = values[:, idx]",
        ("tests/test_recorder_parts.py",),
    ),
    Mutant(
        "clock envelope: the upper hull instead of the lower",
        "maghand/io/clock.py",
        "while len(hull) >= 2 and _cross(hull[-2], hull[-1], p) <= 0:",
        "while len(hull) >= 2 and _cross(hull[-2], hull[-1], p) >= 0:",
        ("tests/test_recorder_parts.py",),
    ),
    Mutant(
        "clock envelope over 2 s instead of the configured window",
        "maghand/io/clock.py",
        "            while buckets[0][1] < device_time_s - self.window_s:",
        "            while buckets[0][1] < device_time_s - 2.0:",
        ("tests/test_recorder_parts.py",),
    ),
    Mutant(
        "kernel time stamp: nanoseconds read as microseconds",
        "maghand/io/clock.py",
        "return data, addr, max(now - (seconds + nanoseconds * 1e-9), 0.0)",
        "return data, addr, max(now - (seconds + nanoseconds * 1e-6), 0.0)",
        ("tests/test_recorder_parts.py",),
    ),
    Mutant(
        "a streaming recording written in place, not under its temporary name",
        "maghand/io/streaming.py",
        'self._file = h5py.File(self._growing.partial, "w", libver="latest")',
        'self._file = h5py.File(self.path, "w", libver="latest")',
        ("tests/test_recorder_parts.py",),
    ),
    # files, configurations and what is read from elsewhere
    Mutant(
        "config ranges: the upper bound exclusive",
        "maghand/config.py",
        "return bool(above and value <= high)",
        "return bool(above and value < high)",
        ("tests/test_config.py",),
    ),
    Mutant(
        "config ranges: the lower bound always inclusive",
        "maghand/config.py",
        "above = value >= low if low_inclusive else value > low",
        "above = value >= low",
        ("tests/test_config.py",),
    ),
    Mutant(
        "config: a base cycle not detected",
        "maghand/config.py",
        "if here in chain:",
        "if False:",
        ("tests/test_config.py",),
    ),
    Mutant(
        "safe reader: one level deeper than the bound accepted",
        "maghand/io/safe.py",
        "            if depth > max_depth:",
        "            if depth > max_depth + 1:",
        ("tests/test_io_safe.py",),
    ),
    Mutant(
        "safe reader: aliases counted once, not per use",
        "maghand/io/safe.py",
        "sizes[key] = 1 + sum(sizes[id(child)] for child in children)",
        "sizes[key] = 1 + len(children)",
        ("tests/test_io_safe.py",),
    ),
    Mutant(
        "outputs: an existing file replaced without --overwrite",
        "maghand/io/outputs.py",
        "if os.path.lexists(path) and not overwrite:",
        "if os.path.lexists(path) and overwrite:",
        ("tests/test_outputs.py",),
    ),
    Mutant(
        "model hash list: a key that leads out of the run through a link accepted",
        "maghand/net/run.py",
        "    if not path.is_relative_to(root):",
        "    if False:",
        ("tests/test_model_trust.py",),
    ),
    Mutant(
        "metadata: negative marker frequencies accepted",
        "maghand/net/run.py",
        "if not all(_is_number(f) and 0 < f < 1e9 for f in freqs):",
        "if not all(_is_number(f) and f < 1e9 for f in freqs):",
        ("tests/test_model_trust.py",),
    ),
    Mutant(
        "profile gains: outside the range only if below and above at once",
        "maghand/forward/device.py",
        "outside = np.nonzero((values[key] < low) | (values[key] > high))[0]",
        "outside = np.nonzero((values[key] < low) & (values[key] > high))[0]",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "calibration: constant voltages not refused",
        "maghand/classical/calibrate.py",
        "    if changing.mean() < 0.5:",
        "    if changing.mean() < 0.0:",
        ("tests/test_calibration.py",),
    ),
    # the live path's checks and counters
    Mutant(
        "no-signal check at or below the threshold instead of below",
        "maghand/live/plausibility.py",
        "    if float(np.max(np.abs(volts))) < min_signal_v:",
        "    if float(np.max(np.abs(volts))) <= min_signal_v:",
        ("tests/test_plausibility.py",),
    ),
    Mutant(
        "a stalled device clock warned on every frame",
        "maghand/io/frames.py",
        "            if self._clock_moving:  # once per stall",
        "            if True:  # once per stall",
        ("tests/test_live_protocol.py",),
    ),
    Mutant(
        "fixed lag smooths across a gap",
        "maghand/live/lag.py",
        'if not _usable(record, pose) or record["gap_before"] != 0 or run.filtered != (own is not None):',
        "if not _usable(record, pose) or run.filtered != (own is not None):",
        ("tests/test_live_lag.py",),
    ),
    Mutant(
        "central differences divided by one step instead of two",
        "maghand/classical/posefit.py",
        "return ((out[:p] - out[p:]) / (2 * steps[:, None])).T",
        "return ((out[:p] - out[p:]) / steps[:, None]).T",
        ("tests/test_classical.py",),
    ),
    # the less-taken paths (issue 39): boundaries, time units and signs, trust, scoring, options
    Mutant(
        "a palm beyond -2 m accepted (the volume check without abs)",
        "maghand/io/recording.py",
        "np.max(np.abs(poses[:, PALM_POSITION_SLICE])) > WORKING_VOLUME_M:",
        "np.max(poses[:, PALM_POSITION_SLICE]) > WORKING_VOLUME_M:",
        ("tests/test_edges_recording.py",),
    ),
    Mutant(
        "the frame-rate bound on the median step (bursty host arrivals refused)",
        "maghand/io/recording.py",
        "np.mean(steps) < 1.0 / MAX_FRAME_RATE_HZ:",
        "np.median(steps) < 1.0 / MAX_FRAME_RATE_HZ:",
        ("tests/test_edges_recording.py",),
    ),
    Mutant(
        "a finger angle of -180 degrees accepted",
        "maghand/io/recording.py",
        "np.any(good[:, FINGER_SLICE] <= -180.0)",
        "np.any(good[:, FINGER_SLICE] < -180.0)",
        ("tests/test_edges_recording.py",),
    ),
    Mutant(
        "fixed lag: the tracking filter's records smoothed by Savitzky-Golay, not its RTS smoother",
        "maghand/live/lag.py",
        "        if run.filtered:\n",
        "        if False:\n",
        ("tests/test_live_lag.py",),
    ),
    Mutant(
        "offline estimate: device times in ms, not us",
        "maghand/live/offline.py",
        'device_us = np.round(np.asarray(rec.extras.get("device_time_s", rec.time)) * 1e6).astype(np.int64)',
        'device_us = np.round(np.asarray(rec.extras.get("device_time_s", rec.time)) * 1e3).astype(np.int64)',
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "estimate --lag: every frame takes its record's rounded pose",
        "maghand/live/offline.py",
        'if record["lag_frames"]:',
        "if True:",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked reader: device times truncated to us, not rounded",
        "maghand/live/chunked.py",
        "return np.asarray(sequence, np.int64), np.round(np.asarray(times) * 1e6).astype(np.int64), volts",
        "return np.asarray(sequence, np.int64), (np.asarray(times) * 1e6).astype(np.int64), volts",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "LSL stamps: the clock offset subtracted",
        "maghand/live/lsl.py",
        "stamp = device_s + self.clock.offset_at(device_s) + self.lsl_minus_monotonic_s",
        "stamp = device_s - self.clock.offset_at(device_s) + self.lsl_minus_monotonic_s",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "LSL stamps: a lagged record stamped with the newest frame's time",
        "maghand/live/lsl.py",
        'self.pending.append((sample_of(records), records[0]["device_time_us"] * 1e-6))',
        "self.pending.append((sample_of(records), device_time_us * 1e-6))",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "timeline: device times on the device's origin, not from the host's first time",
        "maghand/io/timeline.py",
        'return Timeline(float(rec.time[0]) + device - device[0], period, slots, "device")',
        'return Timeline(float(rec.time[0]) + device, period, slots, "device")',
        ("tests/test_edges_time.py", "tests/test_exports.py"),
    ),
    Mutant(
        "timeline: the median over every step (lost frames' double steps in it)",
        "maghand/io/timeline.py",
        "steps = np.diff(device_s)[np.diff(slots) == 1]",
        "steps = np.diff(device_s)",
        ("tests/test_edges_time.py", "tests/test_exports.py"),
    ),
    Mutant(
        "timeline: the span fallback at a whole frame's drift, not half",
        "maghand/io/timeline.py",
        "if abs(slots[-1] * median - span) <= 0.5 * median:",
        "if abs(slots[-1] * median - span) <= 1.0 * median:",
        ("tests/test_edges_time.py", "tests/test_exports.py"),
    ),
    Mutant(
        "run hashes: a folder's digest without its files' names",
        "maghand/net/run.py",
        'digest.update(file.relative_to(path).as_posix().encode() + b"\\0" + file.read_bytes())',
        "digest.update(file.read_bytes())",
        ("tests/test_edges_trust.py",),
    ),
    Mutant(
        "run hashes: a name owns a longer name's keys",
        "maghand/net/run.py",
        'return [k for k in listed if k == name or k.startswith(name.rstrip("/") + "/")]',
        "return [k for k in listed if k.startswith(name)]",
        ("tests/test_edges_trust.py",),
    ),
    Mutant(
        "trusted SavedModel: the weights not checked",
        "maghand/net/run.py",
        '            self.verify_weights()\n            self.verify_files(["savedmodel"])',
        '            self.verify_files(["savedmodel"])',
        ("tests/test_edges_trust.py",),
    ),
    Mutant(
        "trusted SavedModel: a file its export did not write accepted",
        "maghand/net/run.py",
        '            self.verify_only_listed("savedmodel")',
        "            pass",
        ("tests/test_edges_trust.py",),
    ),
    Mutant(
        "scoring: a live estimate's validity from its last hand",
        "maghand/live/scoring.py",
        'flags = np.asarray(rec.extras["estimate_valid"]).reshape(rec.n_frames, -1)[:, k] > 0',
        'flags = np.asarray(rec.extras["estimate_valid"]).reshape(rec.n_frames, -1)[:, -1] > 0',
        ("tests/test_edges_scoring.py", "tests/test_edges_two_hands.py"),
    ),
    Mutant(
        "scoring: --include-invalid scores non-finite estimates",
        "maghand/live/scoring.py",
        "chosen = finite if include_invalid else finite & np.asarray(estimate_valid, bool)",
        "chosen = np.ones_like(finite) if include_invalid else finite & np.asarray(estimate_valid, bool)",
        ("tests/test_edges_scoring.py",),
    ),
    Mutant(
        "online calibration: a clock that ran back moves the correction",
        "maghand/live/autocal.py",
        "elapsed = 0.0 if self._last_time is None else max(device_time_s - self._last_time, 0.0)",
        "elapsed = 0.0 if self._last_time is None else abs(device_time_s - self._last_time)",
        ("tests/test_edges_autocal.py",),
    ),
    Mutant(
        "online calibration: a frame at the residual bound dropped",
        "maghand/live/autocal.py",
        "residual > MAX_RESIDUAL:",
        "residual >= MAX_RESIDUAL:",
        ("tests/test_edges_autocal.py",),
    ),
    Mutant(
        "hand size: the palm markers not scaled",
        "maghand/forward/hand.py",
        "palm_sites=tuple(replace(s, offset=tuple(np.asarray(s.offset) * scale)) for s in base.palm_sites),",
        "palm_sites=base.palm_sites,",
        ("tests/test_edges_forward.py",),
    ),
    Mutant(
        "exports: the estimate's validity from its last hand",
        "maghand/exports/__init__.py",
        "valid = flags.reshape(rec.n_frames, -1)[:, k] > 0",
        "valid = flags.reshape(rec.n_frames, -1)[:, -1] > 0",
        ("tests/test_edges_exports.py", "tests/test_edges_two_hands.py"),
    ),
    Mutant(
        "alignment: the gap limit exclusive",
        "maghand/record/align.py",
        "& (gap <= max_gap_s)",
        "& (gap < max_gap_s)",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "alignment: a frame exactly at the last sample has no bracket",
        "maghand/record/align.py",
        "has_after = exact | (before + 1 < len(sample_times))",
        "has_after = before + 1 < len(sample_times)",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "alignment: a valid-flagged sample's missing value interpolated",
        "maghand/record/align.py",
        "good = sample_valid & np.all(np.isfinite(values), axis=1)",
        "good = sample_valid",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    # issue 39, exports/report/scoring/timeline/summary: session edges, the less-taken sources and options, units
    Mutant(
        "exports: invalid first frames hold frame 0 (itself invalid), not the first valid pose",
        "maghand/exports/__init__.py",
        "index[index < 0] = int(np.flatnonzero(valid)[0])",
        "index[index < 0] = 0",
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "exports: an estimate flagged 0 counted valid",
        "maghand/exports/__init__.py",
        "valid = flags.reshape(rec.n_frames, -1)[:, k] > 0",
        "valid = flags.reshape(rec.n_frames, -1)[:, k] >= 0",
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "BVH: the frame time to 6 decimals (a 240 Hz recording drifts)",
        "maghand/exports/bvh.py",
        "Frame Time: {frame_time_s:.8f}",
        "Frame Time: {frame_time_s:.6f}",
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "BVH: channels declared X Y Z for angles written Z X Y",
        "maghand/exports/bvh.py",
        'rotation = "Zrotation Xrotation Yrotation"',
        'rotation = "Xrotation Yrotation Zrotation"',
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "BVH: the left hand's finger bases not mirrored",
        "maghand/exports/bvh.py",
        'out[:, 0] = hand.finger_bases @ (MIRROR if hand.side == "left" else np.eye(3))',
        "out[:, 0] = hand.finger_bases",
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "BVH: gimbal lock taken a micro-radian early",
        "maghand/exports/bvh.py",
        "locked = cos_x < 1e-9",
        "locked = cos_x < 1e-6",
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "C3D: the size check counts 12 bytes a point (a short file accepted)",
        "maghand/exports/c3d.py",
        "expected = (data_start - 1) * C3D_BLOCK + frames * points * 16",
        "expected = (data_start - 1) * C3D_BLOCK + frames * points * 12",
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "C3D: the size check without the header's data start",
        "maghand/exports/c3d.py",
        "if data_start < 2 or size < expected:",
        "if size < expected:",
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "C3D: the pose source parameter holds the hand's side",
        "maghand/exports/c3d.py",
        'c3d.add_parameter("MAGHAND", "POSE_SOURCE", source)',
        'c3d.add_parameter("MAGHAND", "POSE_SOURCE", hand.side)',
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "CSV: the quaternion columns named in metres",
        "maghand/exports/table.py",
        "    + PALM_NAMES[PALM_QUATERNION_SLICE]\n",
        '    + tuple(f"{name}_m" for name in PALM_NAMES[PALM_QUATERNION_SLICE])\n',
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    Mutant(
        "report: a block's body matched on one line only (no re.S)",
        "maghand/report.py",
        r'(?P<body>.*?)(<!-- end -->)", re.S)',
        r'(?P<body>.*?)(<!-- end -->)")',
        ("tests/test_edges_report.py",),
    ),
    Mutant(
        "report: the paper table's ratio paper / ours",
        "maghand/report.py",
        'ratio = {k: metrics[k]["median"] / PAPER_MEDIANS[k] for k in PAPER_MEASURES}',
        'ratio = {k: PAPER_MEDIANS[k] / metrics[k]["median"] for k in PAPER_MEASURES}',
        ("tests/test_edges_report.py",),
    ),
    Mutant(
        "scoring: the table's p90 column shows the median",
        "maghand/live/scoring.py",
        'MEASURES[k].show(report[k]["p90"]),',
        'MEASURES[k].show(report[k]["median"]),',
        ("tests/test_edges_scoring.py", "tests/test_edges_two_hands.py"),
    ),
    Mutant(
        "scoring: the medians line's degrees are the quaternion distance",
        "maghand/live/scoring.py",
        "= {show('palm_rotation_deg')}°",
        "= {show('palm_rotation_quat')}°",
        ("tests/test_edges_scoring.py", "tests/test_edges_two_hands.py"),
    ),
    Mutant(
        "scoring: --truth recorded takes pose_true where the file has one",
        "maghand/live/scoring.py",
        'if truth == "exact" or (truth == "auto" and rec.pose_true is not None):',
        'if truth == "exact" or rec.pose_true is not None:',
        ("tests/test_edges_scoring.py", "tests/test_edges_two_hands.py"),
    ),
    Mutant(
        "timeline: a two-frame recording never on the device's clock",
        "maghand/io/timeline.py",
        "if device is not None and rec.n_frames >= 2:",
        "if device is not None and rec.n_frames > 2:",
        ("tests/test_edges_time.py", "tests/test_exports.py"),
    ),
    Mutant(
        "timeline: repeated device stamps taken as increasing",
        "maghand/io/timeline.py",
        "if np.all(np.isfinite(device)) and np.all(np.diff(device) > 0):",
        "if np.all(np.isfinite(device)) and np.all(np.diff(device) >= 0):",
        ("tests/test_edges_time.py", "tests/test_exports.py"),
    ),
    Mutant(
        "timeline: the stamps' grid accepts two frames in one slot",
        "maghand/io/timeline.py",
        "if np.any(np.diff(slots) <= 0):",
        "if np.any(np.diff(slots) < 0):",
        ("tests/test_edges_time.py", "tests/test_exports.py"),
    ),
    Mutant(
        "chunked: the seam compared on the chunk's first frames, not its last",
        "maghand/live/chunked.py",
        'd = np.abs(part["pose"][-extra:] - after["pose"][:extra]) if extra else np.zeros((0, 32))',
        'd = np.abs(part["pose"][:extra] - after["pose"][:extra]) if extra else np.zeros((0, 32))',
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: the seam's angle difference taken over the palm position",
        "maghand/live/chunked.py",
        "seams_deg.append(float(np.nanmax(d[:, FINGER_SLICE], initial=0.0)))",
        "seams_deg.append(float(np.nanmax(d[:, PALM_POSITION_SLICE], initial=0.0)))",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: --lag longer than the seam not estimated past a chunk's end",
        "maghand/live/chunked.py",
        "self.chunks = plan_chunks(n, chunk_frames, max(warmup, lag), max(SEAM_FRAMES, lag))",
        "self.chunks = plan_chunks(n, chunk_frames, max(warmup, lag), SEAM_FRAMES)",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: each chunk's seam frames kept in the output",
        "maghand/live/chunked.py",
        "kept = [c.stop - c.start for c in chunks]",
        "kept = [c.end - c.start for c in chunks]",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "estimate output: the pose written where the estimate is not valid",
        "maghand/live/estimate_output.py",
        'pose[part] = np.where(out["valid"][part, None], out["pose"][part], np.nan)',
        'pose[part] = out["pose"][part]',
        ("tests/test_edges_scoring.py",),
    ),
    Mutant(
        "estimate output: the truth view without the input's validity",
        "maghand/live/estimate_output.py",
        'for k in ("input_pose", "input_valid") if "extras" in f and k in f["extras"]}',
        'for k in ("input_pose",) if "extras" in f and k in f["extras"]}',
        ("tests/test_edges_scoring.py",),
    ),
    Mutant(
        "summary: latency p99 as p90",
        "maghand/live/summary.py",
        "p50, p99 = np.percentile(values, [50, 99])",
        "p50, p99 = np.percentile(values, [50, 90])",
        ("tests/test_edges_summary.py",),
    ),
    Mutant(
        "summary: a latency of 0 ms dropped",
        "maghand/live/summary.py",
        'if record.get("latency_ms") is not None:',
        'if record.get("latency_ms"):',
        ("tests/test_edges_summary.py",),
    ),
    Mutant(
        "summary: the residual's mean, not its median",
        "maghand/live/summary.py",
        'residual = f"residual median {np.median(np.asarray(self.residuals)):.2f}"',
        'residual = f"residual median {np.mean(np.asarray(self.residuals)):.2f}"',
        ("tests/test_edges_summary.py",),
    ),
    Mutant(
        "summary: poses all at one device time divide by zero",
        "maghand/live/summary.py",
        "if first_s is None or last_s is None or frames < 2 or last_s <= first_s:",
        "if first_s is None or last_s is None or frames < 2 or last_s < first_s:",
        ("tests/test_edges_summary.py",),
    ),
    Mutant(
        "summary: bad headers counted from the CRC errors",
        "maghand/live/summary.py",
        'rejected["bad header"] = counters.get("decoder_bad_headers", 0)',
        'rejected["bad header"] = counters.get("decoder_crc_errors", 0)',
        ("tests/test_edges_summary.py",),
    ),
    Mutant(
        "chunked: --lag's records of the warm-up frames kept",
        "maghand/live/chunked.py",
        'out["records"] = lagged[keep_from:]',
        'out["records"] = lagged',
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: a warm-up inside the size's refinement judged by its chunk's start, not its first frame",
        "maghand/live/chunked.py",
        "first = 0 if carried is not None and c.first < carried.settled_at else c.first",
        "first = 0 if carried is not None and c.start < carried.settled_at else c.first",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "summary: an infinite latency in the percentiles",
        "maghand/live/summary.py",
        "values = values[np.isfinite(values)]",
        "values = values[~np.isnan(values)]",
        ("tests/test_edges_summary.py",),
    ),
    Mutant(
        "chunked: a later chunk's estimator built for the spec's side, not the carried one",
        "maghand/live/chunked.py",
        "{side or self.side: self.model},",
        "{self.side: self.model},",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: the carried hand size not given to a later chunk's estimator",
        "maghand/live/chunked.py",
        "hand_scale=self.hand_scale if hand_scale is None else hand_scale,",
        "hand_scale=self.hand_scale,",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: a chunk's trackers the pristine ones themselves (an earlier chunk's state carried)",
        "maghand/live/chunked.py",
        "hand.refined, hand.consistency = copy.deepcopy(refined), copy.deepcopy(consistency)",
        "hand.refined, hand.consistency = refined, consistency",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: a later chunk's frame counter from its kept start, not its warm-up's first frame",
        "maghand/live/chunked.py",
        "refined.frame_count = first + (carried.counter_offset if carried is not None else 0)",
        "refined.frame_count = start + (carried.counter_offset if carried is not None else 0)",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: the counter's phase one frame off",
        "maghand/live/chunked.py",
        "return Carried(refined.side, float(refined.scale), estimator.frame_count - (k + 1), k + 1)",
        "return Carried(refined.side, float(refined.scale), estimator.frame_count - k, k + 1)",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "chunked: one cached estimator whatever side and size a chunk carries",
        "maghand/live/chunked.py",
        "key = (spec, None if carried is None else (carried.side, carried.hand_scale))",
        "key = (spec, None)",
        ("tests/test_edges_time.py",),
    ),
    Mutant(
        "BVH: motion values to 3 decimals (10 um, a millidegree)",
        "maghand/exports/bvh.py",
        'rows = "\\n".join(" ".join(f"{v:.6f}" for v in row) for row in values)',
        'rows = "\\n".join(" ".join(f"{v:.3f}" for v in row) for row in values)',
        ("tests/test_exports.py", "tests/test_edges_exports.py"),
    ),
    # issue 39, net trust and live checks: hashes and trust, metadata boundaries, derived parity, estimator input, generalist features, LSL, online calibration, plausibility, consistency, window, lag
    Mutant(
        "run hashes: a name with no listed hash passes verification",
        "maghand/net/run.py",
        "raise ModelError(f\"{run_dir / 'metadata.json'}: no hash listed for {name}\")",
        "continue",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "run hashes: a listed file that is absent passes verification",
        "maghand/net/run.py",
        'raise ModelError(f"{run_dir / rel}: listed in metadata.json but missing")',
        "continue",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "run hashes: only the first listed file under a folder checked",
        "maghand/net/run.py",
        "            for rel in wanted:",
        "            for rel in wanted[:1]:",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "run hashes: a hash compared on its first 16 digits only",
        "maghand/net/run.py",
        "if digest != listed[rel]:",
        "if digest[:16] != str(listed[rel])[:16]:",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "metadata: 4096 frames, the largest input_shape dimension, refused",
        "maghand/net/run.py",
        "0 < n <= 4096",
        "0 < n < 4096",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "metadata: a marker at exactly 1 kHz, the band's lower edge, refused",
        "maghand/net/run.py",
        "if not all(low <= f < high for f in freqs)",
        "if not all(low < f < high for f in freqs)",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "metadata: two markers at one frequency accepted",
        "maghand/net/run.py",
        " or len(set(freqs)) != len(freqs):",
        ":",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "metadata: a boolean accepted as an integer dimension",
        "maghand/net/run.py",
        "return isinstance(value, int) and not isinstance(value, bool)",
        "return isinstance(value, int)",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "finished: a run from before weights.h5 checked for weights.h5 alone",
        "maghand/net/run.py",
        "[WEIGHTS_FILE] if WEIGHTS_FILE in listed else sorted(listed) or [WEIGHTS_FILE]",
        "[WEIGHTS_FILE]",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "newest: the oldest finished run taken",
        "maghand/net/run.py",
        "return max(runs)[1] if runs else fallback",
        "return min(runs)[1] if runs else fallback",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "runtime auto: no portable file to serve",
        "maghand/net/run.py",
        'if runtime in (kind, "auto")]',
        "if runtime == kind]",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "weights: an array of another shape but the same size accepted",
        "maghand/net/weights.py",
        "if tuple(value.shape) != tuple(weight.shape):",
        "if np.size(value) != np.prod(weight.shape):",
        ("tests/test_weights.py", "tests/test_edges_weights.py"),
    ),
    Mutant(
        "derived parity: a NaN output passes",
        "maghand/net/derived.py",
        "if not np.max(np.abs(np.asarray(out[key], dtype=np.float64) - reference[key])) <= tol:",
        "if np.max(np.abs(np.asarray(out[key], dtype=np.float64) - reference[key])) > tol:",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py", "tests/test_runtimes.py"),
    ),
    Mutant(
        "derived parity: the mean difference instead of the largest",
        "maghand/net/derived.py",
        "if not np.max(np.abs(np.asarray(out[key], dtype=np.float64) - reference[key])) <= tol:",
        "if not np.mean(np.abs(np.asarray(out[key], dtype=np.float64) - reference[key])) <= tol:",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py", "tests/test_runtimes.py"),
    ),
    Mutant(
        "derived: every derivable file derived whatever was asked",
        "maghand/net/derived.py",
        "todo = opened.missing(names)",
        "todo = opened.missing()",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py", "tests/test_runtimes.py"),
    ),
    Mutant(
        "estimator: windows with some NaN accepted",
        "maghand/net/estimator.py",
        "if not np.all(np.isfinite(x)):",
        "if not np.any(np.isfinite(x)):",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "estimator: each batch's last window dropped",
        "maghand/net/estimator.py",
        "parts = [self._serve(x[i : i + batch_size]) for i in range(0, len(x), batch_size)]",
        "parts = [self._serve(x[i : i + batch_size - 1]) for i in range(0, len(x), batch_size)]",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "generalist log-RMS statistics without the square root",
        "maghand/net/generalist.py",
        "log_rms = np.log(np.sqrt(np.mean(current**2, axis=-1) + layer.floor_v**2))",
        "log_rms = np.log(np.mean(current**2, axis=-1) + layer.floor_v**2)",
        ("tests/test_generalist.py",),
    ),
    Mutant(
        "generalist paper input: standardized by the variance, not the standard deviation",
        "maghand/net/generalist.py",
        "np.maximum(current.std(axis=0), 1e-9)",
        "np.maximum(current.var(axis=0), 1e-9)",
        ("tests/test_generalist.py",),
    ),
    Mutant(
        "generalist input statistics from the oldest frame, not the current one",
        "maghand/net/generalist.py",
        "current = np.asarray(windows[:, -1], dtype=np.float64)",
        "current = np.asarray(windows[:, 0], dtype=np.float64)",
        ("tests/test_generalist.py",),
    ),
    Mutant(
        "generalist targets: decoded quaternion left in either hemisphere",
        "maghand/net/generalist.py",
        "quat = np.where(quat[:, 3:4] < 0, -quat, quat)",
        "quat = quat",
        ("tests/test_generalist.py",),
    ),
    Mutant(
        "generalist targets: finger angles encoded over half their range",
        "maghand/net/generalist.py",
        "fingers = 2 * (pose[:, FINGER_SLICE] - self.finger_low) / (self.finger_high - self.finger_low) - 1",
        "fingers = (pose[:, FINGER_SLICE] - self.finger_low) / (self.finger_high - self.finger_low) - 1",
        ("tests/test_generalist.py",),
    ),
    Mutant(
        "LSL rate: a frame's time given twice counted twice",
        "maghand/live/lsl.py",
        "times = np.unique(np.asarray(device_times_s, dtype=float))",
        "times = np.sort(np.asarray(device_times_s, dtype=float))",
        ("tests/test_edges_time.py", "tests/test_lsl.py"),
    ),
    Mutant(
        "LSL rate: a NaN device time not dropped",
        "maghand/live/lsl.py",
        "    times = times[np.isfinite(times)]\n",
        "",
        ("tests/test_edges_time.py", "tests/test_lsl.py"),
    ),
    Mutant(
        "LSL labels: one hand's channels prefixed with its side",
        "maghand/live/lsl.py",
        'prefix = f"{side}_" if len(sides) > 1 else ""',
        'prefix = f"{side}_" if len(sides) >= 1 else ""',
        ("tests/test_edges_time.py", "tests/test_lsl.py"),
    ),
    Mutant(
        "LSL sample: no residual sent as 0 instead of NaN",
        "maghand/live/lsl.py",
        'values.append(np.nan if record.get("residual") is None else float(record["residual"]))',
        'values.append(0.0 if record.get("residual") is None else float(record["residual"]))',
        ("tests/test_edges_time.py", "tests/test_lsl.py"),
    ),
    Mutant(
        "LSL outlet: opened only at close, not after RATE_FRAMES frames",
        "maghand/live/lsl.py",
        "if self.outlet is None and len(self.first_device_times) >= RATE_FRAMES:",
        "if self.outlet is None and len(self.first_device_times) > RATE_FRAMES:",
        ("tests/test_edges_time.py", "tests/test_lsl.py"),
    ),
    Mutant(
        "online calibration: a fit due exactly at the interval waits",
        "maghand/live/autocal.py",
        "device_time_s - self._last_submit >= self.interval_s",
        "device_time_s - self._last_submit > self.interval_s",
        ("tests/test_edges_autocal.py", "tests/test_autocal.py"),
    ),
    Mutant(
        "online calibration: the first fit needs one frame more than FIRST_FIT_FRAMES",
        "maghand/live/autocal.py",
        "if self._pending is None and due and len(self.volts) >= FIRST_FIT_FRAMES:",
        "if self._pending is None and due and len(self.volts) > FIRST_FIT_FRAMES:",
        ("tests/test_edges_autocal.py", "tests/test_autocal.py"),
    ),
    Mutant(
        "online calibration: kept frames alias the caller's buffer",
        "maghand/live/autocal.py",
        "self.volts.append(np.array(volts, dtype=float))",
        "self.volts.append(np.asarray(volts, dtype=float))",
        ("tests/test_edges_autocal.py", "tests/test_autocal.py"),
    ),
    Mutant(
        "online calibration: blend beyond 1 extrapolates",
        "maghand/live/autocal.py",
        "f = float(min(max(fraction, 0.0), 1.0))",
        "f = float(max(fraction, 0.0))",
        ("tests/test_edges_autocal.py", "tests/test_autocal.py"),
    ),
    Mutant(
        "online calibration: the quadrature background jumps to the target",
        "maghand/live/autocal.py",
        "background_quadrature_v=mix(current.background_quadrature_v, target.background_quadrature_v),",
        "background_quadrature_v=target.background_quadrature_v,",
        ("tests/test_edges_autocal.py", "tests/test_autocal.py"),
    ),
    Mutant(
        "plausibility: JSON values of a frame with a NaN not rounded",
        "maghand/live/plausibility.py",
        "return [float(v) if np.isfinite(v) else None for v in rounded]",
        "return [float(v) if np.isfinite(v) else None for v in values]",
        ("tests/test_plausibility.py",),
    ),
    Mutant(
        "field consistency: the frame scored by its median marker, not the mean",
        "maghand/live/consistency.py",
        "score = float(chi2.mean())",
        "score = float(np.median(chi2))",
        ("tests/test_consistency.py", "tests/test_edges_consistency.py"),
    ),
    Mutant(
        "live window: frames held over a gap not counted toward a full history",
        "maghand/live/window.py",
        "self.filled_since_reset += 1 + lost",
        "self.filled_since_reset += 1",
        ("tests/test_live_protocol.py",),
    ),
    Mutant(
        "fixed lag: lag 0 refused",
        "maghand/live/lag.py",
        "if lag < 0:",
        "if lag <= 0:",
        ("tests/test_live_lag.py",),
    ),
    Mutant(
        "derived.json whose files are not a map taken as a record",
        "maghand/net/run.py",
        'return record if isinstance(record, dict) and isinstance(record.get("files"), dict) else {}',
        "return record if isinstance(record, dict) else {}",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "derived.json that is not JSON an error instead of no record",
        "maghand/net/run.py",
        "    except (OSError, ValueError):\n        return {}",
        "    except OSError:\n        return {}",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "derived files: the record of files from other weights kept after a retrain",
        "maghand/net/run.py",
        'return dict(self.derived["files"]) if current else {}',
        'return dict(self.derived["files"])',
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "derived parity windows: not the same on every machine",
        "maghand/net/derived.py",
        "rng = np.random.default_rng(0)",
        "rng = np.random.default_rng()",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py", "tests/test_runtimes.py"),
    ),
    Mutant(
        "estimator: the model's outputs not checked against the contract",
        "maghand/net/estimator.py",
        "        self._check_outputs()\n",
        "",
        ("tests/test_edges_trust.py", "tests/test_model_trust.py"),
    ),
    Mutant(
        "generalist log-RMS spread without its floor",
        "maghand/net/generalist.py",
        "np.maximum(log_rms.std(axis=0), 1e-3)",
        "log_rms.std(axis=0)",
        ("tests/test_generalist.py",),
    ),
    Mutant(
        "generalist targets: the y range's low end from x",
        "maghand/net/generalist.py",
        "low = np.array([motion.x_range[0], motion.y_range[0], 0.0])",
        "low = np.array([motion.x_range[0], motion.x_range[0], 0.0])",
        ("tests/test_generalist.py",),
    ),
    Mutant(
        "LSL: an outlet opened at close for a session with no frame",
        "maghand/live/lsl.py",
        "if self.outlet is None and self.pending:",
        "if self.outlet is None:",
        ("tests/test_edges_time.py", "tests/test_lsl.py"),
    ),
    Mutant(
        "LSL rate: two frames give no rate",
        "maghand/live/lsl.py",
        "    if times.size < 2:",
        "    if times.size <= 2:",
        ("tests/test_edges_time.py", "tests/test_lsl.py"),
    ),
    Mutant(
        "online calibration: the fit at exit needs one frame more than FIRST_FIT_FRAMES",
        "maghand/live/autocal.py",
        "            if len(self.volts) >= FIRST_FIT_FRAMES:",
        "            if len(self.volts) > FIRST_FIT_FRAMES:",
        ("tests/test_edges_autocal.py", "tests/test_autocal.py"),
    ),
    Mutant(
        "live window: a frame with another marker count written into the old buffer",
        "maghand/live/window.py",
        "if self._buffer is None or self._buffer.shape[1:] != np.shape(voltages):",
        "if self._buffer is None:",
        ("tests/test_live_protocol.py",),
    ),
    Mutant(
        "generalist input layer: the per-frame log RMS without its square root",
        "maghand/net/layers.py",
        "rms = ops.sqrt(ops.mean(ops.square(x), axis=-1) + self.floor_v**2)",
        "rms = ops.mean(ops.square(x), axis=-1) + self.floor_v**2",
        ("tests/test_generalist.py",),
    ),
    # issue 39, the recorder and its files: kernel ages, clock envelope, client/server, importers, bounds
    Mutant(
        "the natnet socket wrapper adds a datagram's kernel age to its read time instead of subtracting it",
        "maghand/io/clock.py",
        "self.last_arrival = self._clock() - age",
        "self.last_arrival = self._clock() + age",
        ("tests/test_edges_time.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "the Leap source adds a datagram's kernel age to its read time instead of subtracting it",
        "maghand/record/leap.py",
        "arrival = self.clock() - age",
        "arrival = self.clock() + age",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "a recording's load bound counted in elements, not bytes",
        "maghand/io/recording.py",
        "declared = sum((ds.size or 0) * ds.dtype.itemsize for ds in datasets.values())",
        "declared = sum((ds.size or 0) for ds in datasets.values())",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "the partial-file finder picks the oldest temporary, not the newest",
        "maghand/io/outputs.py",
        "newest = max(path.parent.glob(",
        "newest = min(path.parent.glob(",
        ("tests/test_outputs.py",),
    ),
    Mutant(
        "the working-volume check exclusive (a palm at exactly 2 m refused)",
        "maghand/io/recording.py",
        "np.max(np.abs(poses[:, PALM_POSITION_SLICE])) > WORKING_VOLUME_M:",
        "np.max(np.abs(poses[:, PALM_POSITION_SLICE])) >= WORKING_VOLUME_M:",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "declared-versus-stored bound: the slack 64 kiB instead of 64 MiB (a well-compressed recording refused)",
        "maghand/io/recording.py",
        "MAX_DECLARED_PER_STORED * stored + (64 << 20)",
        "MAX_DECLARED_PER_STORED * stored + (64 << 10)",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "a model's marker frequencies compared to 0.1 %, not 1e-6",
        "maghand/io/recording.py",
        "np.allclose(freqs, model_freqs, rtol=1e-6)",
        "np.allclose(freqs, model_freqs, rtol=1e-3)",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "two hands of the same side not refused",
        "maghand/io/recording.py",
        "if hands.count(hand) > 1:",
        "if hands.count(hand) > 2:",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "history windows with zero padding also zero the first frame itself",
        "maghand/io/recording.py",
        "windows[index < 0] = 0",
        "windows[index <= 0] = 0",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "a coil pitch of 0 m accepted",
        "maghand/io/recording.py",
        "not 0 < value < 10):",
        "not 0 <= value < 10):",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "a streaming session that wrote nothing is removed even when asked to keep it",
        "maghand/io/streaming.py",
        "if keep or self.frames_written:",
        "if keep and self.frames_written:",
        ("tests/test_recording_faults.py", "tests/test_edges_time.py"),
    ),
    Mutant(
        "the atomic writer's size check refuses a file of exactly the minimum",
        "maghand/io/outputs.py",
        "if size < minimum:",
        "if size <= minimum:",
        ("tests/test_outputs.py",),
    ),
    Mutant(
        "a command's outputs not checked against each other",
        "maghand/io/outputs.py",
        "check_output(path, inputs, overwrite, option, list(given.items())[:k])",
        "check_output(path, inputs, overwrite, option)",
        ("tests/test_outputs.py",),
    ),
    Mutant(
        "clock envelope: a negative drift beyond the bound held at +max_drift",
        "maghand/io/clock.py",
        "slope = max_slope if line[2] > 0 else -max_slope",
        "slope = max_slope",
        ("tests/test_edges_time.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "clock envelope: the held line rests on the point lowest at the opposite slope",
        "maghand/io/clock.py",
        "lowest = min(points, key=lambda p: p[1] - slope * p[0])",
        "lowest = min(points, key=lambda p: p[1] + slope * p[0])",
        ("tests/test_edges_time.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "wire: a message of exactly the limit refused",
        "maghand/record/wire.py",
        "if length > limit:",
        "if length >= limit:",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py", "tests/test_record_server.py"),
    ),
    Mutant(
        "server outbox holds one message more than its bound",
        "maghand/record/server.py",
        "if len(self._queue) >= self._max:",
        "if len(self._queue) > self._max:",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py", "tests/test_record_server.py"),
    ),
    Mutant(
        "a token file's trailing newline kept in the token",
        "maghand/record/server.py",
        "token = open(token_file).read().strip()",
        "token = open(token_file).read()",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py", "tests/test_record_server.py"),
    ),
    Mutant(
        "client: frame-number gaps counted without the wrap-around",
        "maghand/record/client.py",
        "self.lost += (number - self.last - 1) % self.modulo",
        "self.lost += number - self.last - 1",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "client: the Leap horizon shifted by minus the server offset",
        "maghand/record/client.py",
        "horizon = min(self.optitrack.latest(), self.leap.latest() + self.offset.offset_s)",
        "horizon = min(self.optitrack.latest(), self.leap.latest() - self.offset.offset_s)",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "client: trimming drops the bracketing sample before the kept time",
        "maghand/record/client.py",
        "k = max(int(np.searchsorted(self._times, t)) - 1, 0)",
        "k = max(int(np.searchsorted(self._times, t)), 0)",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "client: Leap samples put on the server clock with the offset's sign flipped",
        "maghand/record/client.py",
        "self.leap.snapshot(self.offset.offset_s),",
        "self.leap.snapshot(-self.offset.offset_s),",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "client: a frame goes stale --stale after now instead of before",
        "maghand/record/client.py",
        "frames[k][0] < now - self.settings.stale",
        "frames[k][0] < now + self.settings.stale",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "alignment: the fingers aligned with the palm's gap limit",
        "maghand/record/align.py",
        "leap = align(frame_times, *fingers, FINGER_COLUMNS, finger_gap_s)",
        "leap = align(frame_times, *fingers, FINGER_COLUMNS, palm_gap_s)",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "alignment: a repeated sample time refused as unsorted",
        "maghand/record/align.py",
        "if np.any(np.diff(sample_times) < 0):",
        "if np.any(np.diff(sample_times) <= 0):",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "Motive CSV in centimetres read as decimetres",
        "maghand/record/importers.py",
        '"Centimeters": 1e-2',
        '"Centimeters": 1e-1',
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "import: a repeated IM3D frame kept",
        "maghand/record/importers.py",
        "keep = np.concatenate([[True], np.diff(frame_t) > 0])",
        "keep = np.concatenate([[True], np.diff(frame_t) >= 0])",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "import: a Leap CSV's tracked column ignored",
        "maghand/record/importers.py",
        'tracked &= table["tracked"].astype(bool).to_numpy()',
        'tracked |= table["tracked"].astype(bool).to_numpy()',
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "Motive frame: the array origin added instead of subtracted",
        "maghand/record/optitrack.py",
        "pos = (np.atleast_2d(position_m) - np.asarray(self.origin_m)) @ a.T",
        "pos = (np.atleast_2d(position_m) + np.asarray(self.origin_m)) @ a.T",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "NatNet: a frame's arrival from the socket that read first, not last",
        "maghand/record/optitrack.py",
        "latest = max(self._stamped, key=lambda sock: sock.read_count)",
        "latest = min(self._stamped, key=lambda sock: sock.read_count)",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "Leap: a frame of the other hand taken as this hand's",
        "maghand/record/leap.py",
        'mine = [h for h in msg["hands"] if h.get("type") == hand.side]',
        'mine = list(msg["hands"])',
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "Leap JSON log: its microsecond time stamps read as milliseconds",
        "maghand/record/leap.py",
        't = float(msg["timestamp"]) * 1e-6',
        't = float(msg["timestamp"]) * 1e-3',
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "client: a stream's largest clock uncertainty replaced by its last",
        "maghand/record/client.py",
        'entry["max"], entry["last"] = max(entry["max"], float(value)), float(value)',
        'entry["max"], entry["last"] = float(value), float(value)',
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "client: session times are the server's clock, not seconds from the first frame",
        "maghand/record/client.py",
        "time=self.session_times(t - self.first_time),",
        "time=self.session_times(t),",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "client: every written frame counted as valid",
        "maghand/record/client.py",
        "self.valid_written += int(valid.sum())",
        "self.valid_written += len(valid)",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "--leap emulated:65535 refused",
        "maghand/record/leap.py",
        "int(port) > 65535",
        "int(port) >= 65535",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "NatNet request: a datagram longer than its stated size accepted",
        "maghand/record/optitrack.py",
        "return message_id if size == len(data) - _MESSAGE.size else None",
        "return message_id if size <= len(data) - _MESSAGE.size else None",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "Motive CSV with no rigid body: an IndexError instead of the message",
        "maghand/record/importers.py",
        "if len(bodies) != 1:",
        "if len(bodies) > 1:",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "a closed streaming file with fields of different lengths refused (the frame-by-frame test and-ed with SWMR)",
        "maghand/io/recording.py",
        "incremental = f.swmr_mode or all(",
        "incremental = f.swmr_mode and all(",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "a subset keeps every frame of the exact pose",
        "maghand/io/recording.py",
        "None if self.pose_true is None else self.pose_true[frames],",
        "self.pose_true,",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "kernel time stamp of exactly 16 bytes ignored",
        "maghand/io/clock.py",
        "len(payload) >= 16",
        "len(payload) > 16",
        ("tests/test_edges_time.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "safe reader: mappings not counted towards the depth",
        "maghand/io/safe.py",
        "children = item.values() if isinstance(item, dict) else item",
        "children = item if isinstance(item, list) else []",
        ("tests/test_io_safe.py", "tests/test_edges_io.py"),
    ),
    Mutant(
        "safe reader: a quoted value of exactly the limit cut",
        "maghand/io/safe.py",
        'return text if len(text) <= limit else text[: limit - 3] + "..."',
        'return text if len(text) < limit else text[: limit - 3] + "..."',
        ("tests/test_io_safe.py", "tests/test_edges_io.py"),
    ),
    Mutant(
        "the record client's default --stale 2.5 s in the library (the command's 0.25 s)",
        "maghand/record/client.py",
        "    stale: float = 0.25\n",
        "    stale: float = 2.5\n",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "the record server's default backlog 6 s in the library (the command's 60 s)",
        "maghand/record/server.py",
        "    backlog: float = 60.0\n",
        "    backlog: float = 6.0\n",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py", "tests/test_record_server.py"),
    ),
    Mutant(
        "HDF5: soft links followed (taken as inside the file)",
        "maghand/io/hdf5.py",
        "    if isinstance(link, h5py.HardLink):\n",
        "    if isinstance(link, (h5py.HardLink, h5py.SoftLink)):\n",
        ("tests/test_edges_recording.py", "tests/test_edges_weights.py", "tests/test_weights.py"),
    ),
    Mutant(
        "recording attributes: numpy scalars left as numpy scalars",
        "maghand/io/recording.py",
        "            value = value.item()\n",
        "            value = value\n",
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "a recording without a hand attribute not refused as such",
        "maghand/io/recording.py",
        'REQUIRED_ATTRS = ("format_version", "marker_frequencies_hz", "coil_pitch_m", "coil_radius_m", "source", "hand")',
        'REQUIRED_ATTRS = ("format_version", "marker_frequencies_hz", "coil_pitch_m", "coil_radius_m", "source")',
        ("tests/test_edges_recording.py", "tests/test_recording_faults.py"),
    ),
    Mutant(
        "streaming writer flushes until its interval has passed, then never",
        "maghand/io/streaming.py",
        "if time.monotonic() - self._last_flush >= self.flush_interval_s:",
        "if time.monotonic() - self._last_flush <= self.flush_interval_s:",
        ("tests/test_recording_faults.py", "tests/test_edges_time.py"),
    ),
    Mutant(
        "server: pongs stamped with the raw monotonic clock, not the server's clock",
        "maghand/record/server.py",
        '"ts": self.clock.now()})',
        '"ts": time.monotonic()})',
        ("tests/test_edges_record.py", "tests/test_record_server.py"),
    ),
    Mutant(
        "client: a pong's t0 and server time swapped",
        "maghand/record/client.py",
        'self.offset.add(float(message["t0"]), float(message["ts"]), self.clock.now())',
        'self.offset.add(float(message["ts"]), float(message["t0"]), self.clock.now())',
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "IM3D: device microseconds read as milliseconds",
        "maghand/record/im3d.py",
        "IM3DSample(frame.device_time_us * 1e-6,",
        "IM3DSample(frame.device_time_us * 1e-3,",
        ("tests/test_edges_record.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "outputs: a failed write loses its errno",
        "maghand/io/outputs.py",
        'raise OutputWriteError(f"{path}: not written: {err.strerror or err}", err.errno) from err',
        'raise OutputWriteError(f"{path}: not written: {err.strerror or err}") from err',
        ("tests/test_outputs.py",),
    ),
    Mutant(
        "clock uncertainty: the envelope without its support compared with itself",
        "maghand/io/clock.py",
        "others = [p for p in points if p not in support]",
        "others = points",
        ("tests/test_edges_time.py", "tests/test_recorder_parts.py"),
    ),
    Mutant(
        "round-trip offset keeps every exchange, not the last keep",
        "maghand/io/clock.py",
        "deque(maxlen=keep)",
        "deque()",
        ("tests/test_edges_time.py", "tests/test_recorder_parts.py"),
    ),
    # issue 39, the classical estimator, calibration and forward model: options, refusals' both sides, units
    Mutant(
        "free gains: the coil gains' precision against sigma, not sigma^2 (the gains left unlearnt)",
        "maghand/classical/refined.py",
        "determined = power / (power + 100 * self.sigma**2)",
        "determined = power / (power + 100 * self.sigma)",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "free gains: the coil gains' gauge (geometric mean 1) not held",
        "maghand/classical/refined.py",
        "self.coil_gains = np.exp(log_gains - log_gains.mean())",
        "self.coil_gains = np.exp(log_gains)",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "free gains: the coil gains learned from the unit-gain model, the marker gains left out",
        "maghand/classical/refined.py",
        "self._learn_coil_gains(gains[:, None] * unit, measured)",
        "self._learn_coil_gains(unit, measured)",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "free gains: the reported marker gains' prior weight sigma / gain_prior, not squared",
        "maghand/classical/refined.py",
        "w = (self.sigma / self.gain_prior) ** 2\n        return np.clip(",
        "w = self.sigma / self.gain_prior\n        return np.clip(",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "free gains: the residual's degrees of freedom without the 7 marker gains",
        "maghand/classical/refined.py",
        "self.dof = model.n_markers * model.n_coils - N_PARAMS - (model.n_markers if free_gains else 0)",
        "self.dof = model.n_markers * model.n_coils - N_PARAMS",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "free gains: the coil gains forgotten at a reset (a new session)",
        "maghand/classical/refined.py",
        "        self._history: list[np.ndarray] = []\n",
        "        self._history: list[np.ndarray] = []\n        self.coil_gains = np.ones(self.model.n_coils)\n",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "hand side known, size unknown: both sides tried",
        "maghand/classical/refined.py",
        'sides = (side,) if side in ("right", "left") else ("right", "left")',
        'sides = ("right", "left")',
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "trimmed mean: the kept count floored instead of rounded",
        "maghand/classical/refined.py",
        "max(1, int(round(keep * len(values))))",
        "max(1, int(keep * len(values)))",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "min_noise_scale 1 (a fixed process noise) refused",
        "maghand/classical/refined.py",
        "if not 0 < min_noise_scale <= 1:",
        "if not 0 < min_noise_scale < 1:",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "lm: the gain prior's curvature over gain_prior, not its square",
        "maghand/classical/lm.py",
        "hessian[columns[a], columns[b]] += d_gain[a] * d_gain[b] / (gain_prior * gain_prior)",
        "hessian[columns[a], columns[b]] += d_gain[a] * d_gain[b] / gain_prior",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "lm: the finger prior's curvature 1 / sigma, not 1 / sigma^2",
        "maghand/classical/lm.py",
        "hessian[6 + k, 6 + k] += 1.0 / (prior_deg * prior_deg)",
        "hessian[6 + k, 6 + k] += 1.0 / prior_deg",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "lm: the gain prior's weight w = sigma / gain_prior, not squared",
        "maghand/classical/lm.py",
        "w = (sigma / gain_prior) ** 2\n    chi2 = 0.0",
        "w = sigma / gain_prior\n    chi2 = 0.0",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "lm: a parameter at its lower bound held when its descent points inward",
        "maghand/classical/lm.py",
        "out[q] = (value <= lower[q] + 1e-9 and gradient[q] > 0)",
        "out[q] = (value <= lower[q] + 1e-9 and gradient[q] < 0)",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "lm: the step not capped on the finger angles",
        "maghand/classical/lm.py",
        "scale = min(1.0, max_step_m / max(palm, 1e-12), max_step_deg / max(largest, 1e-12))",
        "scale = min(1.0, max_step_m / max(palm, 1e-12))",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "selfcal: the palm's spans between the extremes, not the 5th-95th percentiles",
        "maghand/classical/selfcal.py",
        "np.percentile(poses[:, PALM_POSITION_SLICE], [5, 95], axis=0)",
        "np.percentile(poses[:, PALM_POSITION_SLICE], [0, 100], axis=0)",
        (
            "tests/test_selfcal.py",
            "tests/test_edges_selfcal.py",
        ),
    ),
    Mutant(
        "selfcal: the height bound inclusive of a refusal at the bound",
        "maghand/classical/selfcal.py",
        "if span[2] < MIN_HEIGHT_SPREAD_M:",
        "if span[2] <= MIN_HEIGHT_SPREAD_M:",
        (
            "tests/test_selfcal.py",
            "tests/test_edges_selfcal.py",
        ),
    ),
    Mutant(
        "selfcal: an outlier is above OUTLIER_FACTOR x median OR the floor (min, not max)",
        "maghand/classical/selfcal.py",
        "chi2 <= max(OUTLIER_FACTOR * np.median(chi2), OUTLIER_FLOOR)",
        "chi2 <= min(OUTLIER_FACTOR * np.median(chi2), OUTLIER_FLOOR)",
        (
            "tests/test_selfcal.py",
            "tests/test_edges_selfcal.py",
        ),
    ),
    Mutant(
        "selfcal: the frames picked from the start, not spread to the recording's end",
        "maghand/classical/selfcal.py",
        "np.round(np.linspace(0, index.size - 1, count))",
        "np.round(np.linspace(0, count - 1, count))",
        (
            "tests/test_selfcal.py",
            "tests/test_edges_selfcal.py",
        ),
    ),
    Mutant(
        "selfcal: the uncertainties scaled by the reduced chi-square also where it is below 1",
        "maghand/classical/selfcal.py",
        "covariance = np.linalg.inv(reduced) * max(chi2, 1.0)",
        "covariance = np.linalg.inv(reduced) * chi2",
        (
            "tests/test_selfcal.py",
            "tests/test_edges_selfcal.py",
        ),
    ),
    Mutant(
        "drift: fitted from two frames (a ramp through two points, no scatter)",
        "maghand/classical/calibrate.py",
        "if kept.sum() < 3 or spread <= 0.0:",
        "if kept.sum() < 2 or spread <= 0.0:",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "drift: the shift's standard error without the shrinkage",
        "maghand/classical/calibrate.py",
        "np.abs(lever) * np.sqrt(keep * rate_var)",
        "np.abs(lever) * np.sqrt(rate_var)",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "calibration: a slope's standard error over n - 1 degrees of freedom",
        "maghand/classical/calibrate.py",
        "reverse_se = np.sqrt(np.sum(residual**2, axis=0) / (n - 2) / syy)",
        "reverse_se = np.sqrt(np.sum(residual**2, axis=0) / (n - 1) / syy)",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "calibration: half the channels changing refused (the signal check inclusive)",
        "maghand/classical/calibrate.py",
        "if changing.mean() < 0.5:",
        "if changing.mean() <= 0.5:",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "device: a quadrature background as large as the signal passes the plausibility check",
        "maghand/forward/device.py",
        "largest = float(max(np.abs(self.background_v).max(), np.abs(self.background_quadrature_v).max()))",
        "largest = float(np.abs(self.background_v).max())",
        (
            "tests/test_device.py",
            "tests/test_edges_device.py",
        ),
    ),
    Mutant(
        "device: a gain exactly at the range's edge refused",
        "maghand/forward/device.py",
        "outside = np.nonzero((values[key] < low) | (values[key] > high))[0]",
        "outside = np.nonzero((values[key] <= low) | (values[key] >= high))[0]",
        (
            "tests/test_device.py",
            "tests/test_edges_device.py",
        ),
    ),
    Mutant(
        "device: the reading rotated by +phase instead of -phase",
        "maghand/forward/device.py",
        "return np.real(signal * np.exp(-1j * self.phase_error_rad))",
        "return np.real(signal * np.exp(1j * self.phase_error_rad))",
        (
            "tests/test_device.py",
            "tests/test_edges_device.py",
        ),
    ),
    Mutant(
        "device: one hand's profile keeps every marker's quadrature background",
        "maghand/forward/device.py",
        "background_quadrature_v=np.asarray(self.background_quadrature_v)[markers],",
        "background_quadrature_v=np.asarray(self.background_quadrature_v),",
        (
            "tests/test_device.py",
            "tests/test_edges_device.py",
        ),
    ),
    Mutant(
        "device: a unit with only a phase error reads as ideal",
        "maghand/forward/device.py",
        "                or self.feedthrough\n                or self.phase_error_rad\n",
        "                or self.feedthrough\n",
        (
            "tests/test_device.py",
            "tests/test_edges_device.py",
        ),
    ),
    Mutant(
        "device: a spread at its configured limit refused",
        "maghand/forward/device.py",
        "not 0 <= value <= SPREAD_LIMITS[key]",
        "not 0 <= value < SPREAD_LIMITS[key]",
        (
            "tests/test_device.py",
            "tests/test_edges_device.py",
        ),
    ),
    Mutant(
        "hand: the 'along' fingertip marker's axis along the nail normal",
        "maghand/forward/hand.py",
        "sites.append(MarkerSite(finger, 2, (0.0, 0.5 * length, 0.008), (0.0, 1.0, 0.0)))",
        "sites.append(MarkerSite(finger, 2, (0.0, 0.5 * length, 0.008), (0.0, 0.0, 1.0)))",
        (
            "tests/test_hand.py",
            "tests/test_edges_forward.py",
        ),
    ),
    Mutant(
        "hand: the joint limits' clip with its bounds swapped for the upper",
        "maghand/forward/hand.py",
        "np.clip(finger_angles_deg, self.joint_limits_deg[:, 0], self.joint_limits_deg[:, 1])",
        "np.clip(finger_angles_deg, self.joint_limits_deg[:, 0], self.joint_limits_deg[:, 0])",
        (
            "tests/test_hand.py",
            "tests/test_edges_forward.py",
        ),
    ),
    Mutant(
        "hand: a scaled hand's joint centres not scaled",
        "maghand/forward/hand.py",
        "finger_bases=base.finger_bases * scale,",
        "finger_bases=base.finger_bases,",
        (
            "tests/test_hand.py",
            "tests/test_edges_forward.py",
        ),
    ),
    Mutant(
        "model: the noise sigma from the SNR as a power ratio (dB / 10)",
        "maghand/forward/model.py",
        "return reference_peak_v(tracker) / 10 ** (snr_db / 20)",
        "return reference_peak_v(tracker) / 10 ** (snr_db / 10)",
        (
            "tests/test_forward.py",
            "tests/test_edges_forward.py",
            "tests/test_coupling_model.py",
        ),
    ),
    Mutant(
        "model: a model told another unit keeps the old unit's compiled gains",
        "maghand/forward/model.py",
        'for name in ("hand_arrays", "loop_arrays"):',
        'for name in ("hand_arrays", "loop_arrays", "gain_arrays"):',
        (
            "tests/test_forward.py",
            "tests/test_edges_forward.py",
            "tests/test_coupling_model.py",
        ),
    ),
    Mutant(
        "model: a noise sigma of zero accepted",
        "maghand/forward/model.py",
        "if not (np.isfinite(noise_v) and noise_v > 0):",
        "if not (np.isfinite(noise_v) and noise_v >= 0):",
        (
            "tests/test_forward.py",
            "tests/test_edges_forward.py",
            "tests/test_coupling_model.py",
        ),
    ),
    Mutant(
        "lost track: settled on the settle_every-th lost frame, not the first",
        "maghand/classical/refined.py",
        "return lost and (self._lost_streak - 1) % self.settle_every == 0",
        "return lost and self._lost_streak % self.settle_every == 0",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "lost track: with the device clock gone back, never settled again",
        "maghand/classical/refined.py",
        "not 0 <= time_s - self._last_settle < SETTLE_INTERVAL_S",
        "time_s - self._last_settle >= SETTLE_INTERVAL_S",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "hand size: three points curving down give the worst size",
        "maghand/classical/refined.py",
        "return float(x[int(np.argmin(y))])",
        "return float(x[int(np.argmax(y))])",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "hand selection: the hypotheses built with the default fingertip mounting",
        "maghand/classical/refined.py",
        "hand = HandModel(side, fingertip_mounting=self.base.hand.fingertip_mounting).scaled(scale)",
        "hand = HandModel(side).scaled(scale)",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "free gains: the default marker gain prior 30 %, not the documented 10 %",
        "maghand/classical/refined.py",
        "gain_prior: float = 0.1,",
        "gain_prior: float = 0.3,",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "hand selection: a known size ignored while the side is chosen",
        "maghand/classical/refined.py",
        "self._estimate = 1.0 if self.fixed_scale is None else self.fixed_scale",
        "self._estimate = 1.0",
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    Mutant(
        "selfcal: a channel counted excited by a frame left out",
        "maghand/classical/selfcal.py",
        "excited = np.max(np.abs(signal[kept]), axis=0) > EXCITED_SIGMAS",
        "excited = np.max(np.abs(signal), axis=0) > EXCITED_SIGMAS",
        (
            "tests/test_selfcal.py",
            "tests/test_edges_selfcal.py",
        ),
    ),
    Mutant(
        "selfcal: the drift over the recording counted over the frames fitted, not the frames spanned",
        "maghand/classical/selfcal.py",
        "over_recording = drift.rate_v_per_frame * (chosen[-1] - chosen[0]) / problem.sigma",
        "over_recording = drift.rate_v_per_frame * len(chosen) / problem.sigma",
        (
            "tests/test_selfcal.py",
            "tests/test_edges_selfcal.py",
        ),
    ),
    Mutant(
        "device: a drawn unit's quadrature background from the in-phase spread",
        "maghand/forward/device.py",
        "background_quadrature_v=spread.background_quadrature_v * rng.standard_normal((n_markers, n_coils)),",
        "background_quadrature_v=spread.background_v * rng.standard_normal((n_markers, n_coils)),",
        (
            "tests/test_device.py",
            "tests/test_edges_device.py",
        ),
    ),
    Mutant(
        "device: an object's signal without the unit's marker gains",
        "maghand/forward/device.py",
        "signal = signal + extra * self.marker_gains[:, None] * self.coil_gains",
        "signal = signal + extra * self.coil_gains",
        (
            "tests/test_device.py",
            "tests/test_edges_device.py",
        ),
    ),
    Mutant(
        "offline session: network_start marks the frames the track's own fit won",
        "maghand/classical/refined.py",
        '"network_start": np.array([f.start == "network" for f in frames], dtype=bool),',
        '"network_start": np.array([f.start == "previous" for f in frames], dtype=bool),',
        (
            "tests/test_refined.py",
            "tests/test_filter.py",
        ),
    ),
    # issue 39, the live adapter's pure parts, the estimator's options and the loop physics (helper liveparts)
    Mutant(
        "estimator: --free-gains not passed to the refined fit",
        "maghand/live/estimate.py",
        "        free_gains=settings.free_gains,\n        frame_calls=settings.frame_calls,",
        "        free_gains=False,\n        frame_calls=settings.frame_calls,",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "estimator: --hand-scale ignored (the size always chosen)",
        "maghand/live/estimate.py",
        "        settings.hand_scale,\n",
        "        None,\n",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "estimator: the refined fit's forward model without the unit's noise",
        "maghand/live/estimate.py",
        'forward_for(meta, "right", settings.noise_v),',
        'forward_for(meta, "right"),',
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "estimator: the side given ignored by the refined fit (both tried)",
        "maghand/live/estimate.py",
        '        hand if hand in ("right", "left") else None,',
        "        None,",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "estimator: the field check's threshold the uncalibrated default whatever was given",
        "maghand/live/estimate.py",
        "        threshold=settings.threshold(),\n    )",
        "        threshold=None,\n    )",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "estimator: a residual at the threshold reads field distortion",
        "maghand/live/estimate.py",
        "if residual is not None and residual > hand.threshold:",
        "if residual is not None and residual >= hand.threshold:",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "estimator: the refined fit reads the frame corrected, not with the background removed",
        "maghand/live/estimate.py",
        "fit_input = volts if self.device is None else self.device.without_background(volts)",
        "fit_input = volts if self.device is None else self.device.correct(volts)",
        ("tests/test_edges_live.py", "tests/test_adapter.py", "tests/test_device_fit.py"),
    ),
    Mutant(
        "estimator: two runs of different coil radii taken as one device",
        "maghand/live/estimate.py",
        'layouts = {(r.metadata["coil_layout"].get("pitch_m"), r.metadata["coil_layout"].get("radius_m")) for r in runtimes}',
        'layouts = {r.metadata["coil_layout"].get("pitch_m") for r in runtimes}',
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "estimator: the runtime option not passed on",
        "maghand/live/estimate.py",
        "open_runtime(run_dir, settings.runtime, settings.trust_model, threads=LIVE_RUNTIME_THREADS)",
        'open_runtime(run_dir, "auto", settings.trust_model, threads=LIVE_RUNTIME_THREADS)',
        ("tests/test_edges_live.py", "tests/test_adapter.py", "tests/test_runtimes.py"),
    ),
    Mutant(
        "estimator: a gap the window bridged not flagged when it is the longest bridged",
        "maghand/live/estimate.py",
        "if 0 < gap <= hand.window.max_fill:",
        "if 0 < gap < hand.window.max_fill:",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "settings: a FieldCheck's threshold dropped",
        "maghand/live/settings.py",
        "options.update(noise_v=check.noise_v, residual_threshold=check.threshold)",
        "options.update(noise_v=check.noise_v)",
        ("tests/test_edges_live.py", "tests/test_api.py"),
    ),
    Mutant(
        "settings: the calibrated and uncalibrated thresholds swapped",
        "maghand/live/settings.py",
        "return DISTORTION_THRESHOLD if calibrated else UNCALIBRATED_THRESHOLD",
        "return UNCALIBRATED_THRESHOLD if calibrated else DISTORTION_THRESHOLD",
        ("tests/test_edges_live.py", "tests/test_api.py"),
    ),
    Mutant(
        "settings: --hand with one --model ignored",
        "maghand/live/settings.py",
        'runs = {self.hand if self.hand in ("right", "left") else "auto": self.model} if self.model else {}',
        'runs = {"auto": self.model} if self.model else {}',
        ("tests/test_edges_live.py", "tests/test_api.py"),
    ),
    Mutant(
        "settings: a recording not counted as an output shaped by the hands",
        "maghand/live/settings.py",
        "return bool(self.lsl or self.web is not None or self.record or self.calibrate_out or self.view)",
        "return bool(self.lsl or self.web is not None or self.calibrate_out or self.view)",
        ("tests/test_edges_live.py", "tests/test_api.py"),
    ),
    Mutant(
        "window: the longest gap it bridges restarts it",
        "maghand/live/window.py",
        "if self._last_seq is None or lost > self.max_fill:",
        "if self._last_seq is None or lost >= self.max_fill:",
        ("tests/test_live_protocol.py", "tests/test_edges_live.py"),
    ),
    Mutant(
        "window: a gap held with the new frame instead of the last received one",
        "maghand/live/window.py",
        "buf[keep : n - 1] = buf[keep - 1]  # hold the last received frame over the gap",
        "buf[keep : n - 1] = voltages  # hold the last received frame over the gap",
        ("tests/test_live_protocol.py", "tests/test_edges_live.py"),
    ),
    Mutant(
        "window: a bridged gap's held frames not counted towards a full history",
        "maghand/live/window.py",
        "self.filled_since_reset += 1 + lost",
        "self.filled_since_reset += 1",
        ("tests/test_live_protocol.py", "tests/test_edges_live.py"),
    ),
    Mutant(
        "markers: no hint for one hand's frames on two runs",
        "maghand/live/markers.py",
        "if len(self.runs) == 2 and 2 * n_markers == self.n_markers:",
        "if len(self.runs) == 2 and n_markers == 2 * self.n_markers:",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "markers: a one-side run split into two hands",
        "maghand/live/markers.py",
        'if run is None or only.hand != "both":',
        "if run is None:",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "outputs: a recording's hand from its last hand",
        "maghand/live/outputs.py",
        '"hand": sides[0],',
        '"hand": sides[-1],',
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "outputs: the recorded device time in ms",
        "maghand/live/outputs.py",
        "device_time_s=device_time_us * 1e-6,",
        "device_time_s=device_time_us * 1e-3,",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "outputs: the view called for the lagged tail",
        "maghand/live/outputs.py",
        "if self.on_pose is not None and volts is not None:",
        "if self.on_pose is not None:",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "session: one pose more than --max-poses",
        "maghand/live/session.py",
        "self.live.counters.poses_out >= settings.max_poses)",
        "self.live.counters.poses_out > settings.max_poses)",
        ("tests/test_edges_live.py", "tests/test_api.py"),
    ),
    Mutant(
        "api: Tracker's hand option ignored",
        "maghand/live/api.py",
        'side = hand if hand in ("right", "left") else "auto"',
        'side = "auto"',
        ("tests/test_api.py", "tests/test_edges_live.py"),
    ),
    Mutant(
        "api: Tracker's frame time in ms",
        "maghand/live/api.py",
        "int(round(device_s * 1e6))",
        "int(round(device_s * 1e3))",
        ("tests/test_api.py", "tests/test_edges_live.py"),
    ),
    Mutant(
        "labels: a window needs one frame more than its history",
        "maghand/live/labels.py",
        "kept = np.flatnonzero(good & (run_length >= history))",
        "kept = np.flatnonzero(good & (run_length > history))",
        ("tests/test_edges_live.py",),
    ),
    Mutant(
        "labels: the residual quantile lowers the limit",
        "maghand/live/labels.py",
        "limit = max(limit, float(np.quantile(finite, residual_quantile)))",
        "limit = min(limit, float(np.quantile(finite, residual_quantile)))",
        ("tests/test_edges_live.py",),
    ),
    Mutant(
        "physics: fields() takes the first excitation loop only",
        "maghand/forward/physics.py",
        "return b[:, :n_ex].sum(axis=1), b[:, n_ex:]",
        "return b[:, 0], b[:, n_ex:]",
        ("tests/test_physics.py", "tests/test_forward.py"),
    ),
    Mutant(
        "physics: an excitation loop's height added, not subtracted",
        "maghand/forward/physics.py",
        "total += circle_b(flat - (0.0, 0.0, height), radius, current, kernel)",
        "total += circle_b(flat + (0.0, 0.0, height), radius, current, kernel)",
        ("tests/test_physics.py", "tests/test_forward.py"),
    ),
    Mutant(
        "physics: feed-through rings at their inner edge, not their midpoint",
        "maghand/forward/physics.py",
        "r = (np.arange(n_rings) + 0.5) * radius / n_rings",
        "r = np.arange(n_rings) * radius / n_rings",
        ("tests/test_physics.py", "tests/test_forward.py"),
    ),
    Mutant(
        "physics: feed-through without the ring's radius in its area",
        "maghand/forward/physics.py",
        "area = np.broadcast_to((r * (radius / n_rings) * (2 * np.pi / n_sectors))[:, None], disc.shape[:2])",
        "area = np.broadcast_to(((radius / n_rings) * (2 * np.pi / n_sectors)) * np.ones_like(r)[:, None], disc.shape[:2])",
        ("tests/test_physics.py", "tests/test_forward.py"),
    ),
    Mutant(
        "estimator: --min-signal-v ignored (every frame has a signal)",
        "maghand/live/estimate.py",
        "self.min_signal_v = self.settings.min_signal_v",
        "self.min_signal_v = 0.0",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "outputs: a NaN written into a pose line",
        "maghand/live/outputs.py",
        'line = json.dumps(record, separators=(",", ":"), allow_nan=False)',
        'line = json.dumps(record, separators=(",", ":"))',
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "api: estimate() ignores the recording's hand",
        "maghand/live/api.py",
        'return Tracker(model, estimator, hand or rec.attrs.get("hand"), **options).estimate(rec, lag)',
        "return Tracker(model, estimator, hand, **options).estimate(rec, lag)",
        ("tests/test_api.py", "tests/test_edges_live.py"),
    ),
    Mutant(
        "loop field: the on-axis expansion used out to 1 % of the radius",
        "maghand/forward/kernels.py",
        "if rho < 1e-4 * a:  # on the axis",
        "if rho < 1e-2 * a:  # on the axis",
        ("tests/test_forward.py", "tests/test_coupling_model.py"),
    ),
    Mutant(
        "source: a device that vanished after opening not waited for without --wait",
        "maghand/live/source.py",
        "        self.link.wait = True  # once it has been open",
        "        pass  # once it has been open",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    Mutant(
        "source: a reconnect not counted",
        "maghand/live/source.py",
        "                self.counters.reconnects += 1\n",
        "\n",
        ("tests/test_edges_live.py", "tests/test_adapter.py"),
    ),
    # issue 37/39, the markers' quality factor and the hand's size fitted with the unit, the options that hold them
    Mutant(
        "selfcal: 1 / Q's lower bound dropped (a negative 1 / Q taken)",
        "maghand/classical/selfcal.py",
        "unit[i] = float(np.clip(unit[i], 0.0, 1.0 / QUALITY_LOW))",
        "unit[i] = float(min(unit[i], 1.0 / QUALITY_LOW))",
        ("tests/test_selfcal.py", "tests/test_edges_selfcal.py"),
    ),
    Mutant(
        "selfcal: a quality factor told without its mutual coupling",
        "maghand/classical/selfcal.py",
        "replace(model.device, quality_factor=float(quality_factor), mutual_coupling=quality_factor > 0)",
        "replace(model.device, quality_factor=float(quality_factor), mutual_coupling=False)",
        ("tests/test_selfcal.py", "tests/test_edges_selfcal.py"),
    ),
    Mutant(
        "selfcal: the physics parameters' prior weight by its width, not its width squared",
        "maghand/classical/selfcal.py",
        "h_uu[base + e, base + e] += 1.0 / PRIOR_PHYSICS[name] ** 2",
        "h_uu[base + e, base + e] += 1.0 / PRIOR_PHYSICS[name]",
        ("tests/test_selfcal_errors.py",),
    ),
    Mutant(
        "selfcal: the physics columns' cross terms with the marker gains left out",
        "maghand/classical/selfcal.py",
        'np.einsum("kmc,kmcp->mp", signal, js),',
        "np.zeros((m, js.shape[-1])),",
        ("tests/test_selfcal_errors.py",),
    ),
    Mutant(
        "selfcal: the hand size's standard error read from the last parameter (1 / Q's where both are fitted)",
        "maghand/classical/selfcal.py",
        'float(problem.hand_scale(unit) * se[problem.index("log_hand_scale")])',
        "float(problem.hand_scale(unit) * se[-1])",
        ("tests/test_selfcal.py",),
    ),
    Mutant(
        "selfcal: a told hand size not applied (the fit at the default hand)",
        "maghand/classical/selfcal.py",
        "model = scaled_model(model, model.hand.side, 1.0 if hand_scale is None else float(hand_scale))",
        "model = scaled_model(model, model.hand.side, 1.0)",
        ("tests/test_selfcal.py",),
    ),
    Mutant(
        "selfcal: the fit starts from none whatever Q the model is told",
        "maghand/classical/selfcal.py",
        'unit[self.index("inverse_quality")] = 1.0 / q if q > 0 else 0.0',
        'unit[self.index("inverse_quality")] = 0.0',
        ("tests/test_selfcal.py",),
    ),
    Mutant(
        "calibrate --quality-factor Q: the number not told to the model",
        "maghand/cli/calibrate.py",
        "return told_quality(model, float(quality)), False",
        "return model, False",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "calibrate --quality-factor: the range's upper bound dropped",
        "maghand/cli/calibrate.py",
        "return in_range(float, QUALITY_LOW, QUALITY_HIGH)(text)",
        "return in_range(float, QUALITY_LOW)(text)",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "calibrate with truth: --quality-factor not handed to the joint fit",
        "maghand/cli/calibrate.py",
        "            source=source,\n            fit_quality=fit_quality,\n            hand_scale=scale,\n        )\n    except",
        "            source=source,\n            hand_scale=scale,\n        )\n    except",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "calibrate with truth: --hand-scale not handed to the joint fit",
        "maghand/cli/calibrate.py",
        "            fit_quality=fit_quality,\n            hand_scale=scale,\n        )\n    except",
        "            fit_quality=fit_quality,\n        )\n    except",
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "calibrate with truth: the closed form at the default hand whatever size is told",
        "maghand/cli/calibrate.py",
        'side if side in ("right", "left") else "right", 1.0 if scale is None else scale)',
        'side if side in ("right", "left") else "right", 1.0)',
        ("tests/test_calibration.py",),
    ),
    Mutant(
        "train --export weights: an earlier export's files left in the run (listed as this training's)",
        "maghand/net/export.py",
        "            stale = model_dir / name\n            if stale.is_dir() and not stale.is_symlink():\n                shutil.rmtree(stale)\n            else:\n                stale.unlink(missing_ok=True)",
        "            stale = model_dir / name\n            if stale.is_dir() and not stale.is_symlink():\n                pass\n            else:\n                stale.unlink(missing_ok=True)",
        ("tests/test_train_cli.py", "tests/test_resume.py"),
    ),
    Mutant(
        "train --export weights: every format exported all the same",
        "reproduce/train.py",
        'exported = export.export_run(palm, fingers, model_dir, args.export == "all")',
        "exported = export.export_run(palm, fingers, model_dir)",
        ("tests/test_train_cli.py", "tests/test_resume.py"),
    ),
    Mutant(
        "calibrate without truth: --quality-factor not handed to the joint fit",
        "maghand/cli/calibrate.py",
        "        source=source,\n        fit_quality=fit_quality,\n        hand_scale=scale,\n    )\n    result.report",
        "        source=source,\n        fit_quality=True,\n        hand_scale=scale,\n    )\n    result.report",
        ("tests/test_selfcal.py",),
    ),
    Mutant(
        "calibrate without truth: a told hand size not given to the start poses' estimator",
        "maghand/cli/calibrate.py",
        "free_gains=True, hand_scale=scale",
        "free_gains=True",
        ("tests/test_selfcal.py",),
    ),
    Mutant(
        "calibrate --hand-scale: fit taken for the default size",
        "maghand/cli/calibrate.py",
        '    if text == "fit":\n        return None',
        '    if text == "fit":\n        return 1.0',
        ("tests/test_calibration.py",),
    ),
)


def copy_tree(dest: Path) -> None:
    """The code, tests, committed runs, their results and the configuration the tests need (no data)."""
    for name in (
        "maghand",
        "tests",
        "reproduce",
        "benchmarks",
        "configs",
        "docs",
        "models/paper",
        "models/general",
        "results/paper",
        "results/general",
        "pyproject.toml",
        "README.md",
    ):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__", "snr"))
        elif src.exists():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)


def run_mutant(tree: Path, mutant: Mutant, timeout_s: float) -> tuple[str, float, str]:
    """The verdict, seconds, and the test that killed the mutant.

    A kill counts only if the killing test passes again on the unmutated tree, rerun at once: a test that
    fails for another reason (a busy machine, a flaky wait) must not report a bug as caught.
    """
    target = tree / mutant.path
    original = target.read_text()
    count = original.count(mutant.old)
    if count != 1:
        return f"not applied (the original text occurs {count} times)", 0.0, ""
    target.write_text(original.replace(mutant.old, mutant.new))
    started = time.monotonic()
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1"}
    killer = ""
    try:
        done = subprocess.run(
            [sys.executable, "-m", "pytest", "-n", "0", "-x", "-q", "-rf", "-p", "no:cacheprovider", *mutant.tests],
            cwd=tree,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        verdict = (
            "survived"
            if done.returncode == 0
            else ("killed" if done.returncode == 1 else f"error (pytest exit {done.returncode})")
        )
        failed = [
            line.removeprefix("FAILED ").split(" - ")[0]
            for line in done.stdout.splitlines()
            if line.startswith("FAILED ")
        ]  # a parametrised id may hold spaces
        killer = failed[0] if failed else ""
    except subprocess.TimeoutExpired:
        verdict = "killed (timeout)"
    finally:
        target.write_text(original)
    if verdict == "killed" and killer:
        again = subprocess.run(
            [sys.executable, "-m", "pytest", "-n", "0", "-q", "-p", "no:cacheprovider", killer],
            cwd=tree,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        if again.returncode in (4, 5):  # an id pytest prints escaped (a newline in a parameter): rerun its module
            again = subprocess.run(
                [sys.executable, "-m", "pytest", "-n", "0", "-q", "-p", "no:cacheprovider", killer.split("::")[0]],
                cwd=tree,
                env=env,
                capture_output=True,
                text=True,
                timeout=timeout_s,
            )
        if again.returncode != 0:
            verdict = "not counted (its test fails without the mutant too)"
        elif killer.split("::")[0] not in mutant.tests:
            verdict = "killed (outside its part)"
    return verdict, time.monotonic() - started, killer


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", type=int, nargs="+", default=None, help="mutant numbers (1-based) to run")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per mutant")
    args = parser.parse_args(argv)
    chosen = [(k, m) for k, m in enumerate(MUTANTS, 1) if args.only is None or k in args.only]
    killed = 0
    with tempfile.TemporaryDirectory(prefix="maghand-mutants-") as tmp:
        tree = Path(tmp)
        copy_tree(tree)
        tests = sorted({t for _, m in chosen for t in m.tests})
        baseline = subprocess.run(
            [sys.executable, "-m", "pytest", "-n", "0", "-q", "-p", "no:cacheprovider", *tests],
            cwd=tree,
            env={**os.environ, "PYTHONPATH": str(tree)},
            capture_output=True,
            text=True,
        )
        if baseline.returncode != 0:  # a mutant is only killed by a test that passes without it
            print(f"the unmutated tree fails its tests:\n{baseline.stdout[-3000:]}")
            return 1
        print(f"baseline: {len(tests)} test files pass on the unmutated copy", flush=True)
        for k, mutant in chosen:
            verdict, seconds, killer = run_mutant(tree, mutant, args.timeout)
            killed += verdict.startswith("killed")
            by = f"  by {killer}" if killer else ""
            print(f"{k:2d}. {verdict:9s} {seconds:5.0f} s  {mutant.name}  [{mutant.path}]{by}", flush=True)
    print(f"killed {killed} of {len(chosen)} mutants")
    return 0


if __name__ == "__main__":
    sys.exit(main())
