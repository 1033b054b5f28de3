"""Conductive and ferromagnetic objects near the tracker: what a held cup, a ring or a steel table does to the fields.

Every object answers the AC field at each marker frequency f with an induced
field of its own (eddy currents, magnetisation), in closed form:

- **sphere** (radius a, conductivity sigma, relative permeability mu_r) in a
  uniform field B: an induced dipole m = alpha B with
  alpha = 2 pi a^3 chi / mu0 (A m^2 / T) and
  chi = ((2 mu_r + 1) P - x^2) / ((mu_r - 1) P + x^2), P = 1 - x cot x,
  x = k a, k^2 = -j omega mu0 mu_r sigma (Wait 1951; Landau & Lifshitz,
  Electrodynamics of Continuous Media, sect. 59). Limits: chi = 2 (mu_r - 1) /
  (mu_r + 2) without conduction (a ferrite), chi -> -1 for a perfect
  conductor, chi = -j omega mu0 sigma a^2 / 15 at low frequency (mu_r = 1).
  Outside a sphere in a uniform field this dipole is the exact field; the
  applied field is taken at the centre (first order in a / distance).
- **ring** (a thin closed loop of radius R of wire of radius w around a finger):
  the loop's EMF drives a current through its impedance
  Z = R_ac + j omega L, L = mu0 R (ln(8R/w) - 2), R_ac with the skin depth:
  m = kappa (B . n) n, kappa = -j omega pi^2 R^4 / Z (A m^2 / T).
- **plate** (a half-space parallel to the array, below it): the image method,
  each loop mirrored in the plate's surface with the quasi-static reflection
  factor R = (mu_r lam - u) / (mu_r lam + u), u^2 = lam^2 + j omega mu0 mu_r sigma,
  at the spatial frequency lam = 1 / (2 d) of an array at height d above it
  (R -> -1 for a good conductor, +1 for a permeable non-conductor, 0 for plastic).

An object changes three things (first order in each object; objects do not
act on each other): the excitation field that drives each marker, the field
each pickup coil sees from a marker (by reciprocity, the coil's own field at
the marker with the object present), and the pickup voltage directly (the
excitation's field on the object, seen by the coil). The last is the largest
and sits in the demodulator's quadrature except for the object's losses; an
object that was there when the background was measured (``in_background``,
say a steel table) has it subtracted. Phases are stated in the frame of
maghand.forward.device: the ideal marker signal is real, a flux Phi through a
coil driven directly by the excitation reads j omega Phi.

Objects move with the palm (``anchor="palm"``: position in the palm frame),
with a finger's proximal segment (the ring), or stay put (``anchor="array"``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from magpylib.func import dipole_field
from scipy.spatial.transform import Rotation

from maghand.pose import PALM_POSITION_SLICE, PALM_QUATERNION_SLICE
from maghand.forward.kernels import MU0
from maghand.forward.physics import ExcitationCoil, Tracker


@dataclass(frozen=True)
class Material:
    """Conductivity (S/m) and relative permeability (-) at the markers' frequencies and weak fields."""

    conductivity_s_per_m: float
    relative_permeability: float = 1.0


#: Typical room-temperature values (CRC Handbook); steel: mild steel at weak fields (mu_r 100-1000 in practice).
MATERIALS = {
    "plastic": Material(0.0, 1.0),
    "aluminium": Material(3.5e7, 1.0),
    "copper": Material(5.8e7, 1.0),
    "gold": Material(4.1e7, 1.0),
    "stainless": Material(1.4e6, 1.0),  # austenitic (304): conductive, not magnetic
    "steel": Material(6.0e6, 100.0),  # mild steel: conductive and magnetic
    "ferrite": Material(0.0, 1000.0),  # MnZn ferrite: magnetic, an insulator at these frequencies
}


def material(name: str) -> Material:
    try:
        return MATERIALS[name]
    except KeyError:
        raise ValueError(f"unknown material {name!r}; expected one of {sorted(MATERIALS)}") from None


def skin_depth(mat: Material, frequency_hz) -> np.ndarray:
    """Skin depth delta = sqrt(2 / (omega mu0 mu_r sigma)) (m); infinite without conduction."""
    omega = 2 * np.pi * np.asarray(frequency_hz, dtype=float)
    with np.errstate(divide="ignore"):
        return np.sqrt(2.0 / (omega * MU0 * mat.relative_permeability * mat.conductivity_s_per_m))


