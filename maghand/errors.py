"""The one base of maghand's expected failures and the exit code each command gives for it.

Every error a user can cause (a malformed file, a bad option, an output that must not be written, an untrusted
model) is a :class:`MaghandError`; a command's error boundary prints its message on one line and exits with
:data:`EXIT_USER_ERROR`. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

#: Exit code of a command that stopped on a user's error (bad options or input), as argparse does.
EXIT_USER_ERROR = 2
#: Exit code of a command interrupted by the user (Ctrl-C), as shells report SIGINT.
EXIT_INTERRUPTED = 130


class MaghandError(Exception):
    """An expected failure whose message names what was wrong (a file, a field, an option) and how to fix it."""
