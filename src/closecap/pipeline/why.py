"""Why a run found nobody although its views have 2D people: the numbers to look at."""

from __future__ import annotations

import itertools

import numpy as np

from closecap.cameras import Rig

_MAX_FRAMES = 50  # frames looked at for 2D people (the first ones of the run)


def _pair_distance(rig: Rig, a: int, b: int, pa, pb, min_conf: float) -> float:
    """Median epipolar distance (normalised by the focal length) of the keypoints two
    detections of views ``a`` and ``b`` share, or inf when they share fewer than 3."""
    ka, kb = np.asarray(pa.keypoints, float), np.asarray(pb.keypoints, float)
    ok = (ka[:, 2] > min_conf) & (kb[:, 2] > min_conf)
    ok &= np.isfinite(ka[:, :2]).all(1) & np.isfinite(kb[:, :2]).all(1)
    if ok.sum() < 3:
        return float("inf")
    xa = rig.undistort(ka[ok, :2][None], views=np.array([a]))[0]
    xb = rig.undistort(kb[ok, :2][None], views=np.array([b]))[0]
    return float(np.median(rig.epipolar_distance(a, b, xa, xb, normalized=True)))


def no_people_reason(source, frames: range, cams, track_cfg) -> str | None:
    """A one-line explanation when the views hold 2D people but nobody was associated.

    Looks at the first frames of ``frames`` (at most 50) for a frame where two views or
    more have people, and reports, over the pairs of views, the closest epipolar distance
    between their people (normalised units, as ``track.epipolar_threshold``) against the
    threshold; None when no view has 2D people (the detector found nobody).
    """
    rig = cams if isinstance(cams, Rig) else Rig.from_cameras(cams)
    seen = 0
    for f in list(frames)[:_MAX_FRAMES]:
        fd = source[f]
        counts = [len(v) for v in fd.views]
        seen += sum(counts)
        with_people = [v for v, c in enumerate(counts) if c]
        if len(with_people) < 2:
            continue
        best = []
        for a, b in itertools.combinations(with_people, 2):
            d = min(
                _pair_distance(rig, a, b, pa, pb, track_cfg.min_keypoint_conf)
                for pa in fd.views[a]
                for pb in fd.views[b]
            )
            if np.isfinite(d):
                best.append(d)
        if not best:
            continue
        near = sum(d <= track_cfg.epipolar_threshold for d in best)
        return (
            f"2D people were found (frame {f}: {sum(counts)} in {len(with_people)} views) but "
            f"nobody was associated: the closest people of two views lie "
            f"{min(best):.3f}..{max(best):.3f} apart (epipolar distance / focal length, "
            f"{near} of {len(best)} view pairs within track.epipolar_threshold "
            f"{track_cfg.epipolar_threshold:g}; new people need track.min_views_new "
            f"{track_cfg.min_views_new} views); check that the calibration is that of these "
            "views (camera names, image size, units)"
        )
    if seen:
        return (
            "2D people were found but never in two views of one frame: people need "
            f"track.min_views {track_cfg.min_views} views (new ones min_views_new "
            f"{track_cfg.min_views_new}); check that the views are synchronized"
        )
    return None
