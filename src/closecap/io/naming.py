"""File-name helpers: natural sort and tolerant matching of view folders to cameras."""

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
