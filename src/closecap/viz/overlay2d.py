"""2D skeleton drawing on camera images: detections (``closecap detect --overlays``) and tracked
identities (``closecap track --overlays``). Colours come from :mod:`closecap.viz.colors` only.

Images are BGR ``(H, W, 3)`` uint8 as OpenCV reads them; keypoints are COCO23 rows
``(23, 3)`` of x, y in pixels of the distorted image and a confidence.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from closecap.keypoints import COCO23_LIMBS
from closecap.types import FrameDetections, FrameTracks, Person2D
from closecap.viz.colors import UNASSIGNED_BGR, person_bgr

_FONT = cv2.FONT_HERSHEY_SIMPLEX


def draw_skeleton(
    image: np.ndarray,
    keypoints: np.ndarray,
    colour: tuple[int, int, int],
    thickness: int,
    min_conf: float,
) -> None:
    """Draw limbs and joints of one ``(23, 3)`` skeleton into ``image`` in place.

    Limbs whose two ends have a confidence of at least ``min_conf`` are drawn, and those joints.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    ok = kp[:, 2] >= min_conf
    for a, b in COCO23_LIMBS:
        if ok[a] and ok[b]:
            pa = (int(kp[a, 0]), int(kp[a, 1]))
            pb = (int(kp[b, 0]), int(kp[b, 1]))
            cv2.line(image, pa, pb, colour, thickness, cv2.LINE_AA)
    for x, y, _ in kp[ok]:
        cv2.circle(image, (int(x), int(y)), thickness + 1, colour, -1, cv2.LINE_AA)


def _text(image: np.ndarray, text: str, at: tuple[int, int], scale: float, colour, thick: int):
    cv2.putText(image, text, at, _FONT, scale, colour, thick, cv2.LINE_AA)


def draw_people(
    image: np.ndarray, people: Sequence[Person2D], min_conf: float = 0.3, label: str | None = None
) -> np.ndarray:
    """A copy of ``image`` with each detected person's limbs, joints, box and score.

    Keypoints below ``min_conf`` are not drawn. Person ``n`` of the list gets palette colour ``n``.
    """
    out = image.copy()
    thick = max(2, round(max(image.shape[:2]) / 500))
    for n, p in enumerate(people):
        col = person_bgr(n)
        draw_skeleton(out, p.keypoints, col, thick, min_conf)
        if p.box is not None:
            x0, y0, x1, y1 = (int(v) for v in p.box)
            cv2.rectangle(out, (x0, y0), (x1, y1), col, thick)
            _text(out, f"{n}:{p.score:.2f}", (x0 + 4, max(y0 - 8, 20)), thick * 0.5, col, thick)
    if label:
        _text(out, label, (10, 40), thick * 0.6, (255, 255, 255), thick)
    return out


def draw_tracks(
    image: np.ndarray,
    view: int,
    tracks: FrameTracks,
    detections: FrameDetections | None = None,
) -> np.ndarray:
    """A copy of ``image`` with view ``view`` of a frame's tracks, each in its identity's colour.

    Identities carried over from earlier frames (no detection in this view) are drawn thin;
    detections given no identity are drawn thin and grey.
    """
    out = image.copy()
    s = max(1, round(max(out.shape[:2]) / 640))
    taken = {int(p.detection_index[view]) for p in tracks.people}
    if detections is not None:
        for i, d in enumerate(detections.views[view]):
            if i not in taken:
                draw_skeleton(out, d.keypoints, UNASSIGNED_BGR, s, min_conf=0.1)
    for p in tracks.people:
        kp = p.keypoints2d[view]
        if not (kp[:, 2] > 0).any():
            continue
        col = person_bgr(p.id)
        carried = p.detection_index[view] < 0
        draw_skeleton(out, kp, col, s if carried else 2 * s, min_conf=0.1)
        ok = kp[:, 2] > 0.1
        if ok.any():
            x, y = kp[ok, 0].mean(), kp[ok, 1].min() - 10 * s
            _text(out, str(p.id), (int(x), int(max(y, 20 * s))), 1.2 * s, col, 3 * s)
    _text(out, f"frame {tracks.frame}", (10 * s, 30 * s), 0.8 * s, (255, 255, 255), 2 * s)
    return out
