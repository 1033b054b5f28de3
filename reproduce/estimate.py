"""Kept for old command lines: ``maghand estimate`` is the command (maghand.cli.estimate)."""

import sys

from maghand.cli.estimate import main

if __name__ == "__main__":
    sys.exit(main())
