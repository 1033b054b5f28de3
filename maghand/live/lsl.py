"""The live poses as a Lab Streaming Layer outlet (pylsl, which ships liblsl): ``maghand live --lsl NAME``.

One sample per frame, type ``MoCap``, float32: for each hand its 32 pose values (maghand.pose's order: palm
x, y, z in m, quaternion x, y, z, w, 25 finger angles in degrees) then ``valid`` (1 or 0) and ``residual``
(the fit's reduced chi-square, NaN where there is none); a value that is not finite is NaN. Each channel's
label, unit and type are in the stream description after the XDF MoCap meta-data conventions
(``desc/channels/channel``: ``label``, ``marker``, ``type`` PositionX/Y/Z, OrientationA-D, ``unit``), with
``desc/acquisition`` and the hands in ``desc/setup/hands``.

Time stamps: each sample carries the time of its frame on this host's ``local_clock()``, mapped from the
device's own frame time by the lower envelope of (device time, arrival - device time) over 20 s
(maghand.io.clock.DeviceClock): transport and scheduling delays are removed, the device's drift followed.
On Linux ``local_clock()`` is CLOCK_MONOTONIC, the clock the adapter stamps arrivals with; the difference
between the two is measured once at start and added anyway. The nominal rate is the device's, one over the Theil-Sen
slope of the first frames' device times against their count (to whole Hz) (the outlet opens after ``RATE_FRAMES``
frames and sends those frames then, with
their own time stamps).

Discovery is kept to this machine by default (liblsl's ``ResolveScope = machine``, set in a configuration file
written for the process before liblsl starts), as servers here listen on localhost by default; ``scope="site"``
(``--lsl-scope site``) lets LabRecorder on another PC of the network find it.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import tempfile
import time
from typing import TYPE_CHECKING

import numpy as np

from maghand.io.clock import DeviceClock
from maghand.io.outputs import OutputUnavailable
from maghand.pose import FINGER_NAMES, PALM_NAMES

if TYPE_CHECKING:
    import pylsl

log = logging.getLogger(__name__)

#: Frames whose device times give the nominal rate before the outlet opens.
RATE_FRAMES = 32
SCOPES = ("machine", "link", "site", "organization", "global")
#: Channels after the 32 pose values of each hand.
EXTRA_CHANNELS = ("valid", "residual")


def channel_descriptions(sides: list[str]) -> list[dict]:
    """Label, marker (the hand), type and unit of every channel, hands in order."""
    out = []
    for side in sides:
        prefix = f"{side}_" if len(sides) > 1 else ""
        kinds = (
            [
                ("PositionX", "meters"),
                ("PositionY", "meters"),
                ("PositionZ", "meters"),
                ("OrientationA", "normalized"),
                ("OrientationB", "normalized"),
                ("OrientationC", "normalized"),
                ("OrientationD", "normalized"),
            ]
            + [("JointAngle", "degrees")] * len(FINGER_NAMES)
            + [("Valid", "boolean"), ("Residual", "noise variances")]
        )
        names = PALM_NAMES + FINGER_NAMES + EXTRA_CHANNELS
        out += [
            {"label": prefix + name, "marker": f"{side}_hand", "type": kind, "unit": unit}
            for name, (kind, unit) in zip(names, kinds)
        ]
    return out


def sample_of(records: list[dict]) -> list[float]:
    """One LSL sample from one frame's records (one per hand, in hand order)."""
    values = []
    for record in records:
        for key, width in (("palm_position", 3), ("palm_quaternion", 4), ("finger_angles", 25)):
            part = record.get(key)
            values += [np.nan] * width if part is None else [np.nan if v is None else float(v) for v in part]
        values.append(1.0 if record["valid"] else 0.0)
        values.append(np.nan if record.get("residual") is None else float(record["residual"]))
    return values


def configure_liblsl(scope: str) -> None:
    """Point liblsl at a configuration with the discovery scope and quiet logging, before it first starts."""
    if scope not in SCOPES:
        raise OutputUnavailable(f"LSL scope {scope!r} is not one of {SCOPES}")
    if "LSLAPICFG" in os.environ:  # the user's own liblsl configuration wins
        return
    handle, path = tempfile.mkstemp(prefix="maghand-lsl-", suffix=".cfg")
    with os.fdopen(handle, "w") as config:
        config.write(f"[multicast]\nResolveScope = {scope}\n[log]\nlevel = -2\n")
    os.environ["LSLAPICFG"] = path
    atexit.register(remove_if_there, path)  # one file a session in the temporary folder, gone with the process


