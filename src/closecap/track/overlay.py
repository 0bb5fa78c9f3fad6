"""Overlay images: each view's skeletons coloured by identity, with the id number."""

from __future__ import annotations

import cv2
import numpy as np

from closecap.keypoints import COCO23_LIMBS
from closecap.types import FrameDetections, FrameTracks

PALETTE = (
    (60, 76, 231),
    (113, 204, 46),
    (219, 152, 52),
    (15, 196, 241),
    (182, 89, 155),
    (34, 126, 230),
    (160, 160, 20),
    (94, 73, 52),
)


def id_colour(i: int) -> tuple[int, int, int]:
    """BGR colour of identity ``i``."""
    return PALETTE[i % len(PALETTE)]


def _skeleton(img, kp, colour, thickness, min_conf=0.1):
    for a, b in COCO23_LIMBS:
        if kp[a, 2] > min_conf and kp[b, 2] > min_conf:
            cv2.line(
                img,
                tuple(int(x) for x in kp[a, :2]),
                tuple(int(x) for x in kp[b, :2]),
                colour,
                thickness,
                cv2.LINE_AA,
            )
    for k in kp:
        if k[2] > min_conf:
            cv2.circle(img, (int(k[0]), int(k[1])), thickness + 1, colour, -1, cv2.LINE_AA)


def draw_tracks(
    image: np.ndarray,
    view: int,
    tracks: FrameTracks,
    detections: FrameDetections | None = None,
) -> np.ndarray:
    """Draw view ``view`` of a frame's tracks on a copy of ``image`` (BGR).

    Detections not given an identity are drawn thin and grey.
    """
    out = image.copy()
    s = max(1, round(max(out.shape[:2]) / 640))
    taken = {int(p.detection_index[view]) for p in tracks.people}
    if detections is not None:
        for i, d in enumerate(detections.views[view]):
            if i not in taken:
                _skeleton(out, np.asarray(d.keypoints), (150, 150, 150), s)
    for p in tracks.people:
        kp = p.keypoints2d[view]
        if not (kp[:, 2] > 0).any():
            continue
        col = id_colour(p.id)
        carried = p.detection_index[view] < 0
        _skeleton(out, kp, col, s if carried else 2 * s)
        ok = kp[:, 2] > 0.1
        if ok.any():
            x, y = kp[ok, 0].mean(), kp[ok, 1].min() - 10 * s
            cv2.putText(
                out,
                str(p.id),
                (int(x), int(max(y, 20 * s))),
                cv2.FONT_HERSHEY_SIMPLEX,
                1.2 * s,
                col,
                3 * s,
                cv2.LINE_AA,
            )
    cv2.putText(
        out,
        f"frame {tracks.frame}",
        (10 * s, 30 * s),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.8 * s,
        (255, 255, 255),
        2 * s,
        cv2.LINE_AA,
    )
    return out
