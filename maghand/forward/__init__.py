"""The forward model of the tracker, at the bottom of the stack: physics, the kinematic hand, a unit's profile.

``ForwardModel(tracker, hand, device, noise_v)`` gives a pose's voltages and their Jacobian; the simulator
(maghand.sim), the classical fits and the refined estimator (maghand.classical) and the live adapter
(maghand.live) take their physics from it.
"""

from maghand.forward.device import DeviceProfile, DeviceProfileError, DeviceSpread
from maghand.forward.hand import HandModel
from maghand.forward.model import N_PARAMS, ForwardModel, forward_of, noise_sigma_v
from maghand.forward.physics import Tracker

__all__ = ["DeviceProfile", "DeviceProfileError", "DeviceSpread", "ForwardModel", "HandModel", "N_PARAMS",
           "Tracker", "forward_of", "noise_sigma_v"]
