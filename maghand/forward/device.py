"""One tracker unit's imperfections: what a real IM3D-style device adds to the ideal physics.

The demodulator measures, in every channel (marker frequency f_k, coil j),
a complex amplitude S = I + jQ against a reference phase locked to the
excitation current; the recording holds the in-phase part
``Re(S exp(-j phi))`` with ``phi`` the reference's phase error. The ideal
marker signal is real in that frame (maghand.forward.physics); the terms below
are stated as complex amplitudes so that each lands where the physics puts
it:

- **gains**: per coil (amplifier, coil area, ``coil_gains``) and per marker
  (tuning and Q tolerance, ``marker_gains``): multiplicative, fixed per unit.
- **background**: what background subtraction leaves in each channel
  (``background_v``, in phase; ``background_quadrature_v``), fixed per unit,
  and a slow drift per session (``drift_std_v_per_s``, a linear ramp; its draw
  depends on the session seed, so a calibration cannot remove it).
- **excitation jitter**: the excitation current's amplitude varies from
  frame to frame by a relative sigma (``excitation_jitter``), common to all
  channels of the frame (every induced term scales with it).
- **crosstalk through the resonance curves**: the excitation drives every
  marker at every marker frequency; marker i answers at f_k through its
  series-RLC resonance curve (``quality_factor``): mostly in quadrature.
- **mutual coupling** (first order): marker k's field drives marker i at
  f_k through i's resonance curve; i's secondary moment reaches the coils in
  channel k: mostly in phase, so it survives demodulation.
- **feed-through**: the excitation's direct EMF in each pickup coil, the
  fraction ``feedthrough`` left after subtraction; it is 90 degrees out of
  phase with a resonant marker's signal (the marker current is in phase with
  its EMF, whose field's EMF in the pickup is again 90 degrees on), so it
  enters the in-phase reading only through ``phase_error_rad``.

A :class:`DeviceProfile` holds one unit's values (what calibration fits and
the adapter corrects); :class:`DeviceSpread` states the spread of units a
simulated device is drawn from (``SimulatorConfig.device``); both default
to the ideal device, which leaves the simulator's output bit for bit as
without this module.
"""

from __future__ import annotations

from maghand.errors import MaghandError
import json
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path

import numpy as np
from magpylib.func import dipole_field

from maghand.io.outputs import write_text_atomically
from maghand.io.safe import UnsafeInputError, quote, read_json

from maghand.forward.physics import Tracker

#: Version of the device profile file (device.json). Format 2 names the drift's spread ``drift_std_v_per_s``;
#: format 1 called it ``drift_v_per_s`` and is read with that one key renamed (RENAMED_IN_FORMAT_2).
PROFILE_FORMAT = 2
RENAMED_IN_FORMAT_2 = {"drift_v_per_s": "drift_std_v_per_s"}
#: The range a unit's coil and marker gains must lie in (relative to nominal). Real units differ by a few
#: percent (the generalist is trained for 3 % coil and 10 % marker spread); a gain outside a factor of 3 means
#: a profile for another tracker or a failed fit, and correcting with it would make poses up.
GAIN_RANGE = (1.0 / 3.0, 3.0)
#: A background left by subtraction is below the signal: at most this fraction of the reference marker's peak
#: amplitude (maghand.forward.model.reference_peak_v, 8.2 mV on the paper's tracker). Simulated units have a few
#: noise sigmas (about 2 % of it); a calibration's fitted background reaches 20-25 % in channels whose signal
#: is 100 times larger (hundreds of mV near the array), where the optical ground truth's error lands.
MAX_BACKGROUND_FRACTION = 1.0
#: The smallest value of each scalar of a profile (V/s, relative, rad): spreads and Q are not negative.
SCALAR_LOWER_BOUNDS = {
    "drift_std_v_per_s": 0.0,
    "excitation_jitter": 0.0,
    "quality_factor": 0.0,
    "feedthrough": 0.0,
    "phase_error_rad": -np.pi,
}


class DeviceProfileError(MaghandError, ValueError):
    """A device profile file is missing, malformed or does not fit the tracker; the message names file and key."""


