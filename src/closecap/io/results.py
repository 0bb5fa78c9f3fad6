"""AlphaPose and COCO keypoint *results* files: one JSON list for a whole view.

AlphaPose (``alphapose-results.json``)::

    [{"image_id": "000012.jpg", "category_id": 1, "keypoints": [x, y, c, ...],
      "score": 2.87, "box": [x, y, w, h], "idx": [0]}, ...]

COCO keypoint results (the evaluation server's format, also MMPose's)::

    [{"image_id": 12, "category_id": 1, "keypoints": [x, y, c, ...], "score": 0.93}, ...]

One entry per detected person; entries of one image share ``image_id``.
Frames are the distinct image ids in natural order (``"2.jpg" < "10.jpg"``,
integers by value). Images where nobody was detected have no entry at all, so
they are missing from the frame list: give the detector every image or pass
``allow_uneven`` when views then disagree in length. ``box`` (AlphaPose) or
``bbox`` (COCO) is ``[x, y, width, height]`` and becomes ``x0, y0, x1, y1``.
Entries with a ``category_id`` other than 1 (person) are skipped.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.io.atomic import atomic_write_json
from closecap.io.flat import kind_of, person_from_flat, person_to_flat
from closecap.io.jsonfile import load_json
from closecap.io.layouts import get_layout
from closecap.io.naming import natural_key
from closecap.types import Person2D


def is_results_document(data) -> bool:
    """True when parsed JSON looks like an AlphaPose / COCO results list."""
    return isinstance(data, list) and (
        not data or (isinstance(data[0], dict) and "keypoints" in data[0])
    )


class ResultsFile:
    """A parsed results file; people are converted to COCO23 only when a frame is asked for.

    image_ids: the frames' image ids in natural order. ``frame(i)`` -> people of
    the i-th image. ``style`` is ``"alphapose"`` (entries carry a box or idx, or
    string image ids) or ``"coco"``.
    """

    def __init__(self, path: str | Path, layout: str | None = None, data=None):
        self.path = Path(path)
        self.layout = layout
        data = load_json(self.path, allow_nan=True) if data is None else data
        if not is_results_document(data):
            raise InputError(
                "not an AlphaPose/COCO results file (expected a list of "
                '{"image_id", "keypoints", "score"} objects)',
                path=self.path,
                fix="point to alphapose-results.json or a COCO keypoint results file",
            )
        groups: dict = {}
        alphapose = False
        for i, entry in enumerate(data):
            if not isinstance(entry, dict) or "keypoints" not in entry or "image_id" not in entry:
                raise InputError(
                    f'entry {i} has no "image_id" or "keypoints"',
                    path=self.path,
                    fix="check the file is a complete results file",
                )
            category = entry.get("category_id", 1)
            if type(category) is not int:
                raise InputError(
                    f"entry {i}: category_id is {kind_of(category)}, not an integer",
                    path=self.path,
                    fix="COCO person entries have category_id 1",
                )
            if category != 1:
                continue
            image_id = _image_id(entry["image_id"], self.path, i)
            alphapose |= "box" in entry or "idx" in entry or isinstance(image_id, str)
            groups.setdefault(image_id, []).append(entry)
        self.style = "alphapose" if alphapose else "coco"
        self.image_ids: list = sorted(groups, key=lambda k: natural_key(str(k)))
        self._groups = groups
        self.layouts_found: set[str] = set()

    def __len__(self) -> int:
        return len(self.image_ids)

    def frame(self, index: int) -> tuple[Person2D, ...]:
        """People of the ``index``-th image (COCO23, pixels)."""
        image_id = self.image_ids[index]
        people = []
        for j, entry in enumerate(self._groups[image_id]):
            person, name = person_from_flat(
                entry["keypoints"],
                self.path,
                layout=self.layout,
                box=entry.get("box", entry.get("bbox")),
                score=entry.get("score"),
                what=f"image {image_id!r} person {j} keypoints",
                box_xywh=True,
                person=f"image {image_id!r} person {j}",
                box_name="box" if "box" in entry else "bbox",
            )
            self.layouts_found.add(name)
            people.append(person)
        return tuple(people)


def _image_id(value, path: Path, i: int) -> int | str:
    """An entry's image id: an integer (COCO) or a file name (AlphaPose); else InputError."""
    if type(value) is int or (isinstance(value, str) and value):
        return value
    raise InputError(
        f"entry {i}: image_id is {kind_of(value)}, not an integer or an image file name",
        path=path,
        fix="COCO results use integer image ids, AlphaPose the image's file name",
    )


def read_results_json(
    path: str | Path, layout: str | None = None
) -> list[tuple[object, tuple[Person2D, ...]]]:
    """Read a whole AlphaPose/COCO results file: [(image_id, people), ...] in natural order."""
    res = ResultsFile(path, layout)
    return [(res.image_ids[i], res.frame(i)) for i in range(len(res))]


def results_document(
    frames: Iterable[tuple[object, Sequence[Person2D]]],
    layout: str = "coco17",
    style: str = "coco",
) -> list[dict]:
    """A results list for ``frames`` = [(image_id, people)], keypoints in ``layout``.

    style ``"alphapose"`` adds ``box`` (x, y, w, h) when a person has one.
    """
    name = get_layout(layout).name
    out = []
    for image_id, people in frames:
        for p in people:
            entry = {
                "image_id": image_id,
                "category_id": 1,
                "keypoints": person_to_flat(p, name),
                "score": float(p.score),
            }
            if style == "alphapose" and p.box is not None:
                x0, y0, x1, y1 = (float(v) for v in np.asarray(p.box).reshape(4))
                entry["box"] = [x0, y0, x1 - x0, y1 - y0]
            out.append(entry)
    return out


def write_results_json(
    path: str | Path,
    frames: Iterable[tuple[object, Sequence[Person2D]]],
    layout: str = "coco17",
    style: str = "coco",
) -> Path:
    """Write an AlphaPose/COCO results file atomically (see :func:`results_document`)."""
    return atomic_write_json(path, results_document(frames, layout, style))
