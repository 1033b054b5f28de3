"""Compiled kernels of the forward model: loop fields with their gradients, hand kinematics with its Jacobian.

Written by hand and compiled with numba because the refined estimator needs voltages *and* their Jacobian
(7 x 32 x 31) for one frame several times per frame at 120-240 frames/s: the numpy route (maghand.forward.physics
and maghand.forward.hand, kept as the tested reference) costs 0.1-0.3 ms of Python overhead per call before any
arithmetic, and central differences of the whole chain need 63 of them. Everything here is analytic:

- Loop field B and its gradient dB_i/dx_j of a circular loop: the closed form (written out in
  :func:`maghand.forward.physics.loop_field`, which calls :func:`loop_fields` here: the project's one loop field)
  and its derivatives in rho and z (dK/dm = (E - (1-m) K) / (2m(1-m)), dE/dm = (E - K) / (2m)); dB_rho/dz and
  dB_rho/drho follow from curl B = 0 and div B = 0. The complete elliptic integrals by the arithmetic-geometric
  mean (full double precision in 4-6 steps; numba cannot call scipy.special).
- The arrays of a hand, a tracker's loops and a unit's gains travel as the NamedTuples :class:`HandArrays`,
  :class:`LoopArrays` and :class:`GainArrays` (maghand.forward.model.ForwardModel builds them once).
- A unit with a quality factor (maghand.forward.device): the resonance crosstalk and first-order mutual coupling
  of DeviceProfile.signals in the in-phase reading (:func:`mixed_voltages`), weights from ForwardModel.gain_arrays;
  the coupling's marker-to-marker dipole term (:func:`dipole_coupling`) differentiated by the product rule.
- Marker positions and axes of the kinematic hand (maghand.forward.hand.HandModel) with rotation matrices, and
  their derivatives: a joint of unit axis w at centre c moves a point p by w x (p - c) and turns an axis n by
  w x n per radian.

- A flag passed from one compiled function to another is written ``bool(True)``, not ``True``: numba compiles a
  specialisation per literal constant (``Literal[bool](True)``), and the voltage kernels were compiled three times
  each (from Python, from the fit, from the batch); on a fresh clone tests/test_refined.py's first run took 59 s
  of CPU, 44 s with ``bool(...)``, which makes the argument a plain runtime bool.

Units: m, T, A, V, rad; finger angles in degrees (the pose vector's unit), so their derivatives are per degree.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from maghand.pose import (
    FINGER_START,
    JOINTS_PER_FINGER,
    N_PARAMS,
    PALM_POSITION_SLICE,
    PALM_QUATERNION_SLICE,
    PARAM_FINGER_START,
)

MU0 = 4e-7 * np.pi  # T m / A (magpylib's value to 1e-10)
DEG = math.pi / 180.0


class HandArrays(NamedTuple):
    """The kinematic hand (maghand.forward.hand.HandModel) as the kernels take it.

    Attributes:
        rest: (5, 3, 3) rest orientation of each proximal segment (palm frame, right-hand geometry).
        bases: (5, 3) proximal joint centres, m; bones: (5, 3) segment lengths, m.
        mirror_x: 1.0 for a right hand, -1.0 for a left (x -> -x in the palm frame).
        site_finger: (M,) finger of each marker, -1 for the palm; site_segment: (M,) 0-2.
        site_offset: (M, 3) m and site_axis: (M, 3) unit, in the segment (or palm) frame.
    """

    rest: np.ndarray
    bases: np.ndarray
    bones: np.ndarray
    mirror_x: float
    site_finger: np.ndarray
    site_segment: np.ndarray
    site_offset: np.ndarray
    site_axis: np.ndarray


class LoopArrays(NamedTuple):
    """Every circular loop of a tracker as the kernels take it (loops lie in planes z = const, axis +z).

    Attributes:
        centres: (L, 3) loop centres, m.
        radii, currents: (L,) m and A (ampere-turns; 1 A per turn for a pickup coil: fields per ampere).
        channel: (L,) int, the channel each loop adds to (0: excitation, 1..32: the pickup coils).
    """

    centres: np.ndarray
    radii: np.ndarray
    currents: np.ndarray
    channel: np.ndarray


class GainArrays(NamedTuple):
    """The gains that scale a marker's coupling into voltages.

    Attributes:
        omega_gain: (M,) 2 pi f_i g(f_i) times the unit's marker gains, V per (T . T/A).
        coil_gains: (32,) the unit's coil gains.
        crosstalk: (M, M) X_ki, V per (T . T/A): the in-phase weight of marker i's (B_ex . n_i)(b_j . n_i) in
            channel k through i's resonance curve at f_k (maghand.forward.device.moment_response); (0, 0): none
            (each channel its own marker's, ``omega_gain``).
        coupling: (M, M) Y_ki, V per (T . T/A . T / (A m^2)): the in-phase weight of the first-order mutual
            coupling, marker k's dipole driving marker i at f_k; (0, 0): none.
    """

    omega_gain: np.ndarray
    coil_gains: np.ndarray
    crosstalk: np.ndarray
    coupling: np.ndarray


@njit(cache=True)
def ellip_ke(m: float) -> tuple[float, float]:
    """Complete elliptic integrals K(m), E(m) (parameter m = k^2, 0 <= m < 1) by the AGM."""
    a = 1.0
    b = math.sqrt(1.0 - m)
    total = 0.5 * m  # sum of 2^(n-1) c_n^2, from c_0^2 = m
    weight = 1.0
    for _ in range(40):
        c = 0.5 * (a - b)
        a, b = 0.5 * (a + b), math.sqrt(a * b)
        total += weight * c * c
        weight *= 2.0
        if abs(c) < 1e-9 * a:  # quadratic convergence: the next difference is below 1e-18 a
            break
    k = math.pi / (2.0 * a)
    return k, k * (1.0 - total)


@njit(cache=True)
def _add_loop(x, y, z, a, current, b, g, with_gradient=True):
    """Add to b (3,) T and, if ``with_gradient``, to g (3, 3) T/m the field and gradient g[i, j] = dB_i/dx_j of
    one loop (radius a m, current A, in the plane z = 0 about the origin) at the point (x, y, z) m relative to
    its centre."""
    rho2 = x * x + y * y
    rho = math.sqrt(rho2)
    if rho < 1e-4 * a:  # on the axis: B_rho / rho and dB_z/dz from the axial closed form
        d2 = a * a + z * z
        bz = MU0 * current * a * a / (2.0 * d2**1.5)
        dbz_dz = -3.0 * MU0 * current * a * a * z / (2.0 * d2**2.5)
        u = -0.5 * dbz_dz
        du_dz = 3.0 * MU0 * current * a * a * (d2 - 5.0 * z * z) / (4.0 * d2**3.5)  # -d2Bz/dz2 / 2
        b[0] += u * x
        b[1] += u * y
        b[2] += bz
        if not with_gradient:
            return
        g[0, 0] += u
        g[1, 1] += u
        g[2, 2] += dbz_dz
        g[0, 2] += x * du_dz
        g[2, 0] += x * du_dz
        g[1, 2] += y * du_dz
        g[2, 1] += y * du_dz
        return
    r2 = rho2 + z * z
    alpha2 = a * a + r2 - 2.0 * a * rho
    beta2 = a * a + r2 + 2.0 * a * rho
    beta = math.sqrt(beta2)
    m = 1.0 - alpha2 / beta2
    k, e = ellip_ke(m)
    c = MU0 * current / math.pi
    num = (a * a - r2) * e + alpha2 * k
    den = 2.0 * alpha2 * beta
    bz = c * num / den
    u = c * z * ((a * a + r2) * e - alpha2 * k) / (den * rho2)  # B_rho / rho
    b[0] += u * x
    b[1] += u * y
    b[2] += bz
    if not with_gradient:
        return
    dk = (e - (1.0 - m) * k) / (2.0 * m * (1.0 - m))
    de = (e - k) / (2.0 * m)
    dbz = np.empty(2)
    for v in range(2):  # v = 0: d/drho, 1: d/dz
        dr2 = 2.0 * rho if v == 0 else 2.0 * z
        dalpha2 = dr2 - 2.0 * a if v == 0 else dr2
        dbeta2 = dr2 + 2.0 * a if v == 0 else dr2
        dm = -(dalpha2 * beta2 - alpha2 * dbeta2) / (beta2 * beta2)
        dnum = -dr2 * e + (a * a - r2) * de * dm + dalpha2 * k + alpha2 * dk * dm
        dden = 2.0 * dalpha2 * beta + alpha2 * dbeta2 / beta
        dbz[v] = c * (dnum * den - num * dden) / (den * den)
    dbrho_drho = -dbz[1] - u  # div B = 0
    w = (dbrho_drho - u) / rho2
    g[0, 0] += u + x * x * w
    g[1, 1] += u + y * y * w
    g[0, 1] += x * y * w
    g[1, 0] += x * y * w
    gxz = x / rho * dbz[0]  # dB_rho/dz = dB_z/drho (curl B = 0)
    gyz = y / rho * dbz[0]
    g[0, 2] += gxz
    g[2, 0] += gxz
    g[1, 2] += gyz
    g[2, 1] += gyz
    g[2, 2] += dbz[1]


@njit(cache=True)
def loop_fields(observers, radii, currents):
    """Fields B (K, 3) T of circular loops (radius m, current A, each (K,)) in the plane z = 0 about the origin, at
    observers (K, 3) m relative to each loop's centre: :func:`_add_loop` without the gradient (the closed form of
    :func:`maghand.forward.physics.loop_field`)."""
    b = np.zeros((observers.shape[0], 3))
    unused = np.empty((3, 3))
    for p in range(observers.shape[0]):
        _add_loop(observers[p, 0], observers[p, 1], observers[p, 2], radii[p], currents[p], b[p], unused, bool(False))
    return b


@njit(cache=True)
def channel_fields(points, loops, n_channels):
    """Fields B (K, C, 3) T and gradients G (K, C, 3, 3) T/m at points (K, 3) m of the loops (:class:`LoopArrays`,
    L of them) summed per channel."""
    centres, radii, currents, channel = loops
    k_points = points.shape[0]
    b = np.zeros((k_points, n_channels, 3))
    g = np.zeros((k_points, n_channels, 3, 3))
    for p in range(k_points):
        for loop in range(centres.shape[0]):
            _add_loop(
                points[p, 0] - centres[loop, 0],
                points[p, 1] - centres[loop, 1],
                points[p, 2] - centres[loop, 2],
                radii[loop],
                currents[loop],
                b[p, channel[loop]],
                g[p, channel[loop]],
                bool(True),
            )
    return b, g


@njit(cache=True)
def _rot_x(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@njit(cache=True)
def _rot_y(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@njit(cache=True)
def _rot_z(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@njit(cache=True)
def _mm(a, b):
    """3 x 3 matrix product, written out (numba's @ calls BLAS, whose overhead dwarfs 27 multiplications)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


@njit(cache=True)
def quaternion_matrix(q):
    """Rotation matrix (3, 3) of a quaternion x, y, z, w (normalised here)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    x, y, z, w = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@njit(cache=True)
def hand_markers(pose, hand):
    """Marker positions (M, 3) m and unit axes (M, 3) of one pose (32,) of the hand (:class:`HandArrays`), with
    their derivatives (M, 3, 31) in the fit parameters (palm position m, left rotation vector rad at zero, finger
    angles degrees)."""
    rest, bases, bones, mirror_x, site_finger, site_segment, site_offset, site_axis = hand
    n_markers = site_finger.shape[0]
    palm = quaternion_matrix(pose[PALM_QUATERNION_SLICE])
    t = pose[PALM_POSITION_SLICE]
    # Per finger: segment rotations (3 of 3x3), joint centres (3), joint axes (5) in the palm frame.
    seg_rot = np.empty((5, 3, 3, 3))
    seg_origin = np.empty((5, 3, 3))
    axes_w = np.empty((5, 5, 3))
    centre_of = np.empty((5, 5, 3))
    for f in range(5):
        first = FINGER_START + JOINTS_PER_FINGER * f
        flex = pose[first] * DEG
        abd = pose[first + 1] * DEG
        twist = pose[first + 2] * DEG
        flex2 = pose[first + 3] * DEG
        flex3 = pose[first + 4] * DEG
        r_abd = _mm(rest[f], _rot_z(abd))
        r_flex = _mm(r_abd, _rot_x(-flex))
        prox = _mm(r_flex, _rot_y(twist))
        inter = _mm(prox, _rot_x(-flex2))
        dist = _mm(inter, _rot_x(-flex3))
        seg_rot[f, 0], seg_rot[f, 1], seg_rot[f, 2] = prox, inter, dist
        seg_origin[f, 0] = bases[f]
        seg_origin[f, 1] = bases[f] + bones[f, 0] * prox[:, 1]
        seg_origin[f, 2] = seg_origin[f, 1] + bones[f, 1] * inter[:, 1]
        axes_w[f, 0] = -r_abd[:, 0]  # flexion turns about -x of the frame after abduction
        axes_w[f, 1] = rest[f][:, 2]  # abduction about the rest frame's +z
        axes_w[f, 2] = prox[:, 1]  # twist about the bone
        axes_w[f, 3] = -prox[:, 0]
        axes_w[f, 4] = -inter[:, 0]
        for j in range(3):
            centre_of[f, j] = bases[f]
        centre_of[f, 3] = seg_origin[f, 1]
        centre_of[f, 4] = seg_origin[f, 2]
    pos = np.empty((n_markers, 3))
    axis = np.empty((n_markers, 3))
    d_pos = np.zeros((n_markers, 3, N_PARAMS))
    d_axis = np.zeros((n_markers, 3, N_PARAMS))
    p_local = np.empty(3)
    n_local = np.empty(3)
    for i in range(n_markers):  # written out with scalars: the temporaries of small-array code cost more here
        f = site_finger[i]
        if f < 0:
            for c in range(3):
                p_local[c] = site_offset[i, c]
                n_local[c] = site_axis[i, c]
        else:
            s = site_segment[i]
            rot = seg_rot[f, s]
            for c in range(3):
                p_local[c] = (
                    seg_origin[f, s, c]
                    + rot[c, 0] * site_offset[i, 0]
                    + rot[c, 1] * site_offset[i, 1]
                    + rot[c, 2] * site_offset[i, 2]
                )
                n_local[c] = rot[c, 0] * site_axis[i, 0] + rot[c, 1] * site_axis[i, 1] + rot[c, 2] * site_axis[i, 2]
        # mirrored into the palm frame, then turned into the array frame
        mx, my, mz = mirror_x * p_local[0], p_local[1], p_local[2]
        ax_, ay_, az_ = mirror_x * n_local[0], n_local[1], n_local[2]
        px = palm[0, 0] * mx + palm[0, 1] * my + palm[0, 2] * mz
        py = palm[1, 0] * mx + palm[1, 1] * my + palm[1, 2] * mz
        pz = palm[2, 0] * mx + palm[2, 1] * my + palm[2, 2] * mz
        nx = palm[0, 0] * ax_ + palm[0, 1] * ay_ + palm[0, 2] * az_
        ny = palm[1, 0] * ax_ + palm[1, 1] * ay_ + palm[1, 2] * az_
        nz = palm[2, 0] * ax_ + palm[2, 1] * ay_ + palm[2, 2] * az_
        pos[i, 0], pos[i, 1], pos[i, 2] = t[0] + px, t[1] + py, t[2] + pz
        axis[i, 0], axis[i, 1], axis[i, 2] = nx, ny, nz
        for c in range(3):
            d_pos[i, c, c] = 1.0
        # a left rotation vector e_k turns a point p about the palm position: e_k x p
        d_pos[i, 1, 3], d_pos[i, 2, 3] = -pz, py
        d_pos[i, 0, 4], d_pos[i, 2, 4] = pz, -px
        d_pos[i, 0, 5], d_pos[i, 1, 5] = -py, px
        d_axis[i, 1, 3], d_axis[i, 2, 3] = -nz, ny
        d_axis[i, 0, 4], d_axis[i, 2, 4] = nz, -nx
        d_axis[i, 0, 5], d_axis[i, 1, 5] = -ny, nx
        if f < 0:
            continue
        s = site_segment[i]
        for j in range(5):
            if j >= 3 and s < j - 2:  # a distal joint moves only the segments beyond it
                continue
            w = axes_w[f, j]
            rx = p_local[0] - centre_of[f, j, 0]
            ry = p_local[1] - centre_of[f, j, 1]
            rz = p_local[2] - centre_of[f, j, 2]
            # w x r and w x n in the (right-hand) palm frame, per degree, then mirrored and turned
            lx = (w[1] * rz - w[2] * ry) * DEG * mirror_x
            ly = (w[2] * rx - w[0] * rz) * DEG
            lz = (w[0] * ry - w[1] * rx) * DEG
            kx = (w[1] * n_local[2] - w[2] * n_local[1]) * DEG * mirror_x
            ky = (w[2] * n_local[0] - w[0] * n_local[2]) * DEG
            kz = (w[0] * n_local[1] - w[1] * n_local[0]) * DEG
            q = PARAM_FINGER_START + JOINTS_PER_FINGER * f + j
            for c in range(3):
                d_pos[i, c, q] = palm[c, 0] * lx + palm[c, 1] * ly + palm[c, 2] * lz
                d_axis[i, c, q] = palm[c, 0] * kx + palm[c, 1] * ky + palm[c, 2] * kz
    return pos, axis, d_pos, d_axis


@njit(cache=True)
def _along_derivative(grad, field, n, d_pos, d_axis, work, out):
    """out (31,) = d(B . n)/dparams = (grad^T n) . d_pos + B . d_axis, with grad (3, 3), B (3,), n (3,),
    d_pos and d_axis (3, 31); written out (no temporaries: this runs 231 times per frame)."""
    for k in range(3):
        work[k] = grad[0, k] * n[0] + grad[1, k] * n[1] + grad[2, k] * n[2]
    for q in range(out.shape[0]):
        out[q] = (
            work[0] * d_pos[0, q]
            + work[1] * d_pos[1, q]
            + work[2] * d_pos[2, q]
            + field[0] * d_axis[0, q]
            + field[1] * d_axis[1, q]
            + field[2] * d_axis[2, q]
        )


@njit(cache=True)
def pose_voltages(
    pose: np.ndarray, hand: HandArrays, loops: LoopArrays, gains: GainArrays, with_jacobian: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free voltages V (M, 32) V of one pose (32,) of the hand (:class:`HandArrays`) over the tracker's loops
    (:class:`LoopArrays`) with its gains (:class:`GainArrays`) and, if ``with_jacobian``, dV/dparams (M, 32, 31).

    V_ij = omega_gain_i (B_ex . n_i)(b_j . n_i) coil_gain_j: the marker's moment along its axis times the
    flux of its dipole through coil j by reciprocity (maghand.forward.physics); with a crosstalk matrix, the
    resonance crosstalk and mutual coupling of :func:`mixed_voltages` instead.
    """
    omega_gain, coil_gains, crosstalk, coupling = gains
    pos, axis, d_pos, d_axis = hand_markers(pose, hand)
    n_markers = pos.shape[0]
    n_coils = coil_gains.shape[0]
    b, g = channel_fields(pos, loops, n_coils + 1)
    if crosstalk.shape[0] > 0:
        return mixed_voltages(pos, axis, d_pos, d_axis, b, g, gains, with_jacobian)
    volts = np.empty((n_markers, n_coils))
    jac = np.zeros((n_markers, n_coils, N_PARAMS)) if with_jacobian else np.zeros((0, 0, 0))
    d_along_ex = np.empty(N_PARAMS)
    grad_n = np.empty(3)
    for i in range(n_markers):
        n = axis[i]
        along_ex = b[i, 0, 0] * n[0] + b[i, 0, 1] * n[1] + b[i, 0, 2] * n[2]
        if with_jacobian:  # d(B_ex . n)/dparams = (grad B_ex^T n) . dp/dparams + B_ex . dn/dparams
            _along_derivative(g[i, 0], b[i, 0], n, d_pos[i], d_axis[i], grad_n, d_along_ex)
        for j in range(n_coils):
            along_pick = b[i, 1 + j, 0] * n[0] + b[i, 1 + j, 1] * n[1] + b[i, 1 + j, 2] * n[2]
            scale = omega_gain[i] * coil_gains[j]
            volts[i, j] = scale * along_ex * along_pick
            if with_jacobian:
                _along_derivative(g[i, 1 + j], b[i, 1 + j], n, d_pos[i], d_axis[i], grad_n, jac[i, j])
                for q in range(N_PARAMS):
                    jac[i, j, q] = scale * (d_along_ex[q] * along_pick + along_ex * jac[i, j, q])
    return volts, jac


@njit(cache=True)
def dipole_coupling(
    r: np.ndarray,
    n_src: np.ndarray,
    n_obs: np.ndarray,
    d_r: np.ndarray,
    d_src: np.ndarray,
    d_obs: np.ndarray,
    with_jacobian: bool,
    out: np.ndarray,
) -> float:
    """D = n_obs . B(r) (T per A m^2) of a unit dipole along n_src at offset r (3,) m
    of the observer from the source, and, if ``with_jacobian``, its derivatives into out (31,) from d_r
    (3, 31) m, d_src and d_obs (3, 31) per parameter (the product rule on u = r . n_src, v = r . n_obs,
    s = n_src . n_obs: D = mu0 / (4 pi) (3 u v / |r|^5 - s / |r|^3))."""
    k = MU0 / (4.0 * math.pi)
    r2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    inv3 = 1.0 / (r2 * math.sqrt(r2))
    inv5 = inv3 / r2
    u = r[0] * n_src[0] + r[1] * n_src[1] + r[2] * n_src[2]
    v = r[0] * n_obs[0] + r[1] * n_obs[1] + r[2] * n_obs[2]
    s = n_src[0] * n_obs[0] + n_src[1] * n_obs[1] + n_src[2] * n_obs[2]
    value = k * (3.0 * u * v * inv5 - s * inv3)
    if not with_jacobian:
        return value
    d_dr = np.empty(3)
    d_dsrc = np.empty(3)
    d_dobs = np.empty(3)
    for c in range(3):  # partial derivatives in r, n_src and n_obs
        d_dr[c] = k * (
            3.0 * (n_src[c] * v + n_obs[c] * u) * inv5 - 15.0 * u * v * inv5 / r2 * r[c] + 3.0 * s * inv5 * r[c]
        )
        d_dsrc[c] = k * (3.0 * v * inv5 * r[c] - inv3 * n_obs[c])
        d_dobs[c] = k * (3.0 * u * inv5 * r[c] - inv3 * n_src[c])
    for q in range(out.shape[0]):
        total = 0.0
        for c in range(3):
            total += d_dr[c] * d_r[c, q] + d_dsrc[c] * d_src[c, q] + d_dobs[c] * d_obs[c, q]
        out[q] = total
    return value


@njit(cache=True)
def mixed_voltages(
    pos: np.ndarray,
    axis: np.ndarray,
    d_pos: np.ndarray,
    d_axis: np.ndarray,
    b: np.ndarray,
    g: np.ndarray,
    gains: GainArrays,
    with_jacobian: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Voltages (M, 32) V and, if ``with_jacobian``, dV/dparams (M, 32, 31) of markers at pos, axis (M, 3) (their
    derivatives d_pos, d_axis (M, 3, 31)) in the channel fields b (M, 33, 3) T/A and gradients g (M, 33, 3, 3)
    with resonance crosstalk and first-order mutual coupling (maghand.forward.device.DeviceProfile.signals):

    V_kj = coil_gain_j sum_i w_ki c_ij, w_ki = X_ki a_i + Y_ki a_k D_ki, with a_i = B_ex . n_i, c_ij = b_j . n_i
    and D_ki the coupling of a unit dipole along n_k at p_k into n_i at p_i (:func:`dipole_coupling`); the
    Jacobian by the product rule from the field gradients.
    """
    omega_gain, coil_gains, crosstalk, coupling = gains
    n_markers = pos.shape[0]
    n_coils = coil_gains.shape[0]
    n_par = d_pos.shape[2] if with_jacobian else 0
    a = np.empty(n_markers)
    c = np.empty((n_markers, n_coils))
    da = np.zeros((n_markers, n_par))
    dc = np.zeros((n_markers, n_coils, n_par))
    work = np.empty(3)
    for i in range(n_markers):
        n = axis[i]
        a[i] = b[i, 0, 0] * n[0] + b[i, 0, 1] * n[1] + b[i, 0, 2] * n[2]
        if with_jacobian:
            _along_derivative(g[i, 0], b[i, 0], n, d_pos[i], d_axis[i], work, da[i])
        for j in range(n_coils):
            c[i, j] = b[i, 1 + j, 0] * n[0] + b[i, 1 + j, 1] * n[1] + b[i, 1 + j, 2] * n[2]
            if with_jacobian:
                _along_derivative(g[i, 1 + j], b[i, 1 + j], n, d_pos[i], d_axis[i], work, dc[i, j])
    w = np.zeros((n_markers, n_markers))
    dw = np.zeros((n_markers, n_markers, n_par))
    for k in range(n_markers):
        for i in range(n_markers):
            w[k, i] = crosstalk[k, i] * a[i]
            for q in range(n_par):
                dw[k, i, q] = crosstalk[k, i] * da[i, q]
    if coupling.shape[0] > 0:
        r = np.empty(3)
        d_r = np.empty((3, n_par))
        d_coupling = np.empty(n_par)
        for k in range(n_markers):
            for i in range(n_markers):
                if i == k or coupling[k, i] == 0.0:
                    continue
                for x in range(3):
                    r[x] = pos[i, x] - pos[k, x]
                    for q in range(n_par):
                        d_r[x, q] = d_pos[i, x, q] - d_pos[k, x, q]
                dd = dipole_coupling(r, axis[k], axis[i], d_r, d_axis[k], d_axis[i], with_jacobian, d_coupling)
                w[k, i] += coupling[k, i] * a[k] * dd
                for q in range(n_par):
                    dw[k, i, q] += coupling[k, i] * (da[k, q] * dd + a[k] * d_coupling[q])
    volts = np.zeros((n_markers, n_coils))
    jac = np.zeros((n_markers, n_coils, n_par)) if with_jacobian else np.zeros((0, 0, 0))
    for k in range(n_markers):
        for j in range(n_coils):
            total = 0.0
            for i in range(n_markers):
                total += w[k, i] * c[i, j]
                for q in range(n_par):
                    jac[k, j, q] += dw[k, i, q] * c[i, j] + w[k, i] * dc[i, j, q]
            volts[k, j] = coil_gains[j] * total
            for q in range(n_par):
                jac[k, j, q] *= coil_gains[j]
    return volts, jac


@njit(cache=True)
def batch_voltages(poses, hand, loops, gains):
    """Noise-free voltages (N, M, 32) V of poses (N, 32) (the structures as in :func:`pose_voltages`), frame by
    frame in compiled code."""
    out = np.empty((poses.shape[0], hand.site_finger.shape[0], gains.coil_gains.shape[0]))
    for k in range(poses.shape[0]):
        # bool(): one compiled specialisation (the module docstring)
        out[k] = pose_voltages(poses[k], hand, loops, gains, bool(False))[0]
    return out


@njit(cache=True)
def marker_step(volts, positions, axes, omega_gain, coil_gains, loops, sigma, max_step_m):
    """One damped Gauss-Newton step of single-marker fits (maghand.live.consistency): markers k with voltages
    ``volts`` (K, 32) V, at ``positions`` (K, 3) m with unit ``axes`` (K, 3), moment gains ``omega_gain`` (K,) and
    the unit's ``coil_gains`` (32,), over the tracker's ``loops`` (:class:`LoopArrays`, channel 0 the excitation).

    V_kj = c_k (B_ex . n)(b_j . n) g_j with the analytic position gradient (dB/dx of :func:`channel_fields`) and
    dV/dn = c g_j [(b_j . n) B_ex + (B_ex . n) b_j] along the axis's tangent basis (u, w) of
    maghand.classical.inverse.tangent_basis: five parameters per marker, in noise units (``sigma`` V).
    Returns the linearised chi-square after the step per degree of freedom (K,), the new positions (K, 3) (the
    step's position part clipped to ``max_step_m``), the new axes (K, 3) and the chi-square the step is expected
    to remove (K,). Compiled because the numpy route spent 88 % of its 0.5 ms per step in call overhead on
    seven markers."""
    k_markers, n_coils = volts.shape
    b, g = channel_fields(positions, loops, n_coils + 1)
    chi2 = np.empty(k_markers)
    gain = np.empty(k_markers)
    new_positions = np.empty((k_markers, 3))
    new_axes = np.empty((k_markers, 3))
    jac = np.empty((n_coils, 5))
    resid = np.empty(n_coils)
    for k in range(k_markers):
        n = axes[k]
        # tangent basis: u = n x h / |n x h| with h = z unless n is near z, then x; w = n x u
        h = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        u = np.array([n[1] * h[2] - n[2] * h[1], n[2] * h[0] - n[0] * h[2], n[0] * h[1] - n[1] * h[0]])
        u /= math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        w = np.array([n[1] * u[2] - n[2] * u[1], n[2] * u[0] - n[0] * u[2], n[0] * u[1] - n[1] * u[0]])
        be = b[k, 0]
        along_ex = be[0] * n[0] + be[1] * n[1] + be[2] * n[2]
        d_ex = np.empty(3)  # d(B_ex . n)/dx_l = n . G_ex[:, l]
        for col in range(3):
            d_ex[col] = n[0] * g[k, 0, 0, col] + n[1] * g[k, 0, 1, col] + n[2] * g[k, 0, 2, col]
        c = omega_gain[k]
        for j in range(n_coils):
            bj = b[k, 1 + j]
            along = bj[0] * n[0] + bj[1] * n[1] + bj[2] * n[2]
            scale = c * coil_gains[j] / sigma
            resid[j] = volts[k, j] / sigma - scale * along_ex * along
            for col in range(3):
                d_pick = n[0] * g[k, 1 + j, 0, col] + n[1] * g[k, 1 + j, 1, col] + n[2] * g[k, 1 + j, 2, col]
                jac[j, col] = scale * (d_ex[col] * along + along_ex * d_pick)
            dn0 = scale * (along * be[0] + along_ex * bj[0])
            dn1 = scale * (along * be[1] + along_ex * bj[1])
            dn2 = scale * (along * be[2] + along_ex * bj[2])
            jac[j, 3] = dn0 * u[0] + dn1 * u[1] + dn2 * u[2]
            jac[j, 4] = dn0 * w[0] + dn1 * w[1] + dn2 * w[2]
        normal = jac.T @ jac
        trace = normal[0, 0] + normal[1, 1] + normal[2, 2] + normal[3, 3] + normal[4, 4]
        for a in range(5):
            normal[a, a] += 1e-6 * trace + 1e-12
        delta = np.linalg.solve(normal, jac.T @ resid)
        predicted = jac @ delta
        gain[k] = np.sum(predicted**2)
        chi2[k] = np.sum((resid - predicted) ** 2) / (n_coils - 5)
        step = math.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2)
        shrink = min(1.0, max_step_m / max(step, 1e-12))
        moved = n + shrink * (delta[3] * u + delta[4] * w)
        new_axes[k] = moved / math.sqrt(moved[0] ** 2 + moved[1] ** 2 + moved[2] ** 2)
        new_positions[k] = positions[k] + shrink * delta[:3]
    return chi2, new_positions, new_axes, gain


@njit(cache=True, fastmath=True)
def best_projections(patterns, norms, volts):
    """The index of the candidate whose coil pattern best explains each marker's voltages, amplitude free:
    argmax over candidates c of max(p_c . v_k, 0)^2 / |p_c|^2 (a least-squares scale fitted per candidate, so the
    least residual is the largest projection), for ``patterns`` (C, 32), their squared norms ``norms`` (C,) and
    voltages ``volts`` (K, 32) V; (K,) int, 0 where no candidate projects positively. Compiled, on one thread,
    because the field check's coarse search (maghand.live.consistency) ran the (C, 32) x (32, K) product through
    the multi-threaded BLAS on the frame path: 0.2-1.2 ms idle, 5-17 ms when the cores are shared. ``fastmath``
    lets numba vectorise the 32-term sums (2.5x faster): reassociated, a score moves in its last bits, so of two
    candidates equal to rounding either may win (the Gauss-Newton refit that follows settles both alike)."""
    n_candidates, n_coils = patterns.shape
    k_markers = volts.shape[0]
    best = np.zeros(k_markers, dtype=np.int64)
    best_score = np.zeros(k_markers)
    for c in range(n_candidates):
        for k in range(k_markers):
            dot = 0.0
            for j in range(n_coils):
                dot += patterns[c, j] * volts[k, j]
            if dot > 0.0:
                score = dot * dot / norms[c]
                if score > best_score[k]:
                    best_score[k] = score
                    best[k] = c
    return best
