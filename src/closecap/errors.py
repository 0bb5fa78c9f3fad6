"""Project exceptions.

Every error a user can cause (a missing file, a malformed calibration, a NaN in
their keypoints) is raised as a :class:`CloseCapError` whose message names the
file and the fix. The CLI prints it on one line and exits non-zero.
"""

from __future__ import annotations

import re
from pathlib import Path

_CONTROL = re.compile(r"[\x00-\x1f\x7f]")
_ESCAPES = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def one_line(text: str) -> str:
    """``text`` as one printable line: trailing whitespace dropped (OpenCV ends its messages
    with a newline), every other newline, carriage return or control character written as a
    visible escape (``\\n``, ``\\r``, ``\\x00``), so a camera name or file name holding one
    cannot split the message."""
    text = str(text).rstrip()
    return _CONTROL.sub(lambda m: _ESCAPES.get(m.group(), f"\\x{ord(m.group()):02x}"), text)


class CloseCapError(Exception):
    """An error caused by user input; ``str(err)`` is a one-line message."""

    def __init__(self, message: str, path: str | Path | None = None, fix: str | None = None):
        self.path = None if path is None else Path(path)
        self.fix = fix
        parts = []
        if path is not None:
            parts.append(f"{path}:")
        parts.append(str(message))
        if fix:
            parts.append(f"({fix})")
        super().__init__(one_line(" ".join(parts)))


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
