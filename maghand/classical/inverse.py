"""The classical IM3D route, step 1: each marker's 5-DOF pose from its 32 coil voltages.

Per frame, all markers are fitted together by noise-weighted nonlinear least
squares (scipy.optimize.least_squares, trust-region reflective) on the
simulator's forward model. The markers are independent, so the Jacobian is
block-diagonal; it is computed for all markers at once: analytic in the
axis (V is quadratic in n) and by central differences in position (the
fields are smooth; magpylib's maintainers recommend finite differences for
gradients), in one vectorised field evaluation.

The axis is parameterised by two tangent-plane angles about a reference
axis, re-centred on every fit, so there is no pole singularity. Sign
ambiguity: n and -n give identical voltages, so axes are reported in the
upper hemisphere (n_z >= 0). Dead angle: a marker perpendicular to the
excitation field gives no signal and its pose is unobservable; such fits are
flagged (``converged`` False) rather than trusted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from maghand.forward.model import ForwardModel, forward_of

POSITION_STEP_M = 1e-6
# Coarse global search: candidate positions (m) and axes for the first frame and after a failure.
SEARCH_X = np.linspace(-0.12, 0.12, 9)
SEARCH_Z = np.array([0.02, 0.04, 0.07, 0.10, 0.14, 0.19])


def _fibonacci_hemisphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1 - k / n  # z in (0, 1): upper hemisphere
    phi = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


SEARCH_AXES = _fibonacci_hemisphere(24)


def grid_patterns(model: "MarkerModel") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Search-grid candidate positions (P, 3) m, axes (A, 3), and their coil patterns (A, P, 32) per unit
    omega * gain (V / (rad/s * A m^2/T)): the voltages every candidate would give, shared by all markers."""
    gx, gy, gz = np.meshgrid(SEARCH_X, SEARCH_X, SEARCH_Z, indexing="ij")
    positions = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)
    b_ex, b = model.fields(positions)
    along = SEARCH_AXES @ b_ex.T  # (A, P)
    shapes = along[..., None] * np.einsum("pjc,ac->apj", b, SEARCH_AXES) * model.coil_gains
    return positions, SEARCH_AXES, shapes


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis, written out: numpy.cross costs 15 us on a handful of vectors (the live check
    calls this every Gauss-Newton step)."""
    return np.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


def tangent_basis(axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (..., 3) orthogonal to each axis and to each other."""
    helper = np.where(np.abs(axes[..., 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    u = _cross(axes, helper)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    return u, _cross(axes, u)


def upper_hemisphere(axes: np.ndarray) -> np.ndarray:
    """Flip axes (..., 3) to n_z >= 0 (n and -n are indistinguishable)."""
    return np.where(axes[..., 2:3] < 0, -axes, axes)


class MarkerModel:
    """Forward model of single markers and its Jacobian, vectorised over (marker, candidate) pairs."""

    def __init__(self, model: ForwardModel):
        """``model``: a ForwardModel, or a Simulator whose forward model is used."""
        model = forward_of(model)
        self.forward = model
        self.tracker = model.tracker
        # The unit's gains where it has any (a calibrated unit's profile), else the nominal ones.
        self.omega_gain = model.omega_gain  # (M,)
        self.coil_gains = np.asarray(model.device.coil_gains, dtype=float)

    def fields(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """B_ex (K, 3) T and per-ampere coil fields b (K, 32, 3) T/A at positions (K, 3) m."""
        return self.tracker.fields(positions)

    def voltages(self, markers: np.ndarray, positions: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """Noise-free voltages (K, 32) V of marker indices (K,) at positions (K, 3) with axes (K, 3)."""
        b_ex, b = self.fields(positions)
        along = np.sum(b_ex * axes, axis=1)
        return (self.omega_gain[markers] * along)[:, None] * np.einsum("kjc,kc->kj", b, axes) * self.coil_gains

    def gradients(self, markers, positions, axes, with_voltages: bool = False):
        """dV/dp (K, 32, 3) V/m by central differences, and dV/dn (K, 32, 3) analytically; with ``with_voltages``
        also V (K, 32) V at the given poses (computed on the way).

        V = c (B_ex . n)(b_j . n) is quadratic in n, so
        dV/dn = c [(b_j . n) B_ex + (B_ex . n) b_j], with n treated as a free vector. (The live field check's step
        has the analytic position gradient: maghand.forward.kernels.marker_step.)
        """
        k = len(markers)
        steps = POSITION_STEP_M * np.eye(3)
        pts = np.concatenate([positions[None], positions[None] + steps[:, None], positions[None] - steps[:, None]])
        b_ex, b = self.fields(pts.reshape(-1, 3))
        b_ex, b = b_ex.reshape(7, k, 3), b.reshape(7, k, 32, 3)
        c = self.omega_gain[markers]
        v = (c * np.sum(b_ex * axes, -1))[..., None] * np.einsum("skjc,kc->skj", b, axes)  # (7, K, 32)
        d_pos = ((v[1:4] - v[4:7]) / (2 * POSITION_STEP_M)).transpose(1, 2, 0)  # (K, 32, 3)
        along_ex = np.sum(b_ex[0] * axes, -1)  # (K,)
        along_pick = np.einsum("kjc,kc->kj", b[0], axes)  # (K, 32)
        d_axis = c[:, None, None] * (along_pick[..., None] * b_ex[0][:, None, :] + along_ex[:, None, None] * b[0])
        gains = self.coil_gains[None, :, None]
        if with_voltages:
            return d_pos * gains, d_axis * gains, v[0] * self.coil_gains
        return d_pos * gains, d_axis * gains

    def jacobian(self, markers, positions, axes) -> np.ndarray:
        """dV/d(x, y, z, alpha, beta) (K, 32, 5) for small rotations of n along its tangent basis."""
        d_pos, d_axis = self.gradients(markers, positions, axes)
        u, w = tangent_basis(axes)
        return np.concatenate(
            [d_pos, np.einsum("kjc,kc->kj", d_axis, u)[..., None], np.einsum("kjc,kc->kj", d_axis, w)[..., None]],
            axis=-1,
        )


@dataclass
class MarkerFit:
    """Fitted marker poses of one frame: positions (M, 3) m, unit axes (M, 3) with n_z >= 0,
    reduced chi-square (M,), convergence (M,), and the 5x5 covariance of (x, y, z, alpha, beta) (M, 5, 5)."""

    positions: np.ndarray
    axes: np.ndarray
    chi2: np.ndarray
    converged: np.ndarray
    covariance: np.ndarray


class MarkerInverse:
    """Marker-by-marker 5-DOF inverse of coil voltages, warm-started from the previous frame."""

    def __init__(self, model=None, chi2_limit: float = 4.0, min_snr: float = 5.0):
        """``model``: a ForwardModel, or a Simulator whose forward model is used (default: the nominal one)."""
        self.forward = forward_of(model)
        self.model = MarkerModel(self.forward)
        self.sigma = np.full((self.forward.n_markers, self.forward.n_coils), self.forward.noise_v)  # (M, 32) V
        self.chi2_limit = chi2_limit
        self.min_snr = min_snr
        self._previous: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        self._previous = None

    def global_candidates(self, voltages: np.ndarray, top: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """The ``top`` best grid candidates (M, top, 3) positions and axes per marker, by weighted residual."""
        m = voltages.shape[0]
        cand_p, cand_n, shape = grid_patterns(self.model)
        positions, axes = np.empty((m, top, 3)), np.empty((m, top, 3))
        for i in range(m):  # 7 markers; each scan is vectorised over all candidates
            cost = np.sum(((self.model.omega_gain[i] * shape - voltages[i]) / self.sigma[i]) ** 2, axis=-1)
            a, p = np.unravel_index(np.argsort(cost, axis=None)[:top], cost.shape)
            positions[i], axes[i] = cand_p[p], cand_n[a]
        return positions, axes

    def global_fit(self, voltages: np.ndarray, markers: np.ndarray):
        """Refine the best grid candidates of the given markers; keep the lowest chi-square for each."""
        cand_p, cand_n = self.global_candidates(voltages)
        best = None
        for c in range(cand_p.shape[1]):
            p, n, chi2 = self.fit_from(voltages, cand_p[markers, c], cand_n[markers, c], markers)
            if best is None:
                best = [p, n, chi2]
            else:
                better = chi2 < best[2]
                best[0][better], best[1][better], best[2][better] = p[better], n[better], chi2[better]
        return best

    def fit_from(
        self, voltages: np.ndarray, positions: np.ndarray, axes: np.ndarray, markers: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Least squares of the given markers (K,) to their voltages in a frame (M, 32) V from one start, positions
        (K, 3) m and unit axes (K, 3): the fitted positions (K, 3) m, unit axes (K, 3) and reduced chi-squares
        (K,)."""
        k = len(markers)
        ref_axes = axes.copy()
        u, w = tangent_basis(ref_axes)
        sigma = self.sigma[markers]

        def unpack(theta):
            t = theta.reshape(k, 5)
            n = ref_axes + t[:, 3:4] * u + t[:, 4:5] * w
            return t[:, :3], n / np.linalg.norm(n, axis=1, keepdims=True)

        def residuals(theta):
            p, n = unpack(theta)
            return ((self.model.voltages(markers, p, n) - voltages[markers]) / sigma).ravel()

        def jacobian(theta):
            t = theta.reshape(k, 5)
            raw = ref_axes + t[:, 3:4] * u + t[:, 4:5] * w
            norm = np.linalg.norm(raw, axis=1, keepdims=True)
            p, n = t[:, :3], raw / norm
            d_pos, d_axis = self.model.gradients(markers, p, n)
            project = (np.eye(3) - n[:, :, None] * n[:, None, :]) / norm[:, :, None]  # d normalize(raw) / d raw
            dn_da, dn_db = np.einsum("kab,kb->ka", project, u), np.einsum("kab,kb->ka", project, w)
            jac = (
                np.concatenate(
                    [
                        d_pos,
                        np.einsum("kjc,kc->kj", d_axis, dn_da)[..., None],
                        np.einsum("kjc,kc->kj", d_axis, dn_db)[..., None],
                    ],
                    axis=-1,
                )
                / sigma[..., None]
            )
            full = np.zeros((k * 32, k * 5))
            for j in range(k):
                full[j * 32 : (j + 1) * 32, j * 5 : (j + 1) * 5] = jac[j]
            return full

        theta0 = np.concatenate([positions, np.zeros((k, 2))], axis=1).ravel()
        lower = np.tile([-0.3, -0.3, 0.005, -1.5, -1.5], k)
        upper = np.tile([0.3, 0.3, 0.4, 1.5, 1.5], k)
        result = least_squares(
            residuals,
            np.clip(theta0, lower + 1e-9, upper - 1e-9),
            jac=jacobian,
            bounds=(lower, upper),
            method="trf",
            x_scale="jac",
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
            max_nfev=100,
        )
        p, n = unpack(result.x)
        chi2 = np.sum(result.fun.reshape(k, 32) ** 2, axis=1) / (32 - 5)
        return p, n, chi2

    def fit(self, voltages: np.ndarray) -> MarkerFit:
        """Fit one frame of voltages (M, 32) V."""
        voltages = np.asarray(voltages, dtype=float)
        m = voltages.shape[0]
        markers = np.arange(m)
        if self._previous is None:
            p, n, chi2 = self.global_fit(voltages, markers)
        else:
            p, n, chi2 = self.fit_from(voltages, *self._previous, markers)
        failed = chi2 > self.chi2_limit
        if self._previous is not None and failed.any():  # a failure: search globally for those markers
            idx = np.flatnonzero(failed)
            p2, n2, c2 = self.global_fit(voltages, idx)
            better = c2 < chi2[idx]
            p[idx[better]], n[idx[better]], chi2[idx[better]] = p2[better], n2[better], c2[better]
        n = upper_hemisphere(n)
        snr = np.abs(voltages).max(axis=1) / self.sigma.max(axis=1)
        converged = (chi2 <= self.chi2_limit) & (snr >= self.min_snr)
        self._previous = (p.copy(), n.copy())
        jac = self.model.jacobian(markers, p, n) / self.sigma[..., None]
        covariance = np.linalg.pinv(np.einsum("kja,kjb->kab", jac, jac))
        return MarkerFit(p, n, chi2, converged, covariance)

    def fit_session(self, voltages: np.ndarray) -> list[MarkerFit]:
        """Fit every frame (N, M, 32) in order, warm-starting each from the last."""
        self.reset()
        return [self.fit(v) for v in voltages]
