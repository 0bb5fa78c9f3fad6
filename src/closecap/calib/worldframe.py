"""A world frame a user expects for a self-calibrated rig: the floor is z = 0 with z up,
the origin is under the people's mean position, lengths are in metres.

The floor is found from the ankles over time (the plane they walk on, or the body's
vertical axis when the ankles barely move), the scale from the people's limb lengths
(upper arm, forearm, thigh, shank) against the proportions of a body model of a known
height: the given height of each person, or the model's mean height.

The floor's height and the origin are measured on the keypoints seen by at least
:data:`MIN_SUPPORT` cameras, when the caller says how many cameras saw each keypoint and
enough such ankles exist: a keypoint of two views has only the epipolar constraint
behind it, and a bystander at the edge of the volume seen by two cameras (far, on a thin
baseline) triangulates tens of centimetres off. On Pose2Sim's demos such a bystander,
4.6 m from the people and triangulated 20 cm below their floor, put the floor 28 cm
below the people's feet. The up axis and the scale keep every keypoint (the bystander's
body axis and limbs are as good as anyone's, and the scale's median over people must
not change with who is left out).

Conventions of :mod:`closecap.cameras`; points are COCO23 keypoints.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from closecap.cameras import Camera
from closecap.errors import InputError

__all__ = ["BodyProportions", "WorldFrame", "to_world", "person_tracks", "supported"]

_L_SHOULDER, _R_SHOULDER, _L_HIP, _R_HIP, _L_ANKLE, _R_ANKLE = 5, 6, 11, 12, 15, 16
LIMBS = ((5, 7), (7, 9), (6, 8), (8, 10), (11, 13), (13, 15), (12, 14), (14, 16))
# keypoints seen by at least this many cameras set the floor's height and the origin
MIN_SUPPORT = 3
# ... when at least this many such ankle points exist (else every keypoint is used)
MIN_SUPPORTED_ANKLES = 30


@dataclass(frozen=True)
class BodyProportions:
    """A body model's proportions: ``height`` in metres; ``limbs`` (a, b, length /
    height) for keypoint pairs; ``ankle`` = ankle keypoint height above the floor /
    height (standing)."""

    height: float
    limbs: tuple[tuple[int, int, float], ...]
    ankle: float


@dataclass(frozen=True)
class WorldFrame:
    """scale: metres per input unit; heights: (T,) estimated height of each person
    track in metres, largest tracks first; scale_from: where the scale came from
    (a sentence for the user); floor_rms: RMS distance of the low ankle points to
    the floor, metres."""

    scale: float
    heights: tuple[float, ...]
    scale_from: str
    floor_rms: float


def _mid(points: np.ndarray, a: int, b: int) -> np.ndarray:
    return 0.5 * (points[..., a, :] + points[..., b, :])


def person_tracks(points: np.ndarray, max_step: float) -> np.ndarray:
    """(F, Q) track label of each linked person (-1 where no point), linking each
    frame's people to the previous frame's by the nearest centre within ``max_step``.

    points: (F, Q, K, 3). Returns labels 0.. in order of first appearance.
    """
    F, Q = points.shape[:2]
    with np.errstate(invalid="ignore"):
        centre = np.nanmean(np.where(np.isfinite(points), points, np.nan), axis=2)
    labels = np.full((F, Q), -1, dtype=np.intp)
    nxt = 0
    last: dict[int, np.ndarray] = {}  # track -> last centre
    for f in range(F):
        valid = [q for q in range(Q) if np.isfinite(centre[f, q]).all()]
        taken: set[int] = set()
        pairs = sorted(
            (float(np.linalg.norm(centre[f, q] - c)), q, t) for q in valid for t, c in last.items()
        )
        for d, q, t in pairs:
            if d > max_step or labels[f, q] >= 0 or t in taken:
                continue
            labels[f, q] = t
            taken.add(t)
        for q in valid:
            if labels[f, q] < 0:
                labels[f, q] = nxt
                nxt += 1
            last[labels[f, q]] = centre[f, q]
    return labels


def _relative_heights(points: np.ndarray, body: BodyProportions) -> np.ndarray:
    """(F, Q) height of each person in input units, from the median limb ratio."""
    est = []
    for a, b, frac in body.limbs:
        est.append(np.linalg.norm(points[..., a, :] - points[..., b, :], axis=-1) / frac)
    with np.errstate(invalid="ignore"):
        return (
            np.nanmedian(np.stack(est, -1), axis=-1) if est else np.full(points.shape[:2], np.nan)
        )


def to_world(
    cams: Sequence[Camera],
    points: np.ndarray,
    body: BodyProportions,
    heights: Sequence[float] | None = None,
    support: np.ndarray | None = None,
) -> tuple[list[Camera], np.ndarray, WorldFrame]:
    """Move a self-calibrated rig into the floor frame, in metres.

    cams: cameras in an arbitrary frame and scale; points: (F, Q, K, 3) the people's
    keypoints in that frame (NaN where missing).
    heights: None (the model's mean height for everyone), one height in metres for
    everyone, or one per person: the persons followed longest are matched to the
    heights by size (the tallest measured person gets the largest height).
    support: (F, Q, K) number of cameras that saw each point (None: unknown); the floor's
    height and the origin are then measured on the points of at least
    :data:`MIN_SUPPORT` cameras when there are :data:`MIN_SUPPORTED_ANKLES` such ankles.
    Returns (cameras, every point (F, Q, K, 3) in metres, :class:`WorldFrame`).
    """
    with warnings.catch_warnings():  # frames without a limb give NaN, as intended
        warnings.simplefilter("ignore", RuntimeWarning)
        return _to_world(cams, points, body, heights, support)


def supported(points: np.ndarray, support: np.ndarray | None) -> np.ndarray:
    """points (F, Q, K, 3) with those seen by fewer than :data:`MIN_SUPPORT` cameras set
    to NaN, when that leaves :data:`MIN_SUPPORTED_ANKLES` finite ankles; else points."""
    if support is None:
        return points
    strong = np.where((np.asarray(support) >= MIN_SUPPORT)[..., None], points, np.nan)
    ankles = strong[..., [_L_ANKLE, _R_ANKLE], :]
    if int(np.isfinite(ankles).all(-1).sum()) < MIN_SUPPORTED_ANKLES:
        return points
    return strong


def _to_world(cams, points, body, heights, support=None):
    rel = _relative_heights(points, body)
    if not np.isfinite(rel).any():
        raise InputError(
            "no person's arms or legs were triangulated; the scale cannot be measured",
            fix="give frames where people are seen whole by several cameras",
        )
    typical = float(np.nanmedian(rel))
    tracks = person_tracks(points, 0.3 * typical)
    ids, counts = np.unique(tracks[tracks >= 0], return_counts=True)
    ids = ids[np.argsort(-counts)]
    track_rel = np.array([np.nanmedian(np.where(tracks == t, rel, np.nan)) for t in ids])
    if heights is None or len(heights) == 0:
        scale = body.height / typical
        source = (
            f"scale from the default body model's mean height {body.height:.3f} m "
            "(give --person-height for metric accuracy)"
        )
    elif len(heights) == 1:
        scale = float(heights[0]) / typical
        source = f"scale from --person-height {float(heights[0]):.3f} m"
    else:
        n = len(heights)
        ok = np.isfinite(track_rel)
        if ok.sum() < n:
            raise InputError(
                f"{n} person heights given but only {int(ok.sum())} people could be measured",
                fix="give one height for everyone, or as many as there are people",
            )
        rel_sorted = np.sort(track_rel[ok][:n])
        scale = float(np.median(np.sort(np.asarray(heights, dtype=float)) / rel_sorted))
        source = "scale from --person-height " + ", ".join(f"{h:.3f}" for h in heights) + " m"
    P = points * scale
    shoulders = _mid(P, _L_SHOULDER, _R_SHOULDER)
    ankles_mid = _mid(P, _L_ANKLE, _R_ANKLE)
    axis = shoulders - ankles_mid
    axis = axis[np.isfinite(axis).all(-1)]
    if len(axis) == 0:
        raise InputError(
            "no person's shoulders and ankles were triangulated; the floor cannot be found",
            fix="give frames where people are seen whole by several cameras",
        )
    up = np.median(axis / np.linalg.norm(axis, axis=-1, keepdims=True), axis=0)
    up /= np.linalg.norm(up)
    ank = P[..., [_L_ANKLE, _R_ANKLE], :].reshape(-1, 3)
    ank = ank[np.isfinite(ank).all(-1)]
    h = ank @ up
    low = ank[h <= np.percentile(h, 30)]
    centred = low - low.mean(0)
    _, sv, vt = np.linalg.svd(centred, full_matrices=False)
    # The ankles' own plane when they spread over the floor (people walking), else the
    # body axis: a plane through ankles that stay in one spot is not defined.
    if len(low) >= 10 and sv[1] / np.sqrt(len(low)) > 0.3 and sv[2] < 0.25 * sv[1]:
        normal = vt[2] * np.sign(vt[2] @ up)
        if normal @ up > np.cos(np.radians(20)):
            up = normal
    ankle_h = body.ankle * (float(np.mean(heights)) if heights else body.height)
    strong = supported(P, support)
    ank = strong[..., [_L_ANKLE, _R_ANKLE], :].reshape(-1, 3)
    ank = ank[np.isfinite(ank).all(-1)]
    h = ank @ up
    floor = float(np.percentile(h, 10)) - ankle_h
    low = h[h <= np.percentile(h, 30)]
    floor_rms = float(np.sqrt(np.mean((low - (floor + ankle_h)) ** 2)))
    hips = _mid(strong, _L_HIP, _R_HIP).reshape(-1, 3)
    hips = hips[np.isfinite(hips).all(-1)]
    centre = hips.mean(0) if len(hips) else ank.mean(0)
    origin = centre - (centre @ up - floor) * up
    # x: the first camera's viewing direction on the floor (any choice is a rotation
    # about z; this one is reproducible)
    view = cams[0].viewing_direction
    x = view - (view @ up) * up
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(up, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(up, x)
    Q = np.stack([x, y, up])  # world axes as rows: X_world = Q (X - origin)
    out = []
    for c in cams:
        R = c.R @ Q.T
        t = scale * (c.R @ (origin / scale) + c.t)
        out.append(Camera(c.name, c.K, c.dist, R, t, c.width, c.height, c.model))
    Pw = (P - origin) @ Q.T
    track_h = tuple(float(v * scale) for v in track_rel if np.isfinite(v))
    return out, Pw, WorldFrame(float(scale), track_h, source, floor_rms)
