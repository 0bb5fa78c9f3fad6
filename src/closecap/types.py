"""Typed records exchanged between the pipeline's stages.

Shapes follow one notation: ``V`` views, ``P`` people, ``K`` keypoints (23, see
:mod:`closecap.keypoints`), ``J`` body joints, ``B`` batch. 2D is in pixels of
the (distorted) camera image, 3D in metres in the calibration's world frame.
Arrays are NumPy float64 unless stated.

Stages:  detect -> :class:`FrameDetections`  -> track -> :class:`FrameTracks`
         -> fit -> :class:`FrameBodies` -> export.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Person2D:
    """One detected person in one image.

    keypoints: (K, 3) x, y in pixels and confidence in [0, 1]; a keypoint that
        was not detected has confidence 0 (its x, y are then meaningless).
    box: (4,) x0, y0, x1, y1 in pixels, or None when the source gave none.
    score: detector score of the whole person in [0, 1].
    """

    keypoints: np.ndarray
    box: np.ndarray | None = None
    score: float = 1.0

    def bbox(self, min_conf: float = 0.05) -> np.ndarray:
        """The box if given, else the tight box of confident keypoints; (4,)."""
        if self.box is not None:
            return np.asarray(self.box, dtype=float)
        ok = self.keypoints[:, 2] > min_conf
        if not ok.any():
            return np.zeros(4)
        xy = self.keypoints[ok, :2]
        return np.concatenate([xy.min(0), xy.max(0)])


@dataclass(frozen=True)
class FrameDetections:
    """All detections of one frame: ``views[v]`` is the unordered people of view v.

    View order is the camera order of the run's calibration.
    """

    frame: int
    views: tuple[tuple[Person2D, ...], ...]


@dataclass(frozen=True)
class TrackedPerson:
    """One identified person in one frame.

    id: identity, stable over the sequence (0, 1, 2, ...).
    detection_index: (V,) index into ``FrameDetections.views[v]`` or -1 where
        the person was not assigned a detection in view v.
    keypoints2d: (V, K, 3) the assigned 2D keypoints (confidence 0 where none).
    keypoints3d: (K, 4) robustly triangulated x, y, z in metres and a
        confidence in [0, 1] (0 = not triangulated).
    """

    id: int
    detection_index: np.ndarray
    keypoints2d: np.ndarray
    keypoints3d: np.ndarray


@dataclass(frozen=True)
class FrameTracks:
    frame: int
    people: tuple[TrackedPerson, ...]


@dataclass(frozen=True)
class BodyParams:
    """SMPL-format parameters of one person in one frame (EasyMocap convention).

    poses: (J*3,) axis-angle per joint relative to its parent, radians; the
        first three (root) are kept zero and the global rotation lives in Rh.
    shapes: (num_betas,) shape coefficients (one vector per person per sequence).
    Rh: (3,) global rotation, axis-angle. Th: (3,) global translation, metres.
    """

    id: int
    poses: np.ndarray
    shapes: np.ndarray
    Rh: np.ndarray
    Th: np.ndarray
    extra: dict = field(default_factory=dict)  # per-person diagnostics (errors, iterations)


@dataclass(frozen=True)
class FrameBodies:
    frame: int
    people: tuple[BodyParams, ...]


@dataclass(frozen=True)
class FrameMasks:
    """Foreground masks of one frame: ``views[v]`` is a (h, w) uint8 image (1 = a person,
    0 = background) of view v at ``scale`` times the camera's resolution, in the
    (distorted) camera image; None where the view has no mask (e.g. a moving camera)."""

    frame: int
    views: tuple[np.ndarray | None, ...]
    scale: float
