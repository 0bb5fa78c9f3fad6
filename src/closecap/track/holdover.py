"""People seen by a single view for a while keep their identity (sparse rigs).

The geometric tracker (:class:`~closecap.track.multiview.GeometricTracker`) reports a
person only where two views agree on them. With two or three cameras, one of them often
loses a person (occluded by the partner in close contact, or out of its frame) for a
stretch of frames; the person then vanished from the output and, on return, had to be
re-identified. :class:`HoldingTracker` runs the geometric tracker and then, for every
confirmed identity it did not report in this frame but saw in the last few frames,
looks for the detection its constant-velocity prediction explains in a view (the
detections no reported person took; per-view Hungarian on the reprojection cost, gate
``reprojection_threshold``). Such a detection keeps the identity for up to
``TrackConfig.hold_frames`` consecutive frames: it is reported with that one view, and its
3D skeleton is the detection back-projected to the predicted depth of each keypoint (the
view fixes the directions, the track's motion the depth), with a lower quality.
"""

from __future__ import annotations

import numpy as np

from closecap.cameras import Rig
from closecap.keypoints import COCO23_FLIP
from closecap.track.config import TrackConfig
from closecap.track.geometric import flatten_detections, reprojection_costs
from closecap.track.hungarian import assign_min_cost
from closecap.track.multiview import GeometricTracker
from closecap.track.tracks3d import RECENT_FRAMES, Track, predict_tracks, update_tracks
from closecap.types import FrameDetections, FrameTracks, TrackedPerson

HELD_QUALITY = 0.3  # factor on the 2D confidence: the quality of a back-projected keypoint


def back_project(
    rig: Rig, view: int, normalized: np.ndarray, conf: np.ndarray, predicted: np.ndarray
) -> np.ndarray:
    """(K, 4) world points of one view's keypoints at the depths of a predicted skeleton.

    normalized: (K, 2) undistorted normalized coordinates in ``view``; conf: (K,);
    predicted: (K, 4) world metres + quality. A keypoint takes its predicted point's
    depth (along the camera's optical axis), or the median depth of the skeleton where it
    has none; quality ``HELD_QUALITY * conf`` (0 where the keypoint is not seen).
    """
    cam = rig.cameras[view]
    R, t = np.asarray(cam.R, float), np.asarray(cam.t, float).reshape(3)
    ok = predicted[:, 3] > 0
    z = predicted[:, :3] @ R[2] + t[2]
    seen = ok & (z > 1e-3)
    if not seen.any():
        return np.zeros((len(conf), 4))
    z = np.where(seen, z, np.median(z[seen]))
    xc = np.concatenate([normalized * z[:, None], z[:, None]], axis=1)
    out = np.zeros((len(conf), 4))
    good = conf > 0
    out[good, :3] = (xc[good] - t) @ R  # R^T (x_cam - t)
    out[good, 3] = HELD_QUALITY * np.minimum(conf[good], 1.0)
    return out


class HoldingTracker:
    """:class:`GeometricTracker` plus single-view hold-over (module docstring)."""

    def __init__(self, rig: Rig, config: TrackConfig):
        self.inner = GeometricTracker(rig, config, temporal=True)
        self.rig, self.config = rig, config
        self.held: dict[int, int] = {}  # track key -> consecutive frames held by one view

    def step(self, frame: FrameDetections, images=None) -> FrameTracks:
        ft = self.inner.step(frame, images)
        cfg, f = self.config, frame.frame
        ts = self.inner.tracks
        reported = {p.id for p in ft.people}
        for key in [k for k, t in ts.tracks.items() if t.last_frame == f]:
            if ts.tracks[key].public in reported:
                self.held.pop(key, None)  # seen by two views again
        cands: list[Track] = [
            t
            for t in ts.tracks.values()
            if t.public >= 0
            and t.public not in reported
            and 0 < f - t.last_frame <= RECENT_FRAMES
            and not ts.gap(t.last_frame, f)
            and self.held.get(t.id, 0) < cfg.hold_frames
        ]
        if not cands or cfg.hold_frames <= 0:
            return ft
        det = flatten_detections(frame.views, self.rig, cfg.min_keypoint_conf)
        if det.n == 0:
            return ft
        used = {(v, int(i)) for p in ft.people for v, i in enumerate(p.detection_index) if i >= 0}
        pairs = zip(det.view.tolist(), det.index.tolist(), strict=True)
        free = np.array([(v, i) not in used for v, i in pairs])
        pred = predict_tracks(cands, f)
        cost, flip = reprojection_costs(
            pred, det, self.rig, cfg.epipolar_clip, cfg.min_shared_keypoints, cfg.fix_left_right
        )
        cost = np.where(free[None], cost, np.inf)
        people = list(ft.people)
        V, K = len(self.rig), det.keypoints.shape[1]
        perm = np.asarray(COCO23_FLIP[:K])
        for r, n in assign_min_cost(cost, cfg.reprojection_threshold):
            t = cands[r]
            order = perm if flip[r, n] else np.arange(K)
            kp = det.keypoints[n, order]
            v = int(det.view[n])
            X = back_project(self.rig, v, det.normalized[n, order], kp[:, 2], pred[r])
            if not (X[:, 3] > 0).any():
                continue
            update_tracks([t], X[None], f, [None])
            self.held[t.id] = self.held.get(t.id, 0) + 1
            di = np.full(V, -1, dtype=int)
            di[v] = det.index[n]
            k2 = np.zeros((V, K, 3))
            k2[v] = kp
            people.append(TrackedPerson(int(t.public), di, k2, X))
        people.sort(key=lambda q: q.id)
        return FrameTracks(frame=ft.frame, people=tuple(people))
