"""Terms that keep the fitted motion physical (beyond the paper): no jumps, feet that stay.

:class:`SpeedLimitTerm`: a model keypoint may move from its latest fit (the person's
previous fitted frame, up to a few frames back) by at most ``limit`` metres, the speed
limit times the time between the frames, or the distance its triangulated skeleton point
moved where the tracker has that point in both frames (detections in 2+ views that
really move fast). Each keypoint past it pays a hinge row ``sqrt(w) (|X - X_prev| -
limit)``. A joint that reappears after frames without a triangulation therefore joins
its trajectory over a few frames instead of jumping.

:class:`FootContactTerm`: a foot whose ankle stood at most ``contact_height`` above the
floor in the previous frame holds its horizontal place: its ankle, toe and heel points
pay the Geman-McClure square-root residual (sigma ``sigma_m``) of their horizontal
displacement from the previous frame. A planted foot (a few millimetres a frame) is held
firmly; a foot that lifts and swings (centimetres a frame) saturates the kernel and
moves freely.

:func:`relabelled`: the tracker swapped a person's left and right labels between two of
its skeletons (it corrects a mirrored track that way): the latest fit is then a mirror
image of the person, neither a warm start nor a reference for the terms above.

:class:`Floor`: the floor (world up unit vector and the height of the ankles standing on
it) estimated from the tracker's skeletons.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.keypoints import COCO23_FLIP

_SHOULDERS, _ANKLES = (5, 6), (15, 16)
# per foot: ankle, big toe, small toe, heel (COCO23 indices), left then right
FEET = ((15, 17, 18, 19), (16, 20, 21, 22))


@dataclass(frozen=True, eq=False)
class Floor:
    """World up (3,) unit vector and ``ankle_level``: the up coordinate (metres) of an
    ankle whose foot stands on the floor."""

    up: np.ndarray
    ankle_level: float

    def as_array(self) -> np.ndarray:
        """[up (3), ankle_level] (4,): the floor in a fitter state."""
        return np.concatenate([self.up, [self.ankle_level]])

    @classmethod
    def from_array(cls, a) -> Floor:
        a = np.asarray(a, float)
        return cls(a[:3].copy(), float(a[3]))

    @classmethod
    def estimate(cls, skeletons: list[np.ndarray], min_conf: float = 0.05) -> Floor | None:
        """The floor of skeletons (K, 4) (metres + confidence): up along the mean
        ankle-to-shoulder direction, snapped to a world axis within 20 degrees; the ankle
        level the 5th percentile of the ankles' up coordinates. None with too few."""
        vecs, ankles = [], []
        for s in skeletons:
            s = np.asarray(s, float)
            ok = (s[:, 3] > min_conf) & np.isfinite(s).all(1)
            if ok[list(_SHOULDERS)].all() and ok[list(_ANKLES)].all():
                vecs.append(s[list(_SHOULDERS), :3].mean(0) - s[list(_ANKLES), :3].mean(0))
            ankles += [s[i, :3] for i in _ANKLES if ok[i]]
        if len(vecs) < 3 or len(ankles) < 6:
            return None
        m = np.mean(vecs, axis=0)
        m /= max(float(np.linalg.norm(m)), 1e-9)
        k = int(np.argmax(np.abs(m)))
        if abs(m[k]) > np.cos(np.radians(20)):
            m = np.sign(m[k]) * np.eye(3)[k]
        level = float(np.percentile(np.asarray(ankles) @ m, 5))
        return cls(m, level)


class SpeedLimitTerm:
    """Hinge rows on keypoint displacements past a limit (module docstring).

    prev (B, K, 3): the latest fitted keypoints, metres (world); limit (B, K): metres
    allowed (inf: no row, e.g. a unit without a previous fit); w: weight per squared
    metre past the limit.
    """

    name = "speed_limit"

    def __init__(self, prev: np.ndarray, limit: np.ndarray, w: float):
        self.prev, self.limit, self.w = prev, limit, float(w)

    def weight(self, stage) -> float:
        return self.w if stage.data_weight > 0 else 0.0

    def add(self, at, weight: float, ne) -> float:
        d = at.X - self.prev
        n = np.sqrt(np.einsum("bki,bki->bk", d, d))
        excess = np.where(np.isfinite(self.limit), n - self.limit, -1.0)
        active = excess > 0
        if not active.any():
            return 0.0
        cost = 0.5 * weight * float(np.sum(np.square(excess[active])))
        if ne is not None:
            cols = np.flatnonzero(active.any(0))  # rows only for the keypoints past the limit
            on, dk, nk = active[:, cols], d[:, cols], n[:, cols]
            u = np.where(on[..., None], dk / np.maximum(nk, 1e-12)[..., None], 0.0)
            C = weight * u[..., :, None] * u[..., None, :]
            c = weight * np.where(on, excess[:, cols], 0.0)[..., None] * u
            ne.add_keypoints(C, c, at.dX, cols)
        return cost


