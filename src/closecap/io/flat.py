"""Flat ``x, y, c, x, y, c, ...`` keypoint lists <-> :class:`closecap.types.Person2D`.

Shared by the OpenPose, AlphaPose and COCO-results readers: checks the length
against the known layouts, converts to COCO23 and turns NaN or infinite values
into "not detected" (confidence 0) with a warning instead of crashing.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.io.layouts import LAYOUTS, detect_layout, from_coco23, get_layout, to_coco23
from closecap.types import Person2D

log = logging.getLogger(__name__)

MAX_ABS_PIXEL = 1e5  # a keypoint coordinate beyond this is not a detection

_KNOWN_LENGTHS = ", ".join(f"{lay.numbers_per_person} ({name})" for name, lay in LAYOUTS.items())


def resolve_layout(num_numbers: int, layout: str | None, path: str | Path, what: str) -> str:
    """Layout name for a flat list of ``num_numbers`` values, checking an explicit ``layout``.

    Raises InputError naming ``path`` when the length fits no layout (or not the
    one asked for).
    """
    if layout is not None:
        try:
            lay = get_layout(layout)
        except ValueError as err:
            raise InputError(str(err), path=path, fix="pass a known --layout") from None
        if num_numbers != lay.numbers_per_person:
            raise InputError(
                f"{what} has {num_numbers} numbers but layout {lay.name} needs "
                f"{lay.numbers_per_person}",
                path=path,
                fix="drop the layout override to detect it from the length, or pick the right one",
            )
        return lay.name
    name = detect_layout(num_numbers)
    if name is None:
        raise InputError(
            f"{what} has {num_numbers} numbers, which matches no keypoint layout "
            f"(x, y, c per joint; known lengths: {_KNOWN_LENGTHS})",
            path=path,
            fix="check the file was written by a supported detector, or pass --layout",
        )
    return name


def _is_number(v) -> bool:
    return type(v) in (int, float) or (
        isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
    )


_FLAT_FIX = "a flat list x, y, c, x, y, c, ... of numbers is expected; check the file"


def flat_numbers(values, path: str | Path, what: str, fix: str = _FLAT_FIX) -> np.ndarray:
    """``values`` as a 1-D float array; InputError unless it is a flat list of numbers.

    Refused (the file is not what it claims to be): a number, string, object or ``null``
    where the list belongs, nested lists, booleans or strings among the numbers, and numbers
    beyond float range.
    """
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if not isinstance(values, (list, tuple)):
        raise InputError(f"{what} is {kind_of(values)}, not a list of numbers", path=path, fix=fix)
    if not all(type(v) is float or type(v) is int for v in values):  # JSON's own: fast
        for j, v in enumerate(values):
            if not _is_number(v):
                raise InputError(f"{what}[{j}] is {kind_of(v)}, not a number", path=path, fix=fix)
    try:
        arr = np.asarray(values, dtype=float).reshape(-1)
    except (OverflowError, TypeError, ValueError):
        raise InputError(f"{what} holds numbers beyond float range", path=path, fix=fix) from None
    return arr


def kind_of(v) -> str:
    """A short description of a JSON value's type, for messages."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, (list, tuple)):
        return "a list"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__


def read_box(box, path: str | Path, what: str, xywh: bool = False) -> np.ndarray | None:
    """A detection box as (4,) x0, y0, x1, y1 pixels, or None (with a warning) when unusable.

    box: 4 numbers, ``x0, y0, x1, y1`` or (``xywh``) ``x, y, width, height``. Not a list of
    4 numbers: InputError. NaN/inf, beyond :data:`MAX_ABS_PIXEL` or of negative size: the
    box is dropped with a warning (the person stays, its box is then taken from keypoints).
    """
    if box is None:
        return None
    arr = flat_numbers(box, path, what, fix="a box is 4 numbers")
    if arr.size != 4:
        raise InputError(
            f"{what} has {arr.size} numbers, not 4",
            path=path,
            fix="a box is x0, y0, x1, y1 (or x, y, w, h in AlphaPose/COCO results)",
        )
    if xywh:
        arr = np.array([arr[0], arr[1], arr[0] + arr[2], arr[1] + arr[3]])
    if not np.isfinite(arr).all() or (np.abs(arr) > MAX_ABS_PIXEL).any():
        log.warning("%s: %s with NaN/inf or beyond %g px ignored", path, what, MAX_ABS_PIXEL)
        return None
    if arr[2] < arr[0] or arr[3] < arr[1]:
        log.warning("%s: %s of negative size ignored", path, what)
        return None
    return arr


