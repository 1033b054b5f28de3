"""Live operation: the real-time adapter (``maghand live``), its estimators, checks and outputs (JSON lines,
UDP, LSL, the browser view), and a device emulator. The wire protocol it reads is maghand.io.protocol.

The frame path's stages, one module each: ``source`` (read and decode), ``window``, ``estimate``, ``lag``,
``outputs``; ``settings`` holds the one settings object and ``session`` wires the stages into a session. The
commands' options are maghand.cli.live and maghand.cli.emulate."""
