"""The forward model: a hand pose -> the 7 x 32 coil voltages of one tracker and unit, and their Jacobian.

One object holds everything the physics of a frame depends on: the tracker (coil array, excitation,
markers), the hand with an explicit side and size, the unit's gains (maghand.forward.device.DeviceProfile),
and the noise sigma per channel. The simulator, the classical fits, the refined estimator and the live
adapter all take their physics from here.

>>> from maghand.forward.model import ForwardModel
>>> from maghand.sim.simulator import Simulator
>>> pose = Simulator().session("paper", 2, seed=0).pose_true   # (2, 32): two poses of the paper's motion
>>> model = ForwardModel()                           # the paper's tracker, nominal unit, right hand, 40 dB
>>> model.voltages(pose).shape                       # V, noise-free
(2, 7, 32)
>>> volts, jac = model.jacobian(pose[0])             # V, and V per fit parameter
>>> volts.shape, jac.shape
((7, 32), (7, 32, 31))

The fit parameters are the palm position (3, m), a rotation vector applied on the left of the pose's own palm
orientation (3, rad, at zero) and the 25 finger angles (degrees): maghand.classical.posefit's parameters.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from maghand.forward import kernels
from maghand.forward.device import DeviceProfile, moment_response
from maghand.forward.hand import HandModel
from maghand.forward.kernels import GainArrays, HandArrays, LoopArrays
from maghand.forward.physics import MarkerSet, Tracker
from maghand.layout import CoilArray
from maghand.pose import POSE_SIZE

#: Reference pose of the noise calibration: 100 mm above the array centre, axis +z.
REFERENCE_POSITION_M = (0.0, 0.0, 0.100)


def reference_peak_v(tracker: Tracker) -> float:
    """Peak-coil amplitude (V) of the reference marker (median resonant frequency) at REFERENCE_POSITION_M, axis
    +z: the signal that an SNR in dB is stated against."""
    m = tracker.markers.n_markers
    pos = np.broadcast_to(REFERENCE_POSITION_M, (1, m, 3))
    axes = np.broadcast_to((0.0, 0.0, 1.0), (1, m, 3))
    peak = np.abs(tracker.voltages(pos, axes)[0]).max(axis=1)
    return float(peak[np.argsort(tracker.markers.frequencies_hz)[m // 2]])


def noise_sigma_v(tracker: Tracker, snr_db: float) -> float:
    """Noise sigma per channel (V) that gives the reference marker ``snr_db`` dB at the reference pose."""
    return reference_peak_v(tracker) / 10 ** (snr_db / 20)


@dataclass(frozen=True, init=False)
class ForwardModel:
    """Physics of one tracker, unit and hand.

    Attributes:
        tracker: coil array, excitation and markers (maghand.forward.physics.Tracker; None: the nominal one).
        hand: the kinematic hand, its side and size explicit (maghand.forward.hand.HandModel; None: the default
            right hand).
        device: the unit's coil and marker gains (None: nominal, all 1) and, with its ``quality_factor`` > 0, the
            resonance crosstalk and (``mutual_coupling``) first-order coupling, the in-phase reading through its
            ``phase_error_rad`` (:attr:`gain_arrays`); its background is removed from frames by
            :meth:`DeviceProfile.without_background`, not modelled here.
        noise_v: noise sigma per channel, V (None: 40 dB at the reference pose).
    """

    tracker: Tracker
    hand: HandModel
    device: DeviceProfile
    noise_v: float

    def __init__(
        self,
        tracker: Tracker | None = None,
        hand: HandModel | None = None,
        device: DeviceProfile | None = None,
        noise_v: float | None = None,
    ) -> None:
        tracker = Tracker() if tracker is None else tracker
        hand = HandModel() if hand is None else hand
        if hand.n_markers != tracker.markers.n_markers:
            raise ValueError(
                f"the hand has {hand.n_markers} marker sites but the tracker "
                f"{tracker.markers.n_markers} marker frequencies"
            )
        device = DeviceProfile.nominal(tracker.markers.n_markers, tracker.coils.n_coils) if device is None else device
        noise_v = noise_sigma_v(tracker, 40.0) if noise_v is None else noise_v
        if not (np.isfinite(noise_v) and noise_v > 0):
            raise ValueError(f"noise sigma must be a positive, finite voltage, got {noise_v!r} V")
        for name, value in (("tracker", tracker), ("hand", hand), ("device", device), ("noise_v", noise_v)):
            object.__setattr__(self, name, value)

    @property
    def n_markers(self) -> int:
        return self.tracker.markers.n_markers

    @property
    def n_coils(self) -> int:
        return self.tracker.coils.n_coils

    @property
    def side(self) -> str:
        return self.hand.side

    @cached_property
    def omega_gain(self) -> np.ndarray:
        """(M,) 2 pi f_i g(f_i) times the unit's marker gains: V per (T . T/A) of (B_ex . n)(b_j . n)."""
        return self.tracker.markers.omega * self.tracker.markers.gain * np.asarray(self.device.marker_gains, float)

    @classmethod
    def for_layout(
        cls,
        frequencies_hz,
        pitch_m: float,
        radius_m: float,
        side: str = "right",
        noise_v: float | None = None,
        device: DeviceProfile | None = None,
    ) -> "ForwardModel":
        """The nominal tracker with these marker frequencies (Hz) and coil pitch and radius (m): what a
        recording's or an exported run's attributes state."""
        tracker = Tracker(
            coils=CoilArray(pitch=float(pitch_m), radius=float(radius_m)),
            markers=MarkerSet(frequencies_hz=tuple(float(f) for f in frequencies_hz)),
        )
        return cls(tracker, HandModel(side=side), device, noise_v)

    def with_hand(self, hand: HandModel) -> "ForwardModel":
        return replace(self, hand=hand)

    def with_device(self, device: DeviceProfile | None) -> "ForwardModel":
        """This model told another unit (None: the nominal one); the hand's and the tracker's compiled arrays
        carried over, so that a profile refitted while tracking (applied every frame) costs only its gains."""
        if device is None:
            device = DeviceProfile.nominal(self.n_markers, self.n_coils)
        out = replace(self, device=device)
        for name in ("hand_arrays", "loop_arrays"):  # cached_property values: the same hand and tracker
            if name in self.__dict__:
                out.__dict__[name] = self.__dict__[name]
        return out

    @cached_property
    def hand_arrays(self) -> HandArrays:
        """The hand as the compiled kernels take it (maghand.forward.kernels.HandArrays)."""
        hand = self.hand
        sites = hand.marker_sites
        finger = np.array([-1 if s.finger is None else s.finger for s in sites], dtype=np.int64)
        segment = np.array([s.segment for s in sites], dtype=np.int64)
        offset = np.array([s.offset for s in sites], dtype=float)
        axis = np.array([s.axis for s in sites], dtype=float)
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        rest = Rotation.from_euler("ZXY", np.radians(hand.rest_zxy_deg)).as_matrix()
        return HandArrays(
            rest=np.ascontiguousarray(rest),
            bases=np.asarray(hand.finger_bases, float),
            bones=np.asarray(hand.bone_lengths, float),
            mirror_x=1.0 if hand.side == "right" else -1.0,
            site_finger=finger,
            site_segment=segment,
            site_offset=offset,
            site_axis=axis,
        )

    @cached_property
    def loop_arrays(self) -> LoopArrays:
        """The tracker's loops as the compiled kernels take them, each loop's channel 0 (excitation) or 1 + its
        pickup coil (maghand.forward.kernels.LoopArrays)."""
        centres, radii, currents = self.tracker.loop_rows
        n_ex = len(self.tracker.excitation.radii)
        per_coil = (len(radii) - n_ex) // self.n_coils
        channel = np.r_[np.zeros(n_ex, dtype=np.int64), 1 + np.repeat(np.arange(self.n_coils), per_coil)]
        return LoopArrays(
            centres=np.ascontiguousarray(centres, float),
            radii=np.asarray(radii, float),
            currents=np.asarray(currents, float),
            channel=channel.astype(np.int64),
        )

    @cached_property
    def gain_arrays(self) -> GainArrays:
        """The marker and coil gains as the compiled kernels take them (maghand.forward.kernels.GainArrays).

        With the unit's ``quality_factor`` > 0 also the weights of DeviceProfile.signals' crosstalk and coupling
        in the in-phase reading ``Re(S exp(-j phase_error))``: X_ki = w_k G_i Re(R_ki e^-jphi) and
        Y_ki = w_k G_k G_i Im(R_ki e^-jphi) (i != k), with R the moment response (device.moment_response),
        w the angular frequencies and G the markers' moment gains (A m^2 / T); with Q = 0 none (the in-phase
        signal of the plain physics, the phase error not modelled: as before).
        """
        device = self.device
        empty = np.zeros((0, 0))
        crosstalk, coupling = empty, empty
        if device.quality_factor:
            markers = self.tracker.markers
            moment_gain = markers.gain * np.asarray(device.marker_gains, float)
            rotated = moment_response(markers.frequencies_hz, device.quality_factor) * np.exp(
                -1j * device.phase_error_rad
            )
            crosstalk = markers.omega[:, None] * moment_gain[None, :] * rotated.real
            if device.mutual_coupling:
                coupling = markers.omega[:, None] * np.outer(moment_gain, moment_gain) * rotated.imag
                np.fill_diagonal(coupling, 0.0)
        return GainArrays(
            omega_gain=np.ascontiguousarray(self.omega_gain),
            coil_gains=np.ascontiguousarray(self.device.coil_gains, dtype=float),
            crosstalk=np.ascontiguousarray(crosstalk),
            coupling=np.ascontiguousarray(coupling),
        )

    def voltages(self, pose: np.ndarray) -> np.ndarray:
        """Noise-free voltages (N, M, 32) V of pose vectors (N, 32) (compiled)."""
        pose = np.ascontiguousarray(np.atleast_2d(np.asarray(pose, dtype=float)))
        if pose.shape[-1] != POSE_SIZE:
            raise ValueError(f"pose vectors must have {POSE_SIZE} values, got shape {pose.shape}")
        return kernels.batch_voltages(pose, self.hand_arrays, self.loop_arrays, self.gain_arrays)

    def jacobian(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Voltages (M, 32) V of one pose (32,) and their derivatives (M, 32, 31) in the fit parameters
        (V/m, V/rad, V/degree), from the markers' 5-DOF Jacobian times the hand's kinematic Jacobian."""
        pose = np.ascontiguousarray(np.asarray(pose, dtype=float))
        return kernels.pose_voltages(pose, self.hand_arrays, self.loop_arrays, self.gain_arrays, True)

    def reference_voltages(self, pose: np.ndarray) -> np.ndarray:
        """The same voltages (N, M, 32) V by the numpy route (HandModel.forward and Tracker.fields): the tested
        reference of the compiled kinematics and assembly (the loop field is the one compiled kernel, tested
        against magpylib); the plain physics only (a unit's crosstalk and coupling are DeviceProfile.signals')."""
        positions, axes = self.hand.marker_poses(pose)
        n, m = positions.shape[:2]
        b_ex, b = self.tracker.fields(positions.reshape(-1, 3))
        along_ex = np.sum(b_ex * axes.reshape(-1, 3), axis=1)
        along_pick = np.einsum("kjc,kc->kj", b, axes.reshape(-1, 3))
        volts = (along_ex[:, None] * along_pick).reshape(n, m, -1)
        return volts * self.omega_gain[None, :, None] * np.asarray(self.device.coil_gains)[None, None, :]


def forward_of(source=None) -> ForwardModel:
    """The forward model of ``source``: a ForwardModel itself, anything with a ``forward_model()`` (a
    maghand.sim.Simulator: its tracker, hand, unit and noise), or None for the nominal tracker and right hand."""
    if source is None:
        return ForwardModel()
    if isinstance(source, ForwardModel):
        return source
    return source.forward_model()
