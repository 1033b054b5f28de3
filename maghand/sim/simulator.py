"""The Simulator: hand pose -> marker poses -> coil voltages, and whole recordings.

>>> import numpy as np
>>> from maghand.sim.simulator import Simulator
>>> sim = Simulator()                                   # the paper's tracker and hand, 40 dB
>>> rec = sim.session("paper", 3, seed=0)               # 3 frames of the paper's motion: a Recording
>>> sim.voltages(rec.pose_true, rng=np.random.default_rng(0)).shape   # V, with the noise
(3, 7, 32)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from maghand.angles import to_leap_degrees
from maghand.io.recording import Recording
from maghand.layout import CoilArray
from maghand.pose import FINGER_SLICE
from maghand.forward.device import DeviceProfile, DeviceSpread, spread_from_dict
from maghand.sim.groundtruth import GroundTruthModel
from maghand.forward.hand import HandModel
from maghand.forward.model import noise_sigma_v, reference_peak_v
from maghand.sim.motion import generate
from maghand.sim.objects import Plate, Ring, Sphere, object_from_dict, object_signals
from maghand.forward.physics import ExcitationCoil, MarkerSet, Tracker


@dataclass(frozen=True)
class SimulatorConfig:
    """Every setting of the simulated tracker (SI units).

    Attributes:
        coils, excitation, markers: the physical tracker (see maghand.forward.physics).
        hand_side: "right" or "left".
        fingertip_mounting: "nail" (default) or "along" (see maghand.forward.hand).
        snr_db: peak-coil SNR, 20 log10(max_j |V_j| / sigma), of the reference
            marker (the one of median resonant frequency) at maghand.forward.model.REFERENCE_POSITION_M
            with axis +z; sets the white Gaussian noise sigma of every channel
            (amplifier noise is flat across the markers' frequency bins).
            40 dB is sigma = 82 uV with the default tracker (docs/simulator.md
            gives the repeatability it means).
        noise_v: the same noise stated directly: sigma per channel, V (the
            in-phase amplitude's noise after demodulation); overrides snr_db.
        device: spread of the unit's imperfections (maghand.forward.device.DeviceSpread;
            all zero by default: the ideal, calibrated device).
        device_profile: path of a device profile (device.json) to simulate
            instead of drawing one from ``device``.
        device_seed: seed of the unit's fixed imperfections drawn from ``device``.
        rate_hz: frame rate, Hz.
        ground_truth: noise, dropout and occlusion of the optical ground truth.
        objects: conductive or magnetic objects near the tracker (maghand.sim.objects: spheres, rings,
            plates; none by default).
    """

    coils: CoilArray = field(default_factory=CoilArray)
    excitation: ExcitationCoil = field(default_factory=ExcitationCoil)
    markers: MarkerSet = field(default_factory=MarkerSet)
    hand_side: str = "right"
    fingertip_mounting: str = "nail"
    snr_db: float = 40.0
    noise_v: float | None = None
    device: DeviceSpread = field(default_factory=DeviceSpread)
    device_profile: str | None = None
    device_seed: int = 0
    rate_hz: float = 30.0
    ground_truth: GroundTruthModel = field(default_factory=GroundTruthModel)
    objects: tuple[Sphere | Ring | Plate, ...] = ()

    def to_dict(self) -> dict:
        out = asdict(self)
        out["coils"].pop("centers", None)
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "SimulatorConfig":
        d = dict(d)
        if "device" in d:
            d["device"] = spread_from_dict(d["device"])
        if "objects" in d:
            d["objects"] = tuple(object_from_dict(o) for o in d["objects"] or ())
        nested = {
            "coils": CoilArray,
            "excitation": ExcitationCoil,
            "markers": MarkerSet,
            "ground_truth": GroundTruthModel,
        }
        for key, kind in nested.items():
            if key in d:
                value = {k: tuple(v) if isinstance(v, list) else v for k, v in d[key].items() if k != "centers"}
                d[key] = kind(**value)
        return cls(**d)


class Simulator:
    """A simulated IM3D tracker carried by a kinematic hand."""

    def __init__(self, config: SimulatorConfig | None = None, hand: HandModel | None = None):
        self.config = config or SimulatorConfig()
        self.tracker = Tracker(self.config.coils, self.config.excitation, self.config.markers)
        self.hand = hand or HandModel(side=self.config.hand_side, fingertip_mounting=self.config.fingertip_mounting)
        if self.hand.n_markers != self.tracker.markers.n_markers:
            raise ValueError(
                f"the hand has {self.hand.n_markers} marker sites but the tracker "
                f"{self.tracker.markers.n_markers} marker frequencies"
            )
        self.device = self._device_profile()
        sigma = (
            self.config.noise_v if self.config.noise_v is not None else noise_sigma_v(self.tracker, self.config.snr_db)
        )
        if not (np.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"noise sigma must be a finite, non-negative voltage, got {sigma!r} V")
        self.noise_std = np.full((self.n_markers, self.layout.n_coils), float(sigma))

    @property
    def layout(self) -> CoilArray:
        return self.tracker.coils

    @property
    def n_markers(self) -> int:
        return self.tracker.markers.n_markers

    @property
    def coil_gains(self) -> np.ndarray:
        """(32,) relative coil gains of the simulated unit."""
        return self.device.coil_gains

    @property
    def reference_snr_db(self) -> float:
        """The noise as the reference SNR (dB), whichever way the configuration stated it."""
        return float(20 * np.log10(reference_peak_v(self.tracker) / self.noise_std[0, 0]))

    def _device_profile(self) -> DeviceProfile:
        config = self.config
        if config.device_profile is not None:
            profile = DeviceProfile.load(config.device_profile, self.n_markers, self.layout.n_coils)
            profile.check_plausible(reference_peak_v(self.tracker), str(config.device_profile))
            return profile
        spread = spread_from_dict(config.device)  # a mapping from a configuration file, or already a DeviceSpread
        if spread.ideal:
            return DeviceProfile.nominal(self.n_markers, self.layout.n_coils)
        return DeviceProfile.draw(
            spread, np.random.default_rng(config.device_seed), self.n_markers, self.layout.n_coils
        )

    def marker_voltages(self, positions: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """Noise-free voltages (N, M, 32) V from marker positions (N, M, 3) m and unit axes (N, M, 3)."""
        return self.tracker.voltages(positions, axes)

    def marker_poses(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Marker positions (N, M, 3) m and unit axes (N, M, 3) from pose vectors (N, 32)."""
        return self.hand.marker_poses(pose)

    def voltages(
        self,
        pose: np.ndarray,
        rng: np.random.Generator | None = None,
        noise: bool = True,
        time_s: np.ndarray | None = None,
        drift_rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """Measured voltages (N, M, 32) V for pose vectors (N, 32) at times ``time_s`` (s; for the drift).

        Includes the unit's imperfections (maghand.forward.device; none on the
        ideal device) and, if ``noise``, white Gaussian noise of ``noise_std``
        drawn from ``rng`` (a fresh default_rng(0) if None), which also draws
        the excitation jitter; ``drift_rng`` draws the session's drift rates.
        """
        rng = rng if rng is not None else np.random.default_rng(0)
        positions, axes = self.marker_poses(pose)
        extra = None
        if self.config.objects:
            extra = object_signals(self.config.objects, self.tracker, self.hand, np.atleast_2d(pose), positions, axes)
        if self.device.ideal:  # the plain physics: the paper's sessions stay bit for bit the same
            v = self.marker_voltages(positions, axes)
            if extra is not None:
                v = v + extra.real
        else:
            v = self.device.measure(self.tracker, positions, axes, time_s, rng, drift_rng, extra=extra)
        if noise:
            v = v + self.noise_std * rng.standard_normal(v.shape)
        return v

    def session(
        self, protocol: str, n_frames: int, seed: int, chunk_frames: int | None = None, on_chunk=None, edge: str = "-y"
    ) -> Recording:
        """Simulate one recording session of ``protocol`` (motion, noise and ground truth from ``seed``).

        The motion is generated for a right hand entering from the -y edge and
        carried to this simulator's hand and the given entry ``edge`` by the
        grid symmetry (maghand.sim.symmetry); the physics is then simulated anew.
        ``chunk_frames`` splits the physics into chunks, calling
        ``on_chunk(frames_done_in_chunk)`` after each (for progress bars).
        """
        from maghand.sim.symmetry import condition, transform_pose

        rng = np.random.default_rng(seed)
        right = (
            self.hand
            if self.hand.side == "right"
            else HandModel("right", fingertip_mounting=self.hand.fingertip_mounting)
        )
        pose_true = generate(protocol, n_frames, rng, right, self.config.rate_hz)
        g = condition(self.hand.side, edge)
        if g.quarters or g.mirror:  # the identity is skipped so the paper's sessions stay bit-for-bit the same
            pose_true = transform_pose(pose_true, g)
        step = chunk_frames or max(n_frames, 1)
        volts = np.empty((n_frames, self.n_markers, self.layout.n_coils), dtype=np.float32)
        time = np.arange(n_frames) / self.config.rate_hz
        for start in range(0, n_frames, step):
            part = slice(start, start + step)
            volts[part] = self.voltages(
                pose_true[part], rng=rng, time_s=time[part], drift_rng=np.random.default_rng([seed, 1])
            )
            if on_chunk is not None:
                on_chunk(min(step, n_frames - start))
        pose, valid = self.config.ground_truth.observe(pose_true, rng)
        extras = {}
        if self.config.ground_truth.occlusion:
            leap_hidden, optitrack_lost = self.config.ground_truth.occlusion_losses(
                self.hand, pose_true, self.config.objects
            )
            valid &= ~(leap_hidden.any(axis=1) | optitrack_lost)
            pose[~valid] = np.nan
            extras = {"leap_fingers_hidden": leap_hidden, "optitrack_lost": optitrack_lost}
        attrs = {
            "marker_frequencies_hz": list(self.tracker.markers.frequencies_hz),
            "coil_pitch_m": self.layout.pitch,
            "coil_radius_m": self.layout.radius,
            "source": "simulator",
            "hand": self.hand.side,
            "seed": seed,
            "protocol": protocol,
            "entry_edge": edge,
            "rate_hz": self.config.rate_hz,
            "simulator_config": self.config.to_dict(),
        }
        leap_raw = to_leap_degrees(pose[:, FINGER_SLICE])  # NaN stays NaN where the frame is invalid
        return Recording(
            time,
            volts,
            pose,
            valid,
            pose_true=pose_true,
            attrs=attrs,
            extras={"finger_angles_leap_raw_deg": leap_raw, **extras},
        )

    def forward_model(self, nominal_device: bool = False):
        """The forward model (maghand.forward.ForwardModel) of this simulator's tracker, hand, unit and noise;
        with ``nominal_device`` the nominal unit (what an estimator that knows no calibration assumes)."""
        from maghand.forward.model import ForwardModel

        return ForwardModel(
            self.tracker, self.hand, None if nominal_device else self.device, float(self.noise_std[0, 0])
        )

    def with_changes(self, **changes) -> "Simulator":
        """A simulator with some configuration fields replaced."""
        return Simulator(replace(self.config, **changes))
