"""A Lab Streaming Layer stream as one more source of the record client: ``maghand record client --lsl NAME``.

Any numeric LSL stream (another tracker's MoCap stream, EMG, a data glove, a maghand adapter's poses) is read
with a pylsl inlet; each sample's time stamp, on the sender's ``local_clock()``, is moved onto this host's
``local_clock()`` by liblsl's own clock offset estimate (``time_correction``, renewed every few seconds), then
onto this host's clock (maghand.io.clock.HostClock: ``local_clock()`` and the host clock are read side by side
at start), and from there onto the server's clock like the Leap Motion samples. The client interpolates the
stream at every IM3D frame (maghand.record.align, linearly per channel; a frame whose bracketing samples are more
than ``--lsl-gap`` apart is invalid) into the extras ``lsl`` (N, channels), ``lsl_valid`` and ``lsl_gap_s``; the
stream's name, type, rate and channel labels are in the recording's ``recorder`` attribute.
"""

from __future__ import annotations

from maghand.errors import MaghandError
import logging
import time

import numpy as np

log = logging.getLogger(__name__)

#: How long the client looks for the stream before refusing to start, s.
RESOLVE_TIMEOUT_S = 10.0
#: Widest stream taken (channels): a wider one is not a pose or a few biosignals.
MAX_CHANNELS = 1024


class LslSourceError(MaghandError, RuntimeError):
    """The stream cannot be recorded: not found, not numeric, too wide, or pylsl missing; the message says which."""


class LslSource:
    """One LSL stream's inlet and the buffer of its samples on this host's clock."""

    def __init__(self, name: str, timeout_s: float = RESOLVE_TIMEOUT_S):
        try:
            import pylsl
        except (ImportError, RuntimeError) as err:
            raise LslSourceError(f"--lsl needs pylsl with liblsl: {err}") from err
        self.pylsl = pylsl
        streams = pylsl.resolve_byprop("name", name, timeout=timeout_s)
        if not streams:
            raise LslSourceError(f"no Lab Streaming Layer stream named {name!r} found in {timeout_s:g} s")
        info = streams[0]
        if info.channel_format() in (pylsl.cf_string, getattr(pylsl, "cf_undefined", 0)):
            raise LslSourceError(f"LSL stream {name!r} is not numeric (a marker or string stream)")
        if not 0 < info.channel_count() <= MAX_CHANNELS:
            raise LslSourceError(f"LSL stream {name!r} has {info.channel_count()} channels (at most {MAX_CHANNELS})")
        self.inlet = pylsl.StreamInlet(info, max_buflen=60, processing_flags=0)
        full = self.inlet.info(timeout=timeout_s)
        self.description = {
            "name": full.name(),
            "type": full.type(),
            "source_id": full.source_id(),
            "nominal_rate_hz": full.nominal_srate(),
            "channels": _labels(full),
        }
        self.width = full.channel_count()
        self.correction_s = self.inlet.time_correction(timeout=timeout_s)
        self.corrected_at = time.monotonic()
        self.host_minus_lsl_s: float | None = None
        log.info(
            f"LSL stream {name!r}: {full.channel_count()} channels, {full.nominal_srate():g} Hz, type {full.type()!r}"
        )

    def read(self, host_now, timeout_s: float = 0.05) -> list[tuple[float, np.ndarray, bool]]:
        """The samples that arrived: (time on the host clock (``host_now()``), s; values; all finite)."""
        if self.host_minus_lsl_s is None:
            pairs = [(host_now(), self.pylsl.local_clock()) for _ in range(5)]
            self.host_minus_lsl_s = float(np.median([h - lsl for h, lsl in pairs]))
        if time.monotonic() - self.corrected_at > 5.0:  # liblsl renews its estimate; take the newest
            self.correction_s = self.inlet.time_correction(timeout=0.0)
            self.corrected_at = time.monotonic()
        samples, stamps = self.inlet.pull_chunk(timeout=timeout_s, max_samples=1024)
        shift = self.correction_s + self.host_minus_lsl_s
        return [
            (stamp + shift, values, bool(np.all(np.isfinite(values))))
            for stamp, values in zip(stamps, np.asarray(samples, dtype=float).reshape(-1, self.width))
        ]


def _labels(info) -> list[str]:
    """The channel labels of a stream's description (XDF ``desc/channels/channel/label``), or ``ch0``, ``ch1``..."""
    labels, channel = [], info.desc().child("channels").child("channel")
    while not channel.empty():
        labels.append(channel.child_value("label"))
        channel = channel.next_sibling()
    return labels if len(labels) == info.channel_count() else [f"ch{k}" for k in range(info.channel_count())]
