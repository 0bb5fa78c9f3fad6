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


def person_from_flat(
    values,
    path: str | Path,
    layout: str | None = None,
    box=None,
    score: float | None = None,
    what: str = "a person's keypoints",
) -> tuple[Person2D, str]:
    """Parse one person's flat keypoint list into a COCO23 Person2D.

    values: flat list of K*3 numbers (x, y in pixels, confidence).
    box: (4,) x0, y0, x1, y1 or None. score: person score; None = the mean
        confidence of the detected keypoints (a stand-in for formats without one).
    Returns the person and the layout name found.
    """
    try:
        arr = np.asarray(values, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(
            f"{what} is not a list of numbers", path=path, fix="check the file is not corrupted"
        ) from None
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
    far = (np.abs(kps[:, :2]) > MAX_ABS_PIXEL).any(axis=1) & (kps[:, 2] > 0)
    if far.any():
        log.warning(
            "%s: %d keypoint(s) more than %g px from the origin treated as not detected",
            path,
            int(far.sum()),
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
    if box is not None:
        try:
            box = np.asarray(box, dtype=float).reshape(4)
        except (TypeError, ValueError):
            raise InputError(
                f"{what}: box must be 4 numbers x0, y0, x1, y1",
                path=path,
                fix="check the file is not corrupted",
            ) from None
        if not np.isfinite(box).all():
            log.warning("%s: box with NaN/inf ignored", path)
            box = None
    if score is None:
        ok = kps[:, 2] > 0
        score = float(kps[ok, 2].mean()) if ok.any() else 0.0
    else:
        try:
            score = float(score)
        except (TypeError, ValueError):
            raise InputError(
                f"{what}: score is not a number", path=path, fix="check the file"
            ) from None
        if not np.isfinite(score):
            log.warning("%s: NaN person score treated as 0", path)
            score = 0.0
    return Person2D(keypoints=kps, box=box, score=score), name


def person_to_flat(person: Person2D, layout: str) -> list[float]:
    """One person's COCO23 keypoints as a flat x, y, c list in ``layout``."""
    kps = np.asarray(person.keypoints, dtype=float)
    return [float(v) for v in from_coco23(kps, layout).reshape(-1)]
