"""User-facing errors.

A :class:`GomvsError` carries one line that says what is wrong, which file, and what to do.
The CLI prints that line and exits non-zero; it never shows a traceback for these.
"""


class GomvsError(Exception):
    """Bad input or an unrecoverable condition the user can fix."""

    exit_code = 1


class NotBuiltError(GomvsError):
    """A command whose stage does not exist yet."""

    exit_code = 3
