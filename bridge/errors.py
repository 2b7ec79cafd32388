"""The one error type a user can fix: bad options, bad files, unreachable vehicles.

Raised by every layer (bridge, plant, agents, tools); the command line
(:mod:`loadshare.tools.cli`) prints it as one line and exits with status 2.
"""

from __future__ import annotations

__all__ = ["UserError"]


class UserError(Exception):
    """A user-facing error: printed as one line, exit status 2."""