class FootContactTerm:
    """Planted feet hold their horizontal place (module docstring).

    prev (B, K, 3): the previous frame's fitted keypoints, metres; planted (B, K) bool:
    the foot points held; up (3,) world up; sigma_m: the kernel's scale, metres; w:
    weight per squared metre.
    """

    name = "foot_contact"

    def __init__(self, prev: np.ndarray, planted: np.ndarray, up: np.ndarray, sigma_m, w):
        self.prev, self.planted = prev, planted
        self.cols = np.flatnonzero(np.asarray(planted, bool).any(0))
        self.P = np.eye(3) - np.outer(up, up)  # onto the floor plane
        self.sigma, self.w = float(sigma_m), float(w)
        # only the foot points planted in some unit have rows: their columns, once
        self._prev = prev[:, self.cols]
        self._on = np.asarray(planted, bool)[:, self.cols].astype(float)

    def weight(self, stage) -> float:
        return self.w if stage.data_weight > 0 else 0.0

    def add(self, at, weight: float, ne) -> float:
        # the Geman-McClure rows r = sqrt(w m) sigma h / s of the horizontal displacement h
        # (s^2 = sigma^2 + |h|^2) in closed form: G = dr/dX = sqrt(w m) sigma / s (I - h h^T
        # / s^2) P, and as P h = h, G^T G = w m sigma^2 / s^2 (P - (s^2 + sigma^2) / s^4
        # h h^T), G^T r = w m sigma^4 / s^4 h
        cols, s2_ = self.cols, self.sigma**2
        h = (at.X[:, cols] - self._prev) @ self.P  # horizontal displacement (P symmetric)
        sq = np.einsum("bki,bki->bk", h, h)
        s2 = s2_ + sq
        e = (weight * s2_) * self._on / s2  # w m sigma^2 / s^2
        cost = 0.5 * float(np.sum(e * sq))  # 0.5 |r|^2 = 0.5 w m gm_energy(h)
        if ne is not None:
            a = (s2 + s2_) / np.square(s2)
            C = e[..., None, None] * (
                self.P - a[..., None, None] * (h[..., :, None] * h[..., None, :])
            )
            c = (e * (s2_ / s2))[..., None] * h
            ne.add_keypoints(C, c, at.dX, cols)
        return cost


def planted_points(prev: np.ndarray, floor: Floor, contact_height: float) -> np.ndarray:
    """(K,) bool: the foot points of the feet whose ankle in ``prev`` (K, 3) is at most
    ``contact_height`` metres above the floor's ankle level."""
    out = np.zeros(len(prev), bool)
    for foot in FEET:
        if float(prev[foot[0]] @ floor.up) - floor.ankle_level <= contact_height:
            out[list(foot)] = True
    return out


def relabelled(
    prev: np.ndarray, cur: np.ndarray, min_conf: float = 0.05, ratio: float = 0.5
) -> bool:
    """True when skeleton ``cur`` (K, 4) (metres, confidence) matches the earlier skeleton
    ``prev`` (K, 4) of the same person far better with its left and right keypoints
    exchanged (``COCO23_FLIP``): the median distance over the keypoints both have is
    below ``ratio`` times the unswapped one, and the unswapped one over 0.1 m (a person
    moves less than that a frame; the left/right pairs stand 0.1-0.4 m apart)."""
    K = min(len(prev), len(cur))
    if K < len(COCO23_FLIP):
        return False
    perm = np.asarray(COCO23_FLIP)
    a, b = np.asarray(prev[:K], float), np.asarray(cur[:K], float)
    ok_a = (a[:, 3] > min_conf) & np.isfinite(a).all(1)
    ok_b = (b[:, 3] > min_conf) & np.isfinite(b).all(1)
    same = ok_a & ok_b
    swap = ok_a[perm] & ok_b
    if np.count_nonzero(same) < 4 or np.count_nonzero(swap) < 4:
        return False
    d_same = _median_distance(b[same, :3], a[same, :3])
    if d_same <= 0.1:  # (most frames: then the swapped distance does not matter)
        return False
    return _median_distance(b[swap, :3], a[perm][swap, :3]) < ratio * d_same


def _median_distance(p: np.ndarray, q: np.ndarray) -> float:
    """The median of the distances between the rows of p and q (n, 3), n >= 1, as
    np.median gives it (of sorted distances the middle one, or the two middle ones'
    mean)."""
    s = np.sort(np.linalg.norm(p - q, axis=1))
    n = len(s)
    return float(s[n // 2]) if n % 2 else float((s[n // 2 - 1] + s[n // 2]) / 2)
