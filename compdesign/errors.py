"""Exceptions that the command line turns into one-line messages and exit codes."""

from __future__ import annotations


class CompdesignError(Exception):
    """A user-facing error: bad input, an unknown name, a malformed file.

    The CLI prints ``compdesign: <message>`` and exits with :attr:`exit_code`,
    without a traceback.
    """

    exit_code = 2


class ProblemError(CompdesignError):
    """A problem file or override that fails validation (exit code 2)."""


class InfeasibleError(CompdesignError):
    """A design, export or verification whose constraints cannot be met (exit code 3)."""

    exit_code = 3


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, raised by the CLI's signal handler: exit code 128 + the signal number.

    A :class:`KeyboardInterrupt`, so every clean-up that handles Ctrl-C handles SIGTERM too.
    """

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum
        self.exit_code = 128 + signum
