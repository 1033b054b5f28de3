"""Kept for old command lines: ``maghand calibrate`` is the command (maghand.cli.calibrate)."""

import sys

from maghand.cli.calibrate import main

if __name__ == "__main__":
    sys.exit(main())
