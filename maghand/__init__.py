"""maghand: glove-free hand motion capture from an IM3D-style magnetic tracker.

A hand carries passive LC-coil markers; a flat array of pickup coils measures
their fields; a CNN maps the raw marker-by-coil voltages to the hand pose.
The physics simulator (:mod:`maghand.sim.simulator`) stands in for the hardware.

The Python API, with the commands' defaults (maghand.live.api): ``maghand.estimate(recording_or_path)`` and
``maghand.Tracker().update(volts)``. They are imported on first use, so ``import maghand`` stays light.
"""

__version__ = "0.2.0"

#: The public API's names -> the module that defines them (imported when first asked for).
_API = {"estimate": "maghand.live.api", "Tracker": "maghand.live.api", "Estimate": "maghand.live.api"}
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'maghand' has no attribute {name!r}")
