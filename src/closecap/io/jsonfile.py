"""Reading JSON files with one-line errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path

from closecap.errors import InputError


def load_json(path: str | Path):
    """Parse a JSON file; InputError naming the file when missing, unreadable or malformed."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("file not found", path=path, fix="check the path") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(
            f"cannot read file ({err.__class__.__name__}: {err})",
            path=path,
            fix="check the file's permissions and that it is a text JSON file",
        ) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(
            f"malformed JSON at line {err.lineno} column {err.colno}: {err.msg}",
            path=path,
            fix="re-export the file or delete it if it is a partial write",
        ) from None


def json_ready(obj):
    """A copy of ``obj`` that ``json.dumps`` takes: NumPy scalars/arrays and tuples become
    Python numbers and lists, dict keys strings."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj
