"""The one base class of problems a user can act on: a bad file, setting or environment. The
CLIs print such an error as one line (what is wrong, where, what to do) with no traceback and
exit with the class's code: 2 for configuration, 1 for everything else. Anything else that
escapes is a bug and keeps its traceback."""
from __future__ import annotations

EXIT_CONFIG = 2
EXIT_USER = 1
EXIT_INTERRUPTED = 130


class UserError(Exception):
    """Base class; subclasses name the layer that found the problem."""

    exit_code = EXIT_USER
