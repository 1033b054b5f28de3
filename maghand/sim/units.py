"""Planted units for the calibration studies, benchmarks and tests: one tracker unit of the documented spread (coil
gains +-3 %, marker gains +-10 %, a background of a few noise sigmas), and a unit's recording as it is without an
optical system (no pose). One definition, so that every study plants the unit the docs describe."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from maghand.forward.device import DeviceProfile
from maghand.io.recording import Recording

if TYPE_CHECKING:
    from maghand.sim.simulator import Simulator

#: The documented spread of a unit's gains (docs/simulator.md): coils +-3 %, markers +-10 %, uniform.
COIL_GAIN_SPREAD = 0.03
MARKER_GAIN_SPREAD = 0.1


def planted_unit(
    rng: np.random.Generator | int,
    sigma_v: float,
    background_sigmas: float = 2.0,
    quadrature_sigmas: float | None = None,
    n_markers: int = 7,
    **profile: Any,
) -> DeviceProfile:
    """A unit drawn from ``rng`` (a Generator, or its seed): gains of the documented spread, an in-phase background of ``background_sigmas``
    noise sigmas ``sigma_v`` (V) and a quadrature one of ``quadrature_sigmas`` (None: none, and nothing drawn for
    it); ``profile``: more :class:`DeviceProfile` fields (drift, Q, coupling). Draws in that order, 32 coils."""
    rng = np.random.default_rng(rng)
    coil_gains = 1 + rng.uniform(-COIL_GAIN_SPREAD, COIL_GAIN_SPREAD, 32)
    marker_gains = 1 + rng.uniform(-MARKER_GAIN_SPREAD, MARKER_GAIN_SPREAD, n_markers)
    background_v = background_sigmas * sigma_v * rng.standard_normal((n_markers, 32))
    if quadrature_sigmas is None:
        quadrature_v = np.zeros((n_markers, 32))
    else:
        quadrature_v = quadrature_sigmas * sigma_v * rng.standard_normal((n_markers, 32))
    return DeviceProfile(
        coil_gains=coil_gains,
        marker_gains=marker_gains,
        background_v=background_v,
        background_quadrature_v=quadrature_v,
        **profile,
    )


def without_truth(rec: Recording, **attrs: Any) -> Recording:
    """``rec`` as a unit records it without an optical system: its voltages and attributes (``attrs`` added), the
    pose NaN and no frame valid, no exact pose."""
    pose = np.full_like(rec.pose, np.nan)
    return Recording(rec.time, rec.voltages, pose, np.zeros(rec.n_frames, bool), attrs={**rec.attrs, **attrs})


def unit_session(
    unit_seed: int, frames: int, seed: int, background_sigmas: float = 2.0, config: dict | None = None
) -> tuple[Simulator, Recording]:
    """The simulator of ``config``'s tracker (default: the default configuration's) as a unit planted from
    ``unit_seed`` (``.device``; its background ``background_sigmas`` of the tracker's noise sigmas,
    ``.noise_std``), and a free-motion session of ``frames`` frames (seed ``seed``) it recorded."""
    from maghand.config import load_config
    from maghand.sim.sessions import simulator_from_config

    sim = simulator_from_config(load_config() if config is None else config)
    sim.device = planted_unit(unit_seed, float(sim.noise_std[0, 0]), background_sigmas)
    return sim, sim.session("free", frames, seed=seed)
