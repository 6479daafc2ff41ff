"""The base of every error the project raises on purpose.

An ``MbrmError`` message is one line naming the file or setting at fault and the fix;
the program wrapper (``common.entry``) prints it and exits 2.
"""

from __future__ import annotations


class MbrmError(Exception):
    """Bad input or a bad request, explained in one line (file or setting, and the fix)."""


class UsageError(MbrmError):
    """A problem with what the user asked a program for (its command line or config)."""


class SettingError(UsageError):
    """A config setting of the wrong type, out of its range, missing or unknown."""
