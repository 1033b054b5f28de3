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
        "maghand/live/consistency.py",
        "chi2 = np.sum(after**2, axis=1) / (volts.shape[1] - 5)",
        "chi2 = np.sum(after**2, axis=1) / volts.shape[1]",
        ("tests/test_consistency.py",),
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
