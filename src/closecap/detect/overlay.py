"""Draw detected people (skeleton, box, score) onto an image, for checking detections."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from closecap.keypoints import COCO23_LIMBS
from closecap.types import Person2D

# BGR colours cycled over people.
_COLOURS = (
    (0, 200, 255),
    (255, 120, 0),
    (60, 220, 60),
    (200, 60, 255),
    (0, 80, 255),
    (255, 255, 0),
    (128, 128, 255),
    (0, 255, 160),
)


def draw_people(
    image: np.ndarray, people: Sequence[Person2D], min_conf: float = 0.3, label: str | None = None
) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) BGR with each person's limbs, joints, box and score.

    Keypoints below ``min_conf`` are not drawn. Colours cycle per person (list order).
    """
    out = image.copy()
    thick = max(2, round(max(image.shape[:2]) / 500))
    for n, p in enumerate(people):
        col = _COLOURS[n % len(_COLOURS)]
        kp = p.keypoints
        for a, b in COCO23_LIMBS:
            if kp[a, 2] >= min_conf and kp[b, 2] >= min_conf:
                cv2.line(
                    out,
                    (int(kp[a, 0]), int(kp[a, 1])),
                    (int(kp[b, 0]), int(kp[b, 1])),
                    col,
                    thick,
                    cv2.LINE_AA,
                )
        for x, y, c in kp:
            if c >= min_conf:
                cv2.circle(out, (int(x), int(y)), thick + 2, col, -1, cv2.LINE_AA)
        if p.box is not None:
            x0, y0, x1, y1 = (int(v) for v in p.box)
            cv2.rectangle(out, (x0, y0), (x1, y1), col, thick)
            cv2.putText(
                out,
                f"{n}:{p.score:.2f}",
                (x0 + 4, max(y0 - 8, 20)),
                cv2.FONT_HERSHEY_SIMPLEX,
                thick * 0.5,
                col,
                thick,
                cv2.LINE_AA,
            )
    if label:
        cv2.putText(
            out,
            label,
            (10, 40),
            cv2.FONT_HERSHEY_SIMPLEX,
            thick * 0.6,
            (255, 255, 255),
            thick,
            cv2.LINE_AA,
        )
    return out
