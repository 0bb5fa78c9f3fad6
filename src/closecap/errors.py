"""Project exceptions.

Every error a user can cause (a missing file, a malformed calibration, a NaN in
their keypoints) is raised as a :class:`CloseCapError` whose message names the
file and the fix. The CLI prints it on one line and exits non-zero.
"""

from __future__ import annotations

from pathlib import Path


class CloseCapError(Exception):
    """An error caused by user input; ``str(err)`` is a one-line message."""

    def __init__(self, message: str, path: str | Path | None = None, fix: str | None = None):
        self.path = None if path is None else Path(path)
        self.fix = fix
        parts = []
        if path is not None:
            parts.append(f"{path}:")
        parts.append(message)
        if fix:
            parts.append(f"({fix})")
        super().__init__(" ".join(parts))


class InputError(CloseCapError):
    """A user file or folder is missing, unreadable or malformed."""


class CalibrationError(CloseCapError):
    """A calibration is malformed or does not match the input views."""


class MissingExtraError(CloseCapError):
    """An optional dependency is not installed; the message names the pip extra."""

    def __init__(self, package: str, extra: str):
        super().__init__(
            f"this feature needs the optional package '{package}'",
            fix=f"install it with: pip install 'closecap[{extra}]'",
        )
