"""File-name helpers: natural sort, tolerant matching of view folders to cameras, and the
rule for names (camera / view names) that become one part of a path."""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

from closecap.errors import InputError

_NUM = re.compile(r"(\d+)")
# Decorations that tools add to a view folder's name (``cam01_json``, ``cam01_keypoints``...).
_DECORATION = re.compile(
    r"(^|[_\-. ])(json|keypoints|openpose|alphapose|pose|poses|2d|img|imgs|images|frames|"
    r"video|videos|mp4|avi|mov)(?=$|[_\-. ])",
    re.IGNORECASE,
)


# A camera or view name becomes one file or folder name (``keypoints/<name>/``,
# ``overlays/<name>.mp4``). Allowed: letters and digits of any script, ``_``, ``-`` and ``.``;
# the first character a letter, digit or ``_`` (no ``.``: hidden files, ``..``; no ``-``:
# options); at most MAX_NAME_CHARS characters.
MAX_NAME_CHARS = 64
SAFE_NAME_RULE = (
    "use letters, digits, '_', '-' and '.' (not first), "
    f"at most {MAX_NAME_CHARS} characters, one name per camera"
)


def unsafe_name_reason(name: object) -> str | None:
    """Why ``name`` cannot be used as a single file / folder name, or None when it can."""
    if not isinstance(name, str):
        return f"it is a {type(name).__name__}, not text"
    if not name:
        return "it is empty"
    if len(name) > MAX_NAME_CHARS:
        return f"it is longer than {MAX_NAME_CHARS} characters"
    if "\ufffd" in name:
        return "it holds bytes that are not UTF-8"
    if name[0] in ".-":
        return f"it starts with {name[0]!r}"
    bad = sorted({ch for ch in name if not (ch.isalnum() or ch in "_-.")})
    if bad:
        shown = ", ".join(repr(ch) for ch in bad[:5])
        return f"it holds {shown}" + (" ..." if len(bad) > 5 else "")
    return None


def path_component(name: str, what: str = "camera name") -> str:
    """``name`` when it can be one part of a path; InputError otherwise.

    The check at the writing edge, wherever a camera or view name becomes part of an output
    path (``OUT/<name>/...``): no separators (``/``, ``\\``), no NUL or other control
    characters, not empty, ``.`` or ``..``, so that no name can write outside the output
    folder. Calibration readers apply the stricter :func:`unsafe_name_reason` rule.
    """
    if (
        not isinstance(name, str)
        or name in ("", ".", "..")
        or "/" in name
        or "\\" in name
        or not name.isprintable()
    ):
        raise InputError(
            f"{what} {ascii(name)} cannot be part of a file path",
            fix=SAFE_NAME_RULE,
        )
    return name


def natural_key(text: str) -> tuple:
    """Sort key that orders embedded numbers by value: ``f2 < f10``."""
    parts = _NUM.split(str(text))
    return tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts))


def natural_sorted(items, key=lambda x: x):
    """``sorted`` with :func:`natural_key` applied to ``str(key(item))``."""
    return sorted(items, key=lambda it: natural_key(str(key(it))))


def _normalized(name: str) -> str:
    out = _DECORATION.sub(r"\1", name)
    return re.sub(r"[_\-. ]+", "", out).lower()


def _numbers(name: str) -> tuple[int, ...]:
    return tuple(int(n) for n in _NUM.findall(name))


def _last_number(name: str) -> tuple[int, ...]:
    nums = _numbers(name)
    return nums[-1:] if nums else ()


def match_names(
    cameras: Sequence[str],
    entries: Sequence[str],
    where: str | Path,
    what: str = "folder",
) -> dict[str, str]:
    """Match every camera name to exactly one entry (folder / file stem) name.

    Rules, tried in order, each accepting only one-to-one matches among what is
    still unmatched: the exact name; the name without decorations such as
    ``_json`` / ``_keypoints`` and separators, case-insensitive (``cam01`` =
    ``Cam01_json``); the same sequence of numbers (``cam01`` = ``1`` =
    ``camera_1``); the same last number. Raises InputError listing both sets when
    a camera has no entry or an entry matches no camera.

    Returns {camera name: entry name}.
    """
    result: dict[str, str] = {}
    cams = [c for c in cameras]
    left = [e for e in entries]
    for key in (str, _normalized, _numbers, _last_number):
        cam_keys = {c: key(c) for c in cams if c not in result}
        ent_keys: dict = {}
        for e in left:
            ent_keys.setdefault(key(e), []).append(e)
        cam_count: dict = {}
        for k in cam_keys.values():
            cam_count[k] = cam_count.get(k, 0) + 1
        for cam, k in cam_keys.items():
            if k in ((), "") or cam_count[k] != 1:
                continue
            match = ent_keys.get(k, [])
            if len(match) == 1:
                result[cam] = match[0]
                left.remove(match[0])
    missing = [c for c in cams if c not in result]
    if missing or left:
        parts = []
        if missing:
            parts.append(f"no {what} for camera(s) {', '.join(missing)}")
        if left:
            parts.append(f"{what}(s) {', '.join(left)} match no camera")
        raise InputError(
            "; ".join(parts)
            + f" (cameras: {', '.join(cams) or '-'}; {what}s: {', '.join(entries) or '-'})",
            path=where,
            fix=f"name each {what} after its camera (e.g. cam01 or cam01_json), "
            "or remove the extra ones",
        )
    return result