@dataclass(frozen=True)
class DeviceSpread:
    """Spread of the units a simulated device is drawn from (relative gains; volts; all 0 = ideal).

    Attributes:
        coil_gain_std: relative sigma of the per-coil gains.
        marker_gain_std: relative sigma of the per-marker gains.
        background_v: sigma of the fixed in-phase background per channel, V.
        background_quadrature_v: sigma of the fixed quadrature background per channel, V.
        drift_std_v_per_s: sigma of the per-session drift rate per channel (in phase), V/s.
        excitation_jitter: relative sigma of the excitation current per frame.
        quality_factor: Q of every marker's resonance (crosstalk and coupling); 0 = no crosstalk.
        mutual_coupling: first-order coupling between markers (needs quality_factor > 0).
        feedthrough: fraction of the direct excitation EMF left after subtraction (quadrature).
        phase_error_rad: demodulator reference phase error (a fixed value, not a spread), rad.
    """

    coil_gain_std: float = 0.0
    marker_gain_std: float = 0.0
    background_v: float = 0.0
    background_quadrature_v: float = 0.0
    drift_std_v_per_s: float = 0.0
    excitation_jitter: float = 0.0
    quality_factor: float = 0.0
    mutual_coupling: bool = False
    feedthrough: float = 0.0
    phase_error_rad: float = 0.0

    @property
    def ideal(self) -> bool:
        return self == DeviceSpread()


