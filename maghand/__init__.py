"""maghand: glove-free hand motion capture from an IM3D-style magnetic tracker.

A hand carries passive LC-coil markers; a flat array of pickup coils measures
their fields; a CNN maps the raw marker-by-coil voltages to the hand pose.
The physics simulator (:mod:`maghand.sim.simulator`) stands in for the hardware.
"""

__version__ = "0.2.0"
