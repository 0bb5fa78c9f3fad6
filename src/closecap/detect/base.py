"""The detector protocol and the decoding of YOLO pose outputs into :class:`Person2D`.

A detector maps one BGR image to the people in it, keypoints in the project's
COCO23 layout (:mod:`closecap.keypoints`): COCO-17 from the model, the six foot
rows at confidence 0 (YOLO pose models have no feet).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from closecap.detect.geometry import nms, xywh_to_xyxy
from closecap.keypoints import NUM_KEYPOINTS
from closecap.types import Person2D


@runtime_checkable
class Detector(Protocol):
    """Anything with ``detect(image) -> list[Person2D]``.

    image: (H, W, 3) BGR uint8, as OpenCV decodes it. Returns the people found,
    by descending score; keypoints (23, 3) in pixels of ``image``, box (4,)
    x0, y0, x1, y1 pixels, score in [0, 1].
    """

    name: str

    def detect(self, image: np.ndarray) -> list[Person2D]: ...


class ImageMap(Protocol):
    """Model input pixels -> image pixels: a :class:`~closecap.detect.geometry.Letterbox`
    or a :class:`~closecap.detect.crops.Crop`; ``src_size`` (w, h) of the image."""

    @property
    def src_size(self) -> tuple[int, int]: ...

    def to_image(self, xy: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class DetectConfig:
    """Post-processing settings shared by the back-ends.

    conf: minimum person score kept. iou: NMS box overlap above which the weaker
    of two candidates is dropped - if their skeletons also agree (keypoint OKS >
    ``oks``; None = plain box NMS). On the Pose2Sim demo every candidate that box
    NMS removes has OKS >= 0.72 with the kept one, so 0.5 changes nothing there
    but keeps two people in close contact whose boxes overlap. max_people: most
    people kept per image.
    long_side: model input size along the image's longer side, pixels (the
    shorter side follows the aspect ratio, rounded up to a multiple of 32).
    """

    conf: float = 0.25
    iou: float = 0.7
    oks: float | None = 0.5
    max_people: int = 50
    long_side: int = 640

    def __post_init__(self):
        if not 0.0 <= self.conf <= 1.0:
            raise ValueError(f"conf must be in [0, 1], got {self.conf}")
        if not 0.0 < self.iou <= 1.0:
            raise ValueError(f"iou must be in (0, 1], got {self.iou}")


def decode_pose_output(
    raw: np.ndarray, box: ImageMap, config: DetectConfig, num_keypoints: int = 17
) -> list[Person2D]:
    """People from one YOLO pose output.

    raw: (4 + 1 + num_keypoints*3, A) per anchor: box centre x, y, width,
        height and keypoints x, y in model-input pixels, person score and
        keypoint visibilities in [0, 1] (ultralytics' ONNX layout, batch removed).
    box: the letterbox or crop that made the input (maps back to image pixels).
    Returns Person2D in COCO23, boxes clipped to the image, by descending score.
    """
    raw = np.asarray(raw)
    scores = raw[4]
    idx = np.flatnonzero(scores > config.conf)
    if idx.size == 0:
        return []
    cand = raw[:, idx].T.astype(np.float64)  # (M, 56)
    boxes = xywh_to_xyxy(cand[:, :4])
    kps = cand[:, 5 : 5 + num_keypoints * 3].reshape(-1, num_keypoints, 3)
    keep = nms(
        boxes, cand[:, 4], config.iou, config.max_people, keypoints=kps, oks_threshold=config.oks
    )
    w, h = box.src_size
    people = []
    for k in keep:
        xyxy = box.to_image(boxes[k].reshape(2, 2)).reshape(4)
        xyxy = np.clip(xyxy, 0, [w, h, w, h])
        kp = kps[k]
        out = np.zeros((NUM_KEYPOINTS, 3))
        out[:num_keypoints, :2] = box.to_image(kp[:, :2])
        out[:num_keypoints, 2] = np.clip(kp[:, 2], 0.0, 1.0)
        people.append(Person2D(keypoints=out, box=xyxy, score=float(cand[k, 4])))
    return people