@dataclass(frozen=True)
class DeviceProfile:
    """One unit's fixed imperfections (arrays as nested lists in the JSON file; V, relative, rad).

    Attributes:
        coil_gains: (32,) relative gain of each coil's channel.
        marker_gains: (M,) relative gain of each marker's moment.
        background_v: (M, 32) in-phase background left by subtraction, V.
        background_quadrature_v: (M, 32) quadrature background, V.
        drift_std_v_per_s: sigma of the per-session drift rate (V/s) the simulator draws per channel.
        excitation_jitter, quality_factor, mutual_coupling, feedthrough: as in :class:`DeviceSpread`.
        phase_error_rad: demodulator reference phase error, rad.
        uncertainty: one-sigma uncertainties of the fitted arrays (same keys), where a calibration gave them.
    """

    coil_gains: np.ndarray
    marker_gains: np.ndarray
    background_v: np.ndarray
    background_quadrature_v: np.ndarray
    # a dataclass field list: the scalar fields repeat DeviceSpread's (a unit's values, a spread's sigmas);
    # a shared base would reorder to_dict's JSON keys and the recordings' stored simulator attributes
    drift_std_v_per_s: float = 0.0
    excitation_jitter: float = 0.0
    quality_factor: float = 0.0
    mutual_coupling: bool = False
    feedthrough: float = 0.0
    phase_error_rad: float = 0.0
    uncertainty: dict = field(default_factory=dict)

    @classmethod
    def nominal(cls, n_markers: int, n_coils: int = 32) -> "DeviceProfile":
        return cls(np.ones(n_coils), np.ones(n_markers), np.zeros((n_markers, n_coils)), np.zeros((n_markers, n_coils)))

    @classmethod
    def draw(cls, spread: DeviceSpread, rng: np.random.Generator, n_markers: int, n_coils: int = 32) -> "DeviceProfile":
        """One unit drawn from ``spread`` (Gaussian gains and backgrounds)."""
        return cls(
            coil_gains=1.0 + spread.coil_gain_std * rng.standard_normal(n_coils),
            marker_gains=1.0 + spread.marker_gain_std * rng.standard_normal(n_markers),
            background_v=spread.background_v * rng.standard_normal((n_markers, n_coils)),
            background_quadrature_v=spread.background_quadrature_v * rng.standard_normal((n_markers, n_coils)),
            drift_std_v_per_s=spread.drift_std_v_per_s,
            excitation_jitter=spread.excitation_jitter,
            quality_factor=spread.quality_factor,
            mutual_coupling=spread.mutual_coupling,
            feedthrough=spread.feedthrough,
            phase_error_rad=float(spread.phase_error_rad),
        )

    @property
    def ideal(self) -> bool:
        return bool(
            np.all(self.coil_gains == 1)
            and np.all(self.marker_gains == 1)
            and not np.any(self.background_v)
            and not np.any(self.background_quadrature_v)
            and not (
                self.drift_std_v_per_s
                or self.excitation_jitter
                or self.quality_factor
                or self.feedthrough
                or self.phase_error_rad
            )
        )

    # -- the forward model ------------------------------------------------------------------------------------

    def signals(self, tracker: Tracker, positions: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """Complex marker signals (N, M, 32) V in the demodulator's frame: gains, crosstalk, coupling.

        Args:
            positions: marker positions (N, M, 3), m; axes: unit axes (N, M, 3).
        """
        positions, axes = np.asarray(positions, dtype=float), np.asarray(axes, dtype=float)
        n, m = positions.shape[:2]
        markers = tracker.markers
        b_coil = tracker.coil_field_per_ampere(positions.reshape(-1, 3)).reshape(n, m, -1, 3)
        pickup = np.einsum("nmjc,nmc->nmj", b_coil, axes)  # n_i . b_j(p_i), T/A
        drive = np.sum(tracker.excitation.field(positions, tracker.kernel) * axes, axis=-1)  # B_ex(p_i) . n_i, T
        moment = markers.gain * self.marker_gains * drive  # (N, M) A m^2 along n_i, own frequency
        primary = markers.omega[:, None] * moment[..., None] * pickup  # (N, M, 32) V at own frequency
        if not self.quality_factor:
            return (primary * self.coil_gains).astype(complex)
        response = moment_response(markers.frequencies_hz, self.quality_factor)  # (K, I): marker i at f_k
        omega_ratio = markers.omega[:, None] / markers.omega[None, :]  # f_k / f_i
        out = np.einsum("ki,nij->nkj", omega_ratio * response, primary.astype(complex))
        if self.mutual_coupling:
            out += self._coupling(tracker, positions, axes, moment, pickup, response)
        return out * self.coil_gains

    def _coupling(self, tracker, positions, axes, moment, pickup, response) -> np.ndarray:
        """Channel k's voltages from the secondary moments marker k's field induces in every other marker."""
        n, m = positions.shape[:2]
        markers = tracker.markers
        source = moment[..., None] * axes  # (N, K, 3) A m^2, real
        obs = np.broadcast_to(positions[:, None, :, :], (n, m, m, 3)).reshape(-1, 3)  # observer i of source k
        src_pos = np.broadcast_to(positions[:, :, None, :], (n, m, m, 3)).reshape(-1, 3)
        src_mom = np.broadcast_to(source[:, :, None, :], (n, m, m, 3)).reshape(-1, 3)
        same = np.broadcast_to(np.eye(m, dtype=bool), (n, m, m)).reshape(-1)
        b = np.zeros_like(obs)
        b[~same] = dipole_field("B", obs[~same], src_mom[~same], positions=src_pos[~same])
        b = b.reshape(n, m, m, 3)  # field of k at i, T
        along = np.einsum("nkic,nic->nki", b, axes)  # (N, K, I)
        # Secondary moment of i at f_k: -j g_i(f_i) response_i(f_k) (B_k . n_i), relative to m_k's phase.
        secondary = -1j * markers.gain * self.marker_gains * response * along  # (N, K, I)
        return markers.omega[None, :, None] * np.einsum("nki,nij->nkj", secondary, pickup)

    def measure(
        self,
        tracker: Tracker,
        positions: np.ndarray,
        axes: np.ndarray,
        time_s: np.ndarray | None,
        rng: np.random.Generator,
        drift_rng: np.random.Generator | None = None,
        extra: np.ndarray | None = None,
    ) -> np.ndarray:
        """In-phase readings (N, M, 32) V (no white noise) of markers at ``positions``/``axes`` at ``time_s`` (s).

        ``rng`` draws the excitation jitter per frame; ``drift_rng`` (default: ``rng``) the session's drift;
        ``extra`` (N, M, 32) V, complex, is added to the ideal signals before this unit's gains (objects near
        the tracker, maghand.sim.objects).
        """
        signal = self.signals(tracker, positions, axes)
        if extra is not None:
            signal = signal + extra * self.marker_gains[:, None] * self.coil_gains
        if self.feedthrough:
            signal = signal + 1j * self.feedthrough * tracker.feedthrough_voltages() * self.coil_gains
        n = signal.shape[0]
        if self.excitation_jitter:
            signal = signal * (1.0 + self.excitation_jitter * rng.standard_normal((n, 1, 1)))
        signal = signal + self.background_v + 1j * self.background_quadrature_v
        if self.drift_std_v_per_s and time_s is not None:
            rate = self.drift_std_v_per_s * (drift_rng or rng).standard_normal(signal.shape[1:])
            signal = signal + np.asarray(time_s, dtype=float)[:, None, None] * rate
        return np.real(signal * np.exp(-1j * self.phase_error_rad))

    @cached_property
    def _correction(self) -> tuple[np.ndarray, np.ndarray]:
        """The in-phase background (M, 32) V and the gain products (M, 32), computed once (the adapter corrects
        every frame)."""
        offset = self.background_v * np.cos(self.phase_error_rad) + self.background_quadrature_v * np.sin(
            self.phase_error_rad
        )
        return offset, self.marker_gains[:, None] * self.coil_gains[None, :]

    def correct(self, volts: np.ndarray) -> np.ndarray:
        """The inverse of the fixed linear part: ``(V - background) / (marker gain x coil gain)`` (N, M, 32) V."""
        offset, gains = self._correction
        return (np.asarray(volts, dtype=float) - offset) / gains

    def without_background(self, volts: np.ndarray) -> np.ndarray:
        """``V - background`` (N, M, 32) V, the gains kept: the readings that a forward model told this unit
        (``ForwardModel(device=profile)``: its gains, crosstalk and coupling) predicts, with the noise as measured
        (dividing by the gains would scale each channel's noise by their inverse)."""
        offset, _ = self._correction
        return np.asarray(volts, dtype=float) - offset

    def of_markers(self, markers: slice) -> "DeviceProfile":
        """The profile of the markers ``markers`` (one hand's channels of a two-hands unit): their gains and
        backgrounds, every coil's gains and the unit's scalars; no uncertainties. The crosstalk and coupling of
        a forward model told it are among these markers only."""
        return replace(
            self,
            marker_gains=np.asarray(self.marker_gains)[markers],
            background_v=np.asarray(self.background_v)[markers],
            background_quadrature_v=np.asarray(self.background_quadrature_v)[markers],
            uncertainty={},
        )

    # -- the file -----------------------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        out = {"format": PROFILE_FORMAT}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = value.tolist() if isinstance(value, np.ndarray) else value
        return out

    def save(self, path: Path, report: dict | None = None) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = self.to_dict()
        if report is not None:
            data["fit_report"] = report
        return write_text_atomically(path, json.dumps(data, indent=1))

    @classmethod
    def from_dict(
        cls, data: dict, source: str = "<profile>", n_markers: int | None = None, n_coils: int = 32
    ) -> "DeviceProfile":
        """A profile from its JSON mapping; every array's shape and finiteness checked (ValueError names the key)."""
        if not isinstance(data, dict):
            raise DeviceProfileError(f"{source}: a device profile is a JSON object, got {type(data).__name__}")
        if data.get("format") == 1:
            data = {RENAMED_IN_FORMAT_2.get(k, k): v for k, v in data.items()}
        elif data.get("format") != PROFILE_FORMAT:
            raise DeviceProfileError(
                f"{source}: device profile format {quote(data.get('format'))}, expected 1 or {PROFILE_FORMAT}"
            )
        names = {f.name for f in fields(cls)}
        values = {k: v for k, v in data.items() if k in names}
        m = n_markers if n_markers is not None else len(values.get("marker_gains") or [])
        shapes = {
            "coil_gains": (n_coils,),
            "marker_gains": (m,),
            "background_v": (m, n_coils),
            "background_quadrature_v": (m, n_coils),
        }
        for key, shape in shapes.items():
            if key not in values:
                raise DeviceProfileError(f"{source}: device profile has no '{key}'")
            try:
                array = np.asarray(values[key], dtype=float)
            except (TypeError, ValueError, OverflowError):
                raise DeviceProfileError(f"{source}: '{key}' is not an array of numbers") from None
            if array.shape != shape:
                raise DeviceProfileError(f"{source}: '{key}' has shape {array.shape}, expected {shape}")
            if not np.all(np.isfinite(array)):
                raise DeviceProfileError(f"{source}: '{key}' holds non-finite values")
            values[key] = array
        low, high = GAIN_RANGE
        for key in ("coil_gains", "marker_gains"):
            outside = np.nonzero((values[key] < low) | (values[key] > high))[0]
            if outside.size:
                k = int(outside[0])
                raise DeviceProfileError(
                    f"{source}: '{key}'[{k}] is {quote(float(values[key][k]))}; a unit's gains lie within "
                    f"[{low:.3g}, {high:.3g}] of nominal ({outside.size} outside): a profile of another tracker or a "
                    "failed calibration"
                )
        for key, lowest in SCALAR_LOWER_BOUNDS.items():
            value = values.get(key, lowest)
            if not (
                isinstance(value, (int, float))
                and not isinstance(value, bool)
                and np.isfinite(value)
                and value >= lowest
            ):
                bound = "" if key == "phase_error_rad" else " >= 0"
                raise DeviceProfileError(f"{source}: '{key}' must be a finite number{bound}, got {quote(value)}")
        if "mutual_coupling" in values and not isinstance(values["mutual_coupling"], bool):
            raise DeviceProfileError(
                f"{source}: 'mutual_coupling' must be true or false, got {quote(values['mutual_coupling'])}"
            )
        if "uncertainty" in values and not isinstance(values["uncertainty"], dict):
            raise DeviceProfileError(f"{source}: 'uncertainty' must be a mapping, got {quote(values['uncertainty'])}")
        return cls(**values)

    def check_plausible(self, reference_peak_v: float, source: str = "<profile>") -> None:
        """DeviceProfileError unless the profile is physically plausible for a tracker whose reference marker
        peaks at ``reference_peak_v`` (V): every check of :meth:`from_dict` (gains within GAIN_RANGE, finite
        arrays), and a background far below the signal (at most MAX_BACKGROUND_FRACTION of it, V)."""
        type(self).from_dict(self.to_dict(), source, len(self.marker_gains), len(self.coil_gains))
        largest = float(max(np.abs(self.background_v).max(), np.abs(self.background_quadrature_v).max()))
        if largest > MAX_BACKGROUND_FRACTION * reference_peak_v:
            raise DeviceProfileError(
                f"{source}: a background of {largest * 1e3:.3g} mV is not far below the signal (the reference "
                f"marker peaks at {reference_peak_v * 1e3:.3g} mV; at most {MAX_BACKGROUND_FRACTION:g} of it): "
                "a profile of another tracker or a failed calibration"
            )

    @classmethod
    def load(cls, path: str | Path, n_markers: int | None = None, n_coils: int = 32) -> "DeviceProfile":
        """A profile file (read by maghand.io.safe: size and depth bounded), checked as :meth:`from_dict`."""
        path = Path(path)
        try:
            data = read_json(path, "device profile")
        except UnsafeInputError as err:
            raise DeviceProfileError(str(err)) from None
        return cls.from_dict(data, str(path), n_markers, n_coils)


def moment_response(frequencies_hz, quality_factor: float) -> np.ndarray:
    """Complex response (K, I) of marker i's moment to a field at f_k, relative to its response at resonance.

    A series RLC (Q = w_i L / R(w_i) at resonance) driven by the EMF -j w N A B
    carries the current -j w N A B / (R(w) + j w L + 1 / (j w C))
    = -j w N A B / (R(w) + j Q R(w_i) (w/w_i - w_i/w)); with the skin-effect
    resistance R ~ sqrt(f) (maghand.forward.physics.MarkerSet) the ratio to
    resonance is (w/w_i) / (sqrt(w/w_i) + j Q (w/w_i - w_i/w)).
    """
    f = np.asarray(frequencies_hz, dtype=float)
    ratio = f[:, None] / f[None, :]  # w_k / w_i
    detuning = ratio - 1.0 / ratio
    return ratio / (np.sqrt(ratio) + 1j * quality_factor * detuning)


def spread_from_dict(data: dict | DeviceSpread | None) -> DeviceSpread:
    """A DeviceSpread from a config mapping (unknown keys are an error naming them)."""
    if data is None:
        return DeviceSpread()
    if isinstance(data, DeviceSpread):
        return data
    known = {f.name for f in fields(DeviceSpread)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown device spread key(s) {unknown}; expected some of {sorted(known)}")
    for key, value in data.items():
        if key == "mutual_coupling":
            if not isinstance(value, bool):
                raise ValueError(f"device spread 'mutual_coupling' must be true or false, got {quote(value)}")
        elif isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= SPREAD_LIMITS[key]:
            raise ValueError(f"device spread '{key}' must lie in [0, {SPREAD_LIMITS[key]:g}], got {quote(value)}")
    return DeviceSpread(**data)


#: The largest value of each spread a configuration may ask for (relative, V, V/s, rad): far beyond any
#: real unit, so that only a typo or a wrong unit is refused.
SPREAD_LIMITS = {
    "coil_gain_std": 0.5,
    "marker_gain_std": 0.5,
    "background_v": 0.1,
    "background_quadrature_v": 0.1,
    "drift_std_v_per_s": 0.01,
    "excitation_jitter": 0.5,
    "quality_factor": 1000.0,
    "feedthrough": 1.0,
    "phase_error_rad": np.pi / 2,
}
