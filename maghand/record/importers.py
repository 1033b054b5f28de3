"""Sessions recorded elsewhere: Motive CSV exports, Leap logs and IM3D frame logs, merged into one Recording.

- IM3D frame log: the raw byte stream of the tracker's serial port (what
  ``cat /dev/ttyUSB0 > frames.bin`` captures), decoded by the live decoder
  (maghand.io.protocol); times are the frames' device timestamps.
- Motive rigid-body CSV (File > Export Tracking Data, quaternions): the
  metadata row, the Type / Name / ID / category rows and the ``Frame, Time
  (Seconds), X, Y, Z, W, X, Y, Z`` header; empty cells (occluded frames) are
  invalid samples. Metres or millimetres; Y-up or Z-up (``motive_up``).
- Leap log, CSV: ``timestamp_us`` (or ``time_s``), optional ``tracked``, and
  either the 25 Unity angle columns named as :data:`maghand.pose.FINGER_NAMES`
  (degrees, 0..360 allowed) or bone quaternions ``palm_q{x,y,z,w}`` and
  ``{finger}_{bone}_q{x,y,z,w}`` (bones as in :data:`maghand.record.leap.BONES`).
  JSON: a list of frames (or one per line) in the emulator's datagram schema.

The three clocks are put on the IM3D clock by adding ``motive_offset_s`` and
``leap_offset_s``; merging is :func:`maghand.record.align.merge_pose`, the
same code the live recorder runs.
"""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

import numpy as np
import pandas as pd

from maghand.io.recording import Recording, RecordingError
from maghand.layout import CoilArray
from maghand.pose import FINGER_NAMES, FINGERS
from maghand.forward.hand import HandModel

log = logging.getLogger(__name__)


