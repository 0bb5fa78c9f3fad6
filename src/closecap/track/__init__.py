"""Multi-view multi-person tracking: identities across views and frames, 3D skeletons.

:func:`track_sequence` streams :class:`~closecap.types.FrameTracks`, one per
input frame, in the chosen :class:`TrackConfig` mode (see ``docs/tracking.md``).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence

import numpy as np

from closecap.cameras import Camera, Rig
from closecap.errors import CalibrationError, InputError
from closecap.track.config import MODES, TrackConfig
from closecap.track.holdover import HoldingTracker
from closecap.track.multiview import GeometricTracker
from closecap.track.spatial import SpatioTemporalTracker
from closecap.types import FrameDetections, FrameTracks

__all__ = ["MODES", "TrackConfig", "track_sequence"]


def track_sequence(
    frames: Iterable[FrameDetections],
    cams: Rig | Sequence[Camera],
    config: TrackConfig | None = None,
    images: Iterable[list[np.ndarray | None]] | None = None,
) -> Iterator[FrameTracks]:
    """Label the people of every frame consistently and triangulate them.

    frames: FrameDetections in time order, ``views`` in camera order.
    cams: the V calibrated cameras, a :class:`closecap.cameras.Rig` or the cameras.
    config: parameters (default ``TrackConfig()``, mode "geometric").
    images: optional, one list of V BGR images (H, W, 3) per frame, in step
        with ``frames``; required by mode "paper" (and by "temporal" for the
        paper's ORB similarity; without images it uses keypoint distances).
    Yields one FrameTracks per frame, online (frame t is yielded before frame
    t+1 is read).
    """
    config = config or TrackConfig()
    cams = cams if isinstance(cams, Rig) else list(cams)
    if len(cams) < 2:
        raise CalibrationError(
            f"tracking needs at least 2 calibrated cameras, got {len(cams)}",
            fix="give a calibration with two or more cameras",
        )
    if config.mode == "paper" and images is None:
        raise InputError(
            "tracking mode 'paper' matches image features and needs the images",
            fix="pass the videos (--videos DIR) or use --mode geometric",
        )
    rig = Rig.from_cameras(cams)
    tracker = _make_tracker(rig, config)
    img_iter = iter(images) if images is not None else None
    for fd in frames:
        if len(fd.views) != len(rig):
            raise InputError(
                f"frame {fd.frame} has {len(fd.views)} views but the calibration has "
                f"{len(rig)} cameras",
                fix="give keypoints for every calibrated camera, in calibration order",
            )
        imgs = None
        if img_iter is not None:
            imgs = next(img_iter, None)
            if imgs is None:
                raise InputError(
                    f"the images end before frame {fd.frame}",
                    fix="give as many video frames as keypoint frames",
                )
        yield tracker.step(fd, imgs)


def _make_tracker(rig: Rig, config: TrackConfig):
    if config.mode == "geometric":
        return HoldingTracker(rig, config)
    if config.mode == "none":
        return GeometricTracker(rig, config, temporal=False)

    return SpatioTemporalTracker(rig, config, spatial=config.mode == "paper")
