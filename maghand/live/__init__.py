"""Live operation: the IM3D wire protocol, a device emulator, and the real-time adapter."""
