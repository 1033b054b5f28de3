"""Live operation: the real-time adapter (``maghand live``), its estimators, checks and outputs (JSON lines,
UDP, LSL, the browser view), and a device emulator. The wire protocol it reads is maghand.io.protocol."""
