"""Error types shared by every service.

A :class:`UserError` is a mistake in what the user gave us (a file, a flag, a key). Entry points print
its message as ``error: ...`` and exit with status 2, without a traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad user input; the message names what is wrong and what was expected."""


class ConfigError(UserError):
    """A scenario file or ``--set`` override that does not decode or validate."""
