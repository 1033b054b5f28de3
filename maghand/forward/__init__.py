"""The forward model of the tracker, at the bottom of the stack: physics, the kinematic hand, a unit's profile.

``ForwardModel(tracker, hand, device, noise_v)`` gives a pose's voltages and their Jacobian; the simulator
(maghand.sim), the classical fits and the refined estimator (maghand.classical) and the live adapter
(maghand.live) take their physics from it.

The names below are imported on first use (PEP 562), so that a module needing only the hand's kinematics or a
constant does not load magpylib and the compiled kernels: ``maghand SUBCOMMAND --help`` stays fast.
"""

import importlib

#: Public name -> the module that defines it.
_HOMES = {
    "DeviceProfile": "device",
    "DeviceProfileError": "device",
    "DeviceSpread": "device",
    "HandModel": "hand",
    "ForwardModel": "model",
    "forward_of": "model",
    "noise_sigma_v": "model",
    "Tracker": "physics",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(importlib.import_module(f"maghand.forward.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'maghand.forward' has no attribute {name!r}")