def sphere_chi(radius_m: float, mat: Material, frequency_hz) -> np.ndarray:
    """Complex response chi (F,) of a sphere: induced moment m = 2 pi a^3 chi B / mu0 (the module docstring)."""
    omega = 2 * np.pi * np.asarray(frequency_hz, dtype=float)
    mu_r = mat.relative_permeability
    x = radius_m * np.sqrt(-1j * omega * MU0 * mu_r * mat.conductivity_s_per_m)
    small = np.abs(x) < 0.05
    xs = np.where(small, 1.0, x)  # placeholder where the series is used
    # p = P / x^2 = (1 - x cot x) / x^2; its Taylor series near 0 avoids 0/0. 1 / tan is stable for large
    # imaginary parts (cos / sin overflow), which a good conductor reaches (|x| of hundreds).
    p = np.where(small, 1 / 3 + x**2 / 45 + 2 * x**4 / 945, (1 - xs / np.tan(xs)) / xs**2)
    return ((2 * mu_r + 1) * p - 1) / ((mu_r - 1) * p + 1)


def sphere_polarizability(radius_m: float, mat: Material, frequency_hz) -> np.ndarray:
    """alpha (F,) in A m^2 / T: a sphere's induced moment per unit applied field."""
    return 2 * np.pi * radius_m**3 * sphere_chi(radius_m, mat, frequency_hz) / MU0


def ring_impedance(radius_m: float, wire_radius_m: float, mat: Material, frequency_hz) -> np.ndarray:
    """Z = R_ac + j omega L (F,) ohm of a closed thin loop; the current flows in a skin layer delta deep."""
    omega = 2 * np.pi * np.asarray(frequency_hz, dtype=float)
    inductance = MU0 * radius_m * (np.log(8 * radius_m / wire_radius_m) - 2.0)  # skin-effect (external) inductance
    depth = np.minimum(skin_depth(mat, frequency_hz), wire_radius_m)
    area = np.pi * (wire_radius_m**2 - (wire_radius_m - depth) ** 2)
    with np.errstate(divide="ignore"):
        resistance = 2 * np.pi * radius_m / (mat.conductivity_s_per_m * area)
    return resistance + 1j * omega * inductance


def ring_polarizability(radius_m: float, wire_radius_m: float, mat: Material, frequency_hz) -> np.ndarray:
    """kappa (F,) in A m^2 / T: a ring's moment per unit field along its axis, m = kappa (B . n) n."""
    omega = 2 * np.pi * np.asarray(frequency_hz, dtype=float)
    z = ring_impedance(radius_m, wire_radius_m, mat, frequency_hz)
    return np.where(np.isfinite(z), -1j * omega * np.pi**2 * radius_m**4 / z, 0.0)


def plate_reflection(distance_m: float, mat: Material, frequency_hz) -> np.ndarray:
    """Image factor R (F,) of a half-space ``distance_m`` (m) below the array, at lam = 1 / (2 d)."""
    omega = 2 * np.pi * np.asarray(frequency_hz, dtype=float)
    lam = 1.0 / (2.0 * distance_m)
    mu_r = mat.relative_permeability
    u = np.sqrt(lam**2 + 1j * omega * MU0 * mu_r * mat.conductivity_s_per_m)
    return (mu_r * lam - u) / (mu_r * lam + u)


@dataclass(frozen=True)
class Sphere:
    """A solid (or thick-walled: the field does not see inside a skin depth) sphere.

    Attributes:
        radius_m: m. material: a key of MATERIALS.
        position_m: centre, m, in the array frame (``anchor="array"``) or the palm frame (``anchor="palm"``).
        anchor: "array" (stays put) or "palm" (held: moves with the palm).
        in_background: True if it was there when the background was measured (its direct term is subtracted).
    """

    radius_m: float
    material: str
    position_m: tuple[float, float, float]
    anchor: str = "array"
    in_background: bool = False
    kind: str = "sphere"


#: Where a held object sits in the palm frame: under the palm, towards the fingers (m), clear of the palm's skin (m).
HELD_Y_M, HELD_GAP_M = 0.05, 0.015