def remove_if_there(path: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.remove(path)


class PoseOutlet:
    """The adapter's LSL output: frames' records in, one time-stamped sample per frame out."""

    def __init__(self, name: str, sides: list[str], source_id: str = "", scope: str = "machine") -> None:
        configure_liblsl(scope)
        try:
            import pylsl
        except (ImportError, RuntimeError) as err:  # pylsl without a loadable liblsl raises RuntimeError
            raise OutputUnavailable(f"--lsl needs pylsl with liblsl: {err}") from err
        self.pylsl = pylsl
        self.name = name
        self.sides = list(sides)
        self.source_id = f"maghand:{source_id}:{name}"
        self.channels = channel_descriptions(self.sides)
        self.clock = DeviceClock(name="LSL device")
        pairs = [(pylsl.local_clock(), time.monotonic()) for _ in range(5)]
        self.lsl_minus_monotonic_s = float(np.median([lsl - mono for lsl, mono in pairs]))
        self.outlet: pylsl.StreamOutlet | None = None
        self.warn_if_taken()
        self.pending: list[tuple[list[float], float]] = []  # (sample, device time s) before the outlet opens
        self.first_device_times: list[float] = []
        self.sent = 0

    def warn_if_taken(self, wait_s: float = 0.3) -> None:
        """Warn once, before the port opens, when an LSL stream of this name is already on the network: a
        consumer that picks streams by name (LabRecorder, an inlet of resolve_byprop) may then read either."""
        found = self.pylsl.resolve_byprop("name", self.name, minimum=1, timeout=wait_s)
        if found:
            log.warning(
                f"an LSL stream named {self.name!r} is already open (source {found[0].source_id() or 'unnamed'}): "
                f"consumers that choose by name may read either; give --lsl another NAME"
            )

    def emit(self, records: list[dict], volts, arrival_s: float, device_time_us: int | None = None) -> None:
        """Send one frame's records; ``device_time_us`` and ``arrival_s`` (time.monotonic, s) are the newest frame's,
        which the clock mapping learns from (with ``--lag`` the records are older than it)."""
        if device_time_us is not None:
            self.clock.map(device_time_us * 1e-6, arrival_s)
            if len(self.first_device_times) < RATE_FRAMES:
                self.first_device_times.append(device_time_us * 1e-6)
        self.pending.append((sample_of(records), records[0]["device_time_us"] * 1e-6))
        if self.outlet is None and len(self.first_device_times) >= RATE_FRAMES:
            self.open(nominal_rate_hz(self.first_device_times))
        if self.outlet is not None:
            self._send(self.outlet)

    def open(self, rate_hz: float) -> None:
        pylsl = self.pylsl
        info = pylsl.StreamInfo(self.name, "MoCap", len(self.channels), rate_hz, pylsl.cf_float32, self.source_id)
        desc = info.desc()
        channels = desc.append_child("channels")
        for channel in self.channels:
            element = channels.append_child("channel")
            for key, value in channel.items():
                element.append_child_value(key, value)
        acquisition = desc.append_child("acquisition")
        acquisition.append_child_value("manufacturer", "maghand")
        acquisition.append_child_value("model", "IM3D-style magnetic hand tracker")
        hands = desc.append_child("setup").append_child("hands")
        for side in self.sides:
            hands.append_child("hand").append_child_value("side", side)
        self.outlet = pylsl.StreamOutlet(info, chunk_size=1, max_buffered=360)
        log.info(f"LSL outlet {self.name!r}: {len(self.channels)} channels at {rate_hz:g} Hz")

    def _send(self, outlet: pylsl.StreamOutlet) -> None:
        for sample, device_s in self.pending:
            stamp = device_s + self.clock.offset_at(device_s) + self.lsl_minus_monotonic_s
            outlet.push_sample(sample, stamp)
            self.sent += 1
        self.pending.clear()

    def close(self) -> None:
        if self.outlet is None and self.pending:  # a session shorter than RATE_FRAMES frames: send them anyway
            self.open(nominal_rate_hz(self.first_device_times))
        if self.outlet is not None:
            self._send(self.outlet)
            time.sleep(0.2)  # let connected inlets take the last samples before the outlet goes
            self.outlet = None


def nominal_rate_hz(device_times_s: list[float]) -> float:
    """The nominal frame rate of a device from its first frames' times, 1/s: one over the Theil-Sen slope of time
    against frame (the median of every pair's period: a late first frame moves a mean rate, a burst of frames
    written at once the median step, neither this), to whole Hz (a tracker runs at a whole rate); below 10 Hz to
    0.1 Hz; 0 (LSL's irregular rate) if it cannot be told."""
    times = np.unique(np.asarray(device_times_s, dtype=float))  # a frame's time given twice counts once
    times = times[np.isfinite(times)]
    if times.size < 2:
        return 0.0
    # the Theil-Sen slope by hand: scipy.stats would take the tracking loop a second to import
    first, second = np.triu_indices(times.size, 1)
    period = float(np.median((times[second] - times[first]) / (second - first)))
    if not period > 0:
        return 0.0
    rate = 1.0 / period
    return float(round(rate)) if rate >= 10 else float(round(rate, 1))
