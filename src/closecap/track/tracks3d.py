"""3D track continuity: identities over time, people entering, leaving, re-appearing.

A :class:`TrackSet` keeps one :class:`Track` per identity with its last 3D
skeleton, a per-keypoint constant-velocity model and a bone-length signature.
Each frame, new 3D clusters are matched (Hungarian, gated) to

1. the tracks that seeded them (kept if the 3D distance to the prediction is
   within the gate),
2. recently seen tracks, by the mean keypoint distance to their prediction,
3. lost tracks (unseen for longer), by pelvis distance within a gate that grows
   with the time lost, and by the bone-length signature (and appearance),

and the rest start new identities when they were seen by enough views. Across a gap of
unknown length (``TrackConfig.segment_starts``: snapshots, cuts) no track is "recent":
nothing is predicted over it, and every identity is re-identified by shape and
appearance, the appearance gated by ``reid_appearance`` (people move anywhere in an
unknown time, so the position is left out where both sides have an appearance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from closecap.track.appearance import appearance_distance
from closecap.track.config import TrackConfig
from closecap.track.hungarian import assign_min_cost
from closecap.track.skeleton import bone_lengths, keypoint_distance, pelvis

RECENT_FRAMES = 5  # a track unseen for at most this many frames is matched by full 3D distance
MAX_PREDICT_FRAMES = 5  # constant-velocity extrapolation horizon
MAX_SPEED = 0.1  # metres per frame; faster pelvis motion is a triangulation error


@dataclass
class Track:
    """Mutable state of one identity (internal to the tracker).

    points: (K, 4) last skeleton, xyz metres + confidence.
    velocity: (3,) pelvis velocity, metres per frame (the whole skeleton is
        moved by it: per-keypoint velocities of noisy triangulations are not
        worth extrapolating).
    bones: (B,) running mean signature bone lengths (NaN = unknown).
    """

    id: int  # internal key
    points: np.ndarray
    velocity: np.ndarray
    last_frame: int
    hits: int = 1
    bones: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bone_count: np.ndarray = field(default_factory=lambda: np.zeros(0))
    appearance: np.ndarray | None = None
    public: int = -1  # reported identity, given when the track is confirmed

    def predict(self, frame: int) -> np.ndarray:
        """(K, 4) constant-velocity prediction at ``frame``."""
        dt = min(frame - self.last_frame, MAX_PREDICT_FRAMES)
        out = self.points.copy()
        out[:, :3] += self.velocity * dt
        return out

    def update(self, points: np.ndarray, frame: int, appearance: np.ndarray | None) -> None:
        """Take the skeleton ``points`` (K, 4) seen at ``frame``."""
        update_tracks([self], points[None], frame, [appearance])


def update_tracks(
    tracks: list[Track],
    points: np.ndarray,
    frame: int,
    appearance: list[np.ndarray | None],
    reset: list[bool] | None = None,
) -> None:
    """:meth:`Track.update` of several tracks in one batch of NumPy calls.

    points: (T, K, 4) the new skeleton of each track; appearance: T histograms or None;
    reset: (T,) True for a track seen again after a gap of unknown length (its velocity
    starts at zero and its old keypoints are not kept).
    """
    T = len(tracks)
    old = np.array([t.points for t in tracks])
    ok = points[..., 3] > 0
    # pelvis velocities: three numbers per track, cheaper in plain Python than as arrays
    centers = pelvis(np.concatenate([old, points])).tolist()
    rows: list[list[float]] = []
    for i, t in enumerate(tracks):
        dt = max(frame - t.last_frame, 1)
        v = [(b - a) / dt for a, b in zip(centers[i], centers[T + i], strict=True)]
        speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if dt <= MAX_PREDICT_FRAMES and math.isfinite(speed) and not (reset and reset[i]):
            if speed > MAX_SPEED:
                v = [x * (MAX_SPEED / speed) for x in v]
            rows.append(
                [0.5 * p + 0.5 * x for p, x in zip(t.velocity.tolist(), v, strict=True)]
            )  # smoothed
        else:
            rows.append([0.0, 0.0, 0.0])
    velocity = np.array(rows)
    # keep stale keypoints for prediction, less trusted
    if reset is not None and any(reset):
        old = np.where(np.array(reset)[:, None, None], 0.0, old)
    merged = np.where(ok[..., None], points, old)
    merged[..., 3] *= np.where(ok, 1.0, 0.5)
    b = bone_lengths(points)
    good = np.isfinite(b)
    count = np.array([t.bone_count for t in tracks]) + good
    bones = np.array([t.bones for t in tracks])
    prev = np.where(np.isfinite(bones), bones, 0.0)
    # running mean where the new length is known (NaN arithmetic elsewhere is discarded)
    bones = np.where(good, prev + (b - prev) / np.maximum(count, 1), bones)
    for i, t in enumerate(tracks):
        t.velocity, t.points, t.bone_count, t.bones = velocity[i], merged[i], count[i], bones[i]
        t.last_frame = frame
        t.hits += 1
        a = appearance[i]
        if a is not None:
            t.appearance = a if t.appearance is None else 0.9 * t.appearance + 0.1 * a


def predict_tracks(tracks: list[Track], frame: int) -> np.ndarray:
    """(T, K, 4) :meth:`Track.predict` of several tracks in one batch of NumPy calls."""
    dt = np.array([min(frame - t.last_frame, MAX_PREDICT_FRAMES) for t in tracks])
    out = np.array([t.points for t in tracks])
    out[..., :3] += np.array([t.velocity for t in tracks])[:, None] * dt[:, None, None]
    return out


def _new_track(tid: int, points: np.ndarray, frame: int, appearance) -> Track:
    b = bone_lengths(points)
    return Track(
        id=tid,
        points=points.copy(),
        velocity=np.zeros(3),
        last_frame=frame,
        bones=np.where(np.isfinite(b), b, np.nan),
        bone_count=np.isfinite(b).astype(float),
        appearance=appearance,
    )


def signature_distance(bones_a: np.ndarray, bones_b: np.ndarray) -> np.ndarray:
    """Relative mean absolute bone-length difference; (A, B), 0 if nothing comparable."""
    a = bones_a[:, None, :]
    b = bones_b[None, :, :]
    ok = np.isfinite(a) & np.isfinite(b)
    rel = np.abs(a - b) / np.maximum(0.5 * (a + b), 1e-3)
    n = ok.sum(-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.where(ok, rel, 0.0).sum(-1) / np.maximum(n, 1), 0.0)


class TrackSet:
    """All identities of a sequence; see the module docstring."""

    def __init__(self, config: TrackConfig):
        self.config = config
        self.tracks: dict[int, Track] = {}
        self.next_id = 0
        self.next_public = 0
        self.first_frame: int | None = None
        # predictions of the frame last asked by :meth:`predictions`, reused by :meth:`assign`
        # (the tracks do not change in between); cleared when the tracks change
        self._predicted: tuple[int, dict[int, np.ndarray]] | None = None
        self._starts = np.unique(np.asarray(config.segment_starts, dtype=int))

    def gap(self, last_frame: int, frame: int) -> bool:
        """True when a gap of unknown length lies between ``last_frame`` and ``frame``
        (a segment start in ``(last_frame, frame]``)."""
        i = int(np.searchsorted(self._starts, last_frame, side="right"))
        return i < len(self._starts) and int(self._starts[i]) <= frame

    def _recent(self, t: Track, frame: int) -> bool:
        return frame - t.last_frame <= RECENT_FRAMES and not self.gap(t.last_frame, frame)

    def predictions(self, frame: int) -> tuple[list[int], np.ndarray]:
        """Ids and (T, K, 4) predictions of the recently seen tracks."""
        ids = [t.id for t in self.tracks.values() if self._recent(t, frame)]
        if not ids:
            return [], np.zeros((0, 0, 4))
        pred = predict_tracks([self.tracks[i] for i in ids], frame)
        self._predicted = (frame, dict(zip(ids, pred, strict=True)))
        return ids, pred

    def _predict(self, tid: int, frame: int) -> np.ndarray:
        if self._predicted is not None and self._predicted[0] == frame:
            hit = self._predicted[1].get(tid)
            if hit is not None:
                return hit
        return self.tracks[tid].predict(frame)

    def assign(
        self,
        points: np.ndarray,
        seed_ids: list[int],
        may_start: np.ndarray,
        frame: int,
        appearance: list[np.ndarray | None] | None = None,
    ) -> list[int]:
        """Match each new skeleton to a track (its key, or -1) and update the tracks.

        points: (P, K, 4) skeletons of this frame's clusters; seed_ids: (P,)
        track key that seeded each cluster or -1; may_start: (P,) bool, the
        cluster is allowed to start a new track. A new track is tentative
        (reported identity -1, see :meth:`public_id`) until it was seen in
        ``confirm_frames`` frames by clusters that could start it, except on
        the sequence's first frame;
        tentative tracks unseen for a few frames are dropped.
        """
        if self.first_frame is None:
            self.first_frame = frame
        cfg = self.config
        P = len(points)
        app = appearance if appearance is not None else [None] * P
        ids = [-1] * P
        taken: set[int] = set()
        # 1. seeded clusters keep their track when the 3D motion is plausible
        seeded = [p for p, tid in enumerate(seed_ids) if tid >= 0 and tid in self.tracks]
        if seeded:
            pred = np.array([self._predict(seed_ids[p], frame) for p in seeded])
            d = keypoint_distance(points[seeded], pred)
            for i, p in enumerate(seeded):
                tid = seed_ids[p]
                if tid not in taken and d[i, i] < cfg.max_track_distance:
                    ids[p] = tid
                    taken.add(tid)
        # 2. recent tracks by 3D distance to their prediction
        free = [p for p in range(P) if ids[p] < 0]
        recent = [
            t.id for t in self.tracks.values() if t.id not in taken and self._recent(t, frame)
        ]
        if free and recent:
            pred = np.array([self._predict(i, frame) for i in recent])
            cost = keypoint_distance(points[free], pred)
            for r, c in assign_min_cost(cost, cfg.max_track_distance):
                ids[free[r]] = recent[c]
                taken.add(recent[c])
        # 3. lost tracks: re-identify by position and shape (and appearance)
        free = [p for p in range(P) if ids[p] < 0]
        lost = [
            t
            for t in self.tracks.values()
            if t.id not in taken and not self._recent(t, frame) and t.public >= 0
        ]
        if free and lost:
            pa = pelvis(points[free])
            pb = np.stack([pelvis(t.points) for t in lost])
            gap = np.array([frame - t.last_frame for t in lost], dtype=float)
            unknown = np.array([self.gap(t.last_frame, frame) for t in lost])
            gate = np.minimum(cfg.reid_distance + cfg.reid_speed * gap, 3 * cfg.reid_distance)
            gate = np.where(unknown, 3 * cfg.reid_distance, gate)
            dpos = np.linalg.norm(pa[:, None] - pb[None], axis=-1) / gate[None]
            sig = (
                signature_distance(bone_lengths(points[free]), np.stack([t.bones for t in lost]))
                / cfg.reid_bone_tolerance
            )
            # across a gap of unknown length the appearance replaces the position
            seen = np.array(
                [[app[p] is not None and t.appearance is not None for t in lost] for p in free]
            )
            by_look = seen & unknown[None]
            dpos = np.where(by_look, 0.0, dpos)
            cost = np.where((dpos < 1) & (sig < 1), dpos + sig, np.inf)
            cost = np.nan_to_num(cost, nan=np.inf)
            if seen.any():
                ad = np.array(
                    [[appearance_distance(app[p], t.appearance) for t in lost] for p in free]
                )
                look = ad / cfg.reid_appearance
                cost = np.where(by_look, np.where(look < 1, cost + look, np.inf), cost + ad)
            for r, c in assign_min_cost(cost, np.inf):
                ids[free[r]] = lost[c].id
                taken.add(lost[c].id)
        # 4. new identities (and updates: the cached predictions are stale from here)
        self._predicted = None
        moved: list[int] = []
        for p in range(P):
            if ids[p] < 0 and may_start[p]:
                ids[p] = self.next_id
                self.tracks[self.next_id] = _new_track(self.next_id, points[p], frame, app[p])
                self.next_id += 1
                taken.add(ids[p])
            elif ids[p] >= 0 and self.tracks[ids[p]].last_frame != frame:
                moved.append(p)
        if moved:
            moved_tracks = [self.tracks[ids[p]] for p in moved]
            update_tracks(
                moved_tracks,
                points[moved],
                frame,
                [app[p] for p in moved],
                [self.gap(t.last_frame, frame) for t in moved_tracks],
            )
            for p in moved:
                t = self.tracks[ids[p]]
                if t.public < 0 and not may_start[p]:
                    t.hits -= 1  # a tentative track is confirmed only by frames that could start it
        for t in self.tracks.values():
            if t.public < 0 and (frame == self.first_frame or t.hits >= cfg.confirm_frames):
                t.public = self.next_public
                self.next_public += 1
        # forget tracks lost for too long, and tentative ones that did not come back
        for tid in [
            t.id
            for t in self.tracks.values()
            if frame - t.last_frame > cfg.max_lost_frames
            or (t.public < 0 and frame - t.last_frame > RECENT_FRAMES)
        ]:
            del self.tracks[tid]
        return ids

    def public_id(self, key: int) -> int:
        """Reported identity of track ``key`` (-1 while tentative or unknown)."""
        t = self.tracks.get(key)
        return -1 if t is None else t.public
