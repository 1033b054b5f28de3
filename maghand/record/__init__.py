"""The two-PC recorder: sources (im3d, optitrack, leap), clocks, alignment, the TCP stream (wire),
server, client, and the emulators that stand in for the devices (see docs/recorder.md)."""