def read_score(score, path: str | Path, what: str) -> float:
    """A person score: a number; NaN/inf become 0 and values outside [0, 1] are kept as
    given (AlphaPose writes sums above 1). Not a number: InputError."""
    if not _is_number(score):
        raise InputError(
            f"{what} is {kind_of(score)}, not a number", path=path, fix="check the file"
        )
    score = float(score)
    if not np.isfinite(score):
        log.warning("%s: %s NaN/inf treated as 0", path, what)
        return 0.0
    return score


def person_from_flat(
    values,
    path: str | Path,
    layout: str | None = None,
    box=None,
    score: float | None = None,
    what: str = "a person's keypoints",
    box_xywh: bool = False,
    person: str = "the person",
    box_name: str = "box",
    score_name: str = "score",
) -> tuple[Person2D, str]:
    """Parse one person's flat keypoint list into a COCO23 Person2D.

    values: flat list of K*3 numbers (x, y in pixels, confidence).
    box: 4 numbers x0, y0, x1, y1 (``box_xywh``: x, y, w, h) or None; see :func:`read_box`.
    score: person score; None = the mean confidence of the detected keypoints (a stand-in
        for formats without one).
    what / person, box_name, score_name: how messages name the keypoint list, the person
        and the file's keys for box and score (``people[0]``, ``closecap_box``).
    Returns the person and the layout name found. Structural faults (not a flat list of
    numbers, a length no layout has) raise InputError; unusable values of a well-formed
    list (NaN/inf, beyond any image, confidence outside [0, 1]) are neutralised with a
    warning (docs/formats.md, "Hostile and damaged files").
    """
    arr = flat_numbers(values, path, what)
    name = resolve_layout(arr.size, layout, path, what)
    kps = to_coco23(arr.reshape(-1, 3), name)
    bad = ~np.isfinite(kps).all(axis=1)
    if bad.any():
        log.warning(
            "%s: %d keypoint(s) with NaN/inf values treated as not detected (confidence 0)",
            path,
            int(bad.sum()),
        )
        kps[bad] = 0.0
    # Coordinates beyond any real image (|x| or |y| > 1e5 px) are garbage, not a detection.
    far = (np.abs(kps[:, :2]) > MAX_ABS_PIXEL).any(axis=1)
    if (far & (kps[:, 2] > 0)).any():
        log.warning(
            "%s: %d keypoint(s) more than %g px from the origin treated as not detected",
            path,
            int((far & (kps[:, 2] > 0)).sum()),
            MAX_ABS_PIXEL,
        )
    kps[far] = 0.0
    # Confidences are [0, 1] in every record (Person2D); some exporters write a 0-100 scale or
    # raw heatmap peaks slightly above 1: clip, and say so when it is more than rounding.
    if kps[:, 2].max(initial=0.0) > 1.0 + 1e-6:
        log.warning(
            "%s: keypoint confidences above 1 (max %.3g) clipped to 1", path, float(kps[:, 2].max())
        )
    kps[:, 2] = np.clip(kps[:, 2], 0.0, 1.0)
    box = read_box(box, path, f"{person} {box_name}", xywh=box_xywh)
    if score is None:
        ok = kps[:, 2] > 0
        score = float(kps[ok, 2].mean()) if ok.any() else 0.0
    else:
        score = read_score(score, path, f"{person} {score_name}")
    return Person2D(keypoints=kps, box=box, score=score), name


def person_to_flat(person: Person2D, layout: str) -> list[float]:
    """One person's COCO23 keypoints as a flat x, y, c list in ``layout``."""
    kps = np.asarray(person.keypoints, dtype=float)
    return [float(v) for v in from_coco23(kps, layout).reshape(-1)]
