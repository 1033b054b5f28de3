"""``python -m maghand.cli``: the ``maghand`` command without its entry point on the PATH."""

import sys

from maghand.cli import main

sys.exit(main())