def read_im3d_log(path: str | Path, frequencies_hz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Device times (N,) s, sequence numbers (N,) and voltages (N, M, 32) V of an IM3D byte-stream capture."""
    from maghand.io import protocol
    from maghand.io.frames import LiveCounters, frame_voltages

    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such IM3D frame log")
    counters = LiveCounters()
    decoder = protocol.CobsFrameDecoder(counters=counters.decoder)
    times, seqs, volts = [], [], []
    for frame in decoder.feed(path.read_bytes() + protocol.DELIMITER):
        v = frame_voltages(frame, len(frequencies_hz), list(frequencies_hz), counters, source=path.name)
        if v is not None:
            times.append(frame.device_time_us * 1e-6)
            seqs.append(frame.sequence)
            volts.append(v)
    if not times:
        raise RecordingError(
            f"{path}: field 'frames': no valid IM3D frame in {path.stat().st_size} bytes "
            f"(decoder: {counters.decoder.as_dict()})"
        )
    return np.array(times), np.array(seqs), np.array(volts, dtype=np.float32)


def read_motive_csv(
    path: str | Path, rigid_body: str | None = None, up: str = "y"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (S,) s, palm samples (S, 7) (position m, quaternion xyzw, array frame) and valid (S,) of a Motive CSV."""
    from maghand.record.optitrack import MotiveFrame

    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such Motive CSV")
    with open(path, newline="") as f:
        head = [row for _, row in zip(range(12), csv.reader(f))]
    meta_row = head[0] if head else []
    meta = dict(zip(meta_row[0::2], meta_row[1::2]))
    if "Format Version" not in meta:
        raise RecordingError(f"{path}: field 'Format Version': not a Motive CSV export (first row {meta_row[:4]})")
    if meta.get("Rotation Type", "Quaternion") != "Quaternion":
        raise RecordingError(f"{path}: field 'Rotation Type': export quaternions, not {meta['Rotation Type']!r}")
    scale = {"Meters": 1.0, "Millimeters": 1e-3, "Centimeters": 1e-2}.get(meta.get("Length Units", "Meters"))
    if scale is None:
        raise RecordingError(f"{path}: field 'Length Units': unknown unit {meta['Length Units']!r}")
    rows = {row[1]: row for row in head if len(row) > 1 and row[1] in ("Type", "Name", "ID")}
    header_at = next((k for k, row in enumerate(head) if row and row[0] == "Frame"), None)
    if header_at is None or "Type" not in rows or "Name" not in rows:
        raise RecordingError(f"{path}: field 'header': missing the Type, Name or 'Frame, Time' rows")
    kinds, names, axes = rows["Type"], rows["Name"], head[header_at]
    category = head[header_at - 1]
    bodies = sorted({n for t, n in zip(kinds, names) if t == "Rigid Body"})
    if rigid_body is None:
        if len(bodies) != 1:
            raise RecordingError(f"{path}: field 'Name': {len(bodies)} rigid bodies {bodies}; name the palm's")
        rigid_body = bodies[0]
    if rigid_body not in bodies:
        raise RecordingError(f"{path}: field 'Name': no rigid body {rigid_body!r} (have {bodies})")

    def column(cat: str, axis: str) -> int:
        for k, (t, n, c, a) in enumerate(zip(kinds, names, category, axes)):
            if t == "Rigid Body" and n == rigid_body and c == cat and a == axis:
                return k
        raise RecordingError(f"{path}: field '{cat} {axis}': no such column for rigid body {rigid_body!r}")

    cols = [column("Position", a) for a in "XYZ"] + [column("Rotation", a) for a in "XYZW"]
    data = pd.read_csv(path, skiprows=header_at + 1, header=None)
    times = data.iloc[:, 1].to_numpy(dtype=float)
    raw = data.iloc[:, cols].to_numpy(dtype=float)
    valid = np.all(np.isfinite(raw), axis=1)
    values = np.full((len(times), 7), np.nan)
    if valid.any():
        pos, quat = MotiveFrame(up).to_array(raw[valid, :3] * scale, raw[valid, 3:])
        values[valid] = np.hstack([pos, quat])
    return times, values, valid


def read_leap_log(path: str | Path, hand: HandModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times (S,) s, finger angles (S, 25) degrees in (-180, 180] and tracked flags (S,) of a Leap log."""
    from maghand.record import leap

    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such Leap log")
    if path.suffix in (".json", ".jsonl"):
        text = path.read_text()
        try:
            entries = (
                json.loads(text)
                if text.lstrip().startswith("[")
                else [json.loads(x) for x in text.splitlines() if x.strip()]
            )
            frames = [leap.decode_frame(e, hand) for e in entries]
        except (ValueError, KeyError, TypeError) as err:
            raise RecordingError(f"{path}: field 'frames': {err}") from None
        times = np.array([f.device_time_s for f in frames])
        tracked = np.array([f.tracked for f in frames], dtype=bool)
        angles = np.array([f.finger_angles_deg if f.tracked else np.full(25, np.nan) for f in frames]).reshape(-1, 25)
        return times, angles, tracked
    table = pd.read_csv(path)
    if "timestamp_us" in table:
        times = table["timestamp_us"].to_numpy(dtype=float) * 1e-6
    elif "time_s" in table:
        times = table["time_s"].to_numpy(dtype=float)
    else:
        raise RecordingError(f"{path}: field 'timestamp_us': a Leap log needs timestamp_us or time_s")
    if all(name in table for name in FINGER_NAMES):
        angles = leap.finger_angles_from_unity(table[list(FINGER_NAMES)].to_numpy(dtype=float))
    else:
        bone_cols = [f"{finger}_{bone}_q{c}" for finger in FINGERS for bone in leap.BONES for c in "xyzw"]
        palm_cols = [f"palm_q{c}" for c in "xyzw"]
        missing = [c for c in palm_cols + bone_cols if c not in table]
        if missing:
            raise RecordingError(f"{path}: field '{missing[0]}': need the 25 angle columns or the bone quaternions")
        palm = table[palm_cols].to_numpy(dtype=float)
        bones = table[bone_cols].to_numpy(dtype=float).reshape(-1, 5, 4, 4)
        ok = np.all(np.isfinite(palm), axis=1) & np.all(np.isfinite(bones), axis=(1, 2, 3))
        angles = np.full((len(table), 25), np.nan)
        if ok.any():
            angles[ok] = leap.finger_angles_from_bones(palm[ok], bones[ok], hand)
    tracked = np.all(np.isfinite(angles), axis=1)
    if "tracked" in table:
        tracked &= table["tracked"].astype(bool).to_numpy()
    return times, angles, tracked


def _sorted(times, values, valid):
    order = np.argsort(times, kind="stable")
    return times[order], values[order], valid[order]


def import_session(
    im3d_log,
    motive_csv,
    leap_log,
    hand: str = "right",
    frequencies_hz=None,
    rigid_body: str | None = None,
    motive_up: str = "y",
    motive_offset_s: float = 0.0,
    leap_offset_s: float = 0.0,
    optitrack_gap_s: float = 0.030,
    leap_gap_s: float = 0.030,
) -> Recording:
    """Merge an IM3D frame log, a Motive CSV and a Leap log into a Recording aligned to the IM3D frames.

    Without ``motive_csv`` and ``leap_log`` (a capture from the tracker alone) the recording holds the frames
    with no ground truth: pose NaN, valid all False, and a warning (``maghand estimate`` gives its poses). One
    of the two alone is a ValueError: the ground truth needs both the palm and the fingers.
    """
    from maghand.record.align import merge_pose
    from maghand.forward.physics import MarkerSet

    if (motive_csv is None) != (leap_log is None):
        raise ValueError(
            "give the Motive CSV and the Leap log together (the ground truth needs the palm and the fingers), "
            "or neither (a capture from the tracker alone)"
        )
    frequencies_hz = list(frequencies_hz if frequencies_hz is not None else MarkerSet().frequencies_hz)
    model = HandModel(hand)
    frame_t, seq, volts = read_im3d_log(im3d_log, frequencies_hz)
    order = np.argsort(frame_t, kind="stable")
    frame_t, seq, volts = frame_t[order], seq[order], volts[order]
    keep = np.concatenate([[True], np.diff(frame_t) > 0])  # a repeated device time is a repeated frame
    frame_t, seq, volts = frame_t[keep], seq[keep], volts[keep]
    if motive_csv is None:
        return _tracker_only(im3d_log, frame_t, seq, volts, frequencies_hz, hand)
    opti_t, opti_v, opti_ok = read_motive_csv(motive_csv, rigid_body, motive_up)
    leap_t, leap_v, leap_ok = read_leap_log(leap_log, model)
    palm = _sorted(opti_t + motive_offset_s, opti_v, opti_ok)
    fingers = _sorted(leap_t + leap_offset_s, leap_v, leap_ok)
    pose, valid, opti, leap = merge_pose(frame_t, palm, fingers, optitrack_gap_s, leap_gap_s)
    attrs = imported_attrs(
        frequencies_hz,
        hand,
        {
            "im3d": str(im3d_log),
            "motive": str(motive_csv),
            "leap": str(leap_log),
            "motive_offset_s": motive_offset_s,
            "leap_offset_s": leap_offset_s,
        },
    )
    extras = {
        "sequence": seq.astype(float),
        "device_time_s": frame_t,
        "optitrack_valid": opti.valid.astype(float),
        "leap_valid": leap.valid.astype(float),
        "optitrack_gap_s": opti.gap_s,
        "leap_gap_s": leap.gap_s,
    }
    return Recording(frame_t - frame_t[0], volts, pose, valid, attrs=attrs, extras=extras)


def _tracker_only(im3d_log, frame_t, seq, volts, frequencies_hz, hand: str) -> Recording:
    """The recording of an IM3D log alone: its frames, no ground truth (pose NaN, valid False), with a warning."""
    log.warning(
        f"{im3d_log}: no Motive CSV or Leap log: the recording holds the tracker's frames without ground truth "
        "(pose NaN, valid false); 'maghand estimate --recording' gives their poses"
    )
    attrs = imported_attrs(frequencies_hz, hand, {"im3d": str(im3d_log)})
    n = frame_t.size
    extras = {"sequence": seq.astype(float), "device_time_s": frame_t}
    return Recording(
        frame_t - frame_t[0], volts, np.full((n, 32), np.nan), np.zeros(n, bool), attrs=attrs, extras=extras
    )


def imported_attrs(frequencies_hz, hand: str, imported_from: dict) -> dict:
    """An imported recording's attributes: the markers' frequencies (Hz), the nominal coil array (m), the hand and
    the files it was imported from."""
    coils = CoilArray()
    return {
        "marker_frequencies_hz": frequencies_hz,
        "coil_pitch_m": coils.pitch,
        "coil_radius_m": coils.radius,
        "source": "maghand.record.importers",
        "hand": hand,
        "imported_from": imported_from,
    }