def held_sphere(radius_m: float, material: str) -> Sphere:
    """A cup or mug of ``radius_m`` (m) held under the palm: it moves with the hand."""
    return Sphere(radius_m, material, (0.0, HELD_Y_M, -(radius_m + HELD_GAP_M)), "palm")


@dataclass(frozen=True)
class Ring:
    """A ring on a finger's proximal segment, ``fraction`` of the way from the knuckle; axis along the bone.

    Attributes:
        radius_m: loop radius, m. wire_radius_m: radius of the band's cross-section, m.
        finger: index into maghand.pose.FINGERS (3: the ring finger).
    """

    radius_m: float = 0.009
    wire_radius_m: float = 0.001
    material: str = "gold"
    finger: int = 3
    fraction: float = 0.35
    in_background: bool = False
    kind: str = "ring"


@dataclass(frozen=True)
class Plate:
    """A large plate (a half-space for the fields: thicker than a skin depth) ``distance_m`` below the array plane.

    A fixed plate (a table) is normally there when the background is measured: ``in_background`` True.
    """

    distance_m: float
    material: str = "aluminium"
    in_background: bool = True
    kind: str = "plate"


KINDS = {"sphere": Sphere, "ring": Ring, "plate": Plate}


def object_from_dict(d) -> Sphere | Ring | Plate:
    """An object from its configuration mapping (``kind`` names the type), or the object itself."""
    if isinstance(d, (Sphere, Ring, Plate)):
        return d
    d = dict(d)
    kind = d.get("kind")
    if kind not in KINDS:
        raise ValueError(f"object kind {kind!r} unknown; expected one of {sorted(KINDS)}")
    value = KINDS[kind](**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
    material(value.material)  # a clear error now, not at the first frame
    return value


def object_to_dict(obj) -> dict:
    return asdict(obj)


def _placement(obj, hand, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Centre (N, 3) m in the array frame and, for a ring, its unit axis (N, 3)."""
    n = pose.shape[0]
    if isinstance(obj, Ring):
        joints = hand.forward(pose)["joints"][:, obj.finger]  # (N, 4, 3): knuckle, two joints, tip
        bone = joints[:, 1] - joints[:, 0]
        return joints[:, 0] + obj.fraction * bone, bone / np.linalg.norm(bone, axis=1, keepdims=True)
    if obj.anchor == "palm":
        rot = Rotation.from_quat(pose[:, PALM_QUATERNION_SLICE])
        return pose[:, PALM_POSITION_SLICE] + rot.apply(np.asarray(obj.position_m, dtype=float)), None
    if obj.anchor != "array":
        raise ValueError(f"object anchor {obj.anchor!r} unknown; expected 'array' or 'palm'")
    return np.broadcast_to(np.asarray(obj.position_m, dtype=float), (n, 3)), None


def dipole_terms(obj, tracker: Tracker, hand, pose, positions, axes):
    """Geometric drive (N, M), pickup (N, M, 32) and direct flux (N, 32) of a point-dipole object for a unit
    response, and its response per marker frequency (M,) complex, A m^2 / T."""
    n, m = positions.shape[:2]
    centre, ring_axis = _placement(obj, hand, pose)
    b_ex, b_coil = tracker.fields(centre)  # (N, 3) T, (N, 32, 3) T/A
    if ring_axis is not None:  # only the field along the ring's axis drives it; its moment lies along the axis
        b_ex = np.sum(b_ex * ring_axis, -1, keepdims=True) * ring_axis
        b_coil = np.einsum("njc,nc->nj", b_coil, ring_axis)[..., None] * ring_axis[:, None, :]
        mat = material(obj.material)
        response = ring_polarizability(obj.radius_m, obj.wire_radius_m, mat, tracker.markers.frequencies_hz)
    else:
        response = sphere_polarizability(obj.radius_m, material(obj.material), tracker.markers.frequencies_hz)
    # Unit-response moments (the applied field itself, T, standing in for A m^2) and their fields at the markers:
    # a dipole's field is linear in its moment, so the response factor is applied afterwards, per frequency.
    src = np.broadcast_to(centre[:, None, :], (n, m, 3)).reshape(-1, 3)
    drive = dipole_field("B", positions.reshape(-1, 3), np.repeat(b_ex, m, axis=0), positions=src)
    drive = np.sum(drive.reshape(n, m, 3) * axes, -1)
    obs = np.broadcast_to(positions[:, :, None, :], (n, m, 32, 3)).reshape(-1, 3)
    moments = np.broadcast_to(b_coil[:, None], (n, m, 32, 3)).reshape(-1, 3)
    src = np.broadcast_to(centre[:, None, None, :], (n, m, 32, 3)).reshape(-1, 3)
    pickup = dipole_field("B", obs, moments, positions=src).reshape(n, m, 32, 3)
    pickup = np.einsum("nmjc,nmc->nmj", pickup, axes)
    direct = np.einsum("nc,njc->nj", b_ex, b_coil)  # flux of the unit moment through coil j
    return drive, pickup, direct, response


def plate_terms(obj: Plate, tracker: Tracker, positions, axes):
    """Image-loop drive (N, M), pickup (N, M, 32) and direct flux (32,) for R = 1, and R per marker frequency."""
    n, m = positions.shape[:2]
    z_plate = -obj.distance_m
    ex = tracker.excitation
    image = ExcitationCoil(ex.radii, tuple(2 * z_plate - h for h in ex.heights), ex.ampere_turns)
    drive = np.sum(image.field(positions, tracker.kernel) * axes, -1)
    # A coil's image lies 2 d below it with the same orientation: its field at p is the coil's own at p + 2d z.
    image_field = tracker.coil_field_per_ampere(positions.reshape(-1, 3) - (0.0, 0.0, 2 * z_plate))
    pickup = np.einsum("nmjc,nmc->nmj", image_field.reshape(n, m, 32, 3), axes)
    direct = (
        Tracker(tracker.coils, image, tracker.markers, tracker.kernel).feedthrough_voltages()[0]
        / tracker.markers.omega[0]
    )
    reflection = plate_reflection(obj.distance_m, material(obj.material), tracker.markers.frequencies_hz)
    return drive, pickup, np.broadcast_to(direct, (n, 32)), reflection


def clearance(objects, hand, pose: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Smallest distance (N,) m from any marker to the surface of any sphere or plate (inf without them);
    negative where a marker would be inside one (a configuration the physics cannot hold)."""
    out = np.full(positions.shape[0], np.inf)
    for obj in map(object_from_dict, objects):
        if isinstance(obj, Plate):
            out = np.minimum(out, positions[..., 2].min(axis=1) + obj.distance_m)
        elif isinstance(obj, Sphere):
            centre, _ = _placement(obj, hand, np.atleast_2d(pose))
            gap = np.linalg.norm(positions - centre[:, None], axis=-1).min(axis=1) - obj.radius_m
            out = np.minimum(out, gap)
    return out


def object_signals(
    objects, tracker: Tracker, hand, pose: np.ndarray, positions: np.ndarray, axes: np.ndarray
) -> np.ndarray:
    """The change (N, M, 32) V, complex, that ``objects`` make to every channel's signal (ideal device).

    Args:
        objects: Sphere, Ring and Plate objects (or their mappings).
        hand: the hand model (places rings and held objects); pose: pose vectors (N, 32).
        positions, axes: the markers' positions (N, M, 3) m and unit axes (N, M, 3) for ``pose``.
    """
    positions, axes = np.asarray(positions, dtype=float), np.asarray(axes, dtype=float)
    n, m = positions.shape[:2]
    markers = tracker.markers
    b_ex, b_coil = tracker.fields(positions.reshape(-1, 3))
    drive0 = np.sum(b_ex.reshape(n, m, 3) * axes, -1)  # (N, M) T
    pickup0 = np.einsum("nmjc,nmc->nmj", b_coil.reshape(n, m, 32, 3), axes)  # (N, M, 32) T/A
    drive, pickup = drive0.astype(complex), pickup0.astype(complex)
    direct = np.zeros((n, m, 32), dtype=complex)
    for obj in map(object_from_dict, objects):
        if isinstance(obj, Plate):
            d, p, flux, factor = plate_terms(obj, tracker, positions, axes)
        else:
            d, p, flux, factor = dipole_terms(obj, tracker, hand, pose, positions, axes)
        drive = drive + factor * d
        pickup = pickup + factor[:, None] * p
        if not obj.in_background:
            direct = direct + 1j * (markers.omega * factor)[:, None] * flux[:, None, :]
    scale = (markers.omega * markers.gain)[:, None]
    return scale * (drive[..., None] * pickup - drive0[..., None] * pickup0) + direct
