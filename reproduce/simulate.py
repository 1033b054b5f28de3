"""Kept for old command lines: ``maghand simulate`` is the command (maghand.cli.simulate)."""

import sys

from maghand.cli.simulate import main

if __name__ == "__main__":
    sys.exit(main())
