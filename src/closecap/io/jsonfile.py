"""Reading JSON files with one-line errors that name the file.

:func:`load_json` is the one way the project reads a user's JSON. It refuses, as an
:class:`~closecap.errors.InputError` naming the file and the fix, everything a well-formed
file never holds: a file larger than :data:`MAX_JSON_BYTES`, text that is not UTF-8,
integers of hundreds of digits, nesting too deep to parse and, unless ``allow_nan``, the
non-standard literals ``NaN``, ``Infinity`` and ``-Infinity`` (Python's ``json`` module
accepts them by default) and floats beyond float range (``1e309``).

``allow_nan=True`` is for 2D keypoint files only, where a non-finite value is one keypoint
"not detected" (docs/formats.md, "Bad input"), not a broken file: Python tools that dump
NumPy arrays with ``json.dump`` write ``NaN`` for a missing joint.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from closecap.errors import CloseCapError, InputError

MAX_JSON_BYTES = 1 << 30
"""Largest JSON file read (1 GiB): parsed, such a file takes about ten times its size in
memory; a results file of a long video is tens of megabytes."""

_MAX_INT_DIGITS = 308  # an integer with more digits than this is beyond float range


class _BadNumber(ValueError):
    """A number the JSON text holds but no reader can use (raised from the parse hooks)."""


def _reject_constant(name: str):
    raise _BadNumber(f"the literal {name} is not valid JSON")


def _checked_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _BadNumber(f"the number {text[:40]} is beyond float range")
    return value


def _checked_int(text: str) -> int:
    if len(text.lstrip("-")) > _MAX_INT_DIGITS:
        raise _BadNumber(f"an integer of {len(text.lstrip('-'))} digits is beyond float range")
    return int(text)


def _read_bytes(path: Path, max_bytes: int) -> bytes:
    fix_read = "check the path and the file's permissions"
    try:
        if path.is_dir():
            raise InputError("is a folder, not a JSON file", path=path, fix="give the file")
        size = path.stat().st_size
        if size > max_bytes:
            raise InputError(
                f"file of {size / 2**20:.0f} MiB is larger than the {max_bytes / 2**20:.0f} MiB "
                "a JSON input may have",
                path=path,
                fix="split it (one results file per view), or check it is the right file",
            )
        with open(path, "rb") as fh:
            return fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise InputError("file not found", path=path, fix="check the path") from None
    except MemoryError:
        raise InputError("file too large to read into memory", path=path, fix=fix_read) from None
    except OSError as err:
        raise InputError(
            f"cannot read file ({err.__class__.__name__}: {err.strerror or err})",
            path=path,
            fix=fix_read,
        ) from None


def load_json(path: str | Path, max_bytes: int = MAX_JSON_BYTES, allow_nan: bool = False):
    """Parse a JSON file; InputError naming the file when missing, unreadable or malformed.

    Numbers come back as Python ``int`` and finite ``float`` (with ``allow_nan``, floats may
    also be NaN or +-inf); see the module docstring for what is refused. A UTF-8 byte-order
    mark is accepted.
    """
    path = Path(path)
    data = _read_bytes(path, max_bytes)
    if len(data) > max_bytes:  # grew while being read
        raise InputError(
            f"file is larger than the {max_bytes / 2**20:.0f} MiB a JSON input may have",
            path=path,
            fix="split it, or check it is the right file",
        )
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(
            f"not UTF-8 text (byte {err.start} is {data[err.start : err.start + 1]!r})",
            path=path,
            fix="check it is a text JSON file, or re-export it as UTF-8",
        ) from None
    return parse_json(text, path, allow_nan)


def parse_json(
    text: str,
    path: str | Path,
    allow_nan: bool = False,
    error: type[CloseCapError] = InputError,
):
    """Parse the JSON ``text`` read from ``path``, refusing what :func:`load_json` refuses
    (see the module docstring) as ``error`` (an :class:`InputError` by default; the
    calibration readers pass :class:`~closecap.errors.CalibrationError`)."""
    fix = "re-export the file or delete it if it is a partial write"
    try:
        if allow_nan:
            return json.loads(text, parse_int=_checked_int)
        return json.loads(
            text,
            parse_constant=_reject_constant,
            parse_float=_checked_float,
            parse_int=_checked_int,
        )
    except json.JSONDecodeError as err:
        raise error(
            f"malformed JSON at line {err.lineno} column {err.colno}: {err.msg}",
            path=path,
            fix=fix,
        ) from None
    except _BadNumber as err:
        raise error(
            str(err),
            path=path,
            fix="write finite numbers (0 with confidence 0 for a keypoint not detected)",
        ) from None
    except RecursionError:
        raise error(
            "JSON nested too deeply to read", path=path, fix="check the file is not corrupted"
        ) from None
    except MemoryError:
        raise error("JSON too large to parse in the memory available", path=path, fix=fix) from None


def json_ready(obj):
    """A copy of ``obj`` that ``json.dumps`` takes: NumPy scalars/arrays and tuples become
    Python numbers and lists, dict keys strings."""

    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj
