"""One exception hierarchy for everything a user can get wrong.

Every :class:`FeedvibError` carries a message that says what was wrong and what to do. The
CLI prints it on one line and exits with code 2; library callers catch the subclass they care
about.
"""

from __future__ import annotations


class FeedvibError(Exception):
    """Base of all user-facing errors (bad input, unreachable PLC, bad file)."""

    exit_code: int = 2


class ConfigError(FeedvibError):
    """A rig file, surrogate file or option value is malformed or out of range."""


class InputError(FeedvibError):
    """A file or data set given as input cannot be used (missing, unreadable, wrong content)."""


class OutputError(FeedvibError):
    """An output cannot be written (exists without --force, disk full, not writable)."""


class DeviceError(FeedvibError):
    """Hardware or its stand-in failed: PLC not reachable, link lost, camera will not open."""


class SafetyError(FeedvibError):
    """The safety envelope refused to go on (drive fault, watchdog, limit violation)."""
