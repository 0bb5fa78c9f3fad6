"""Robust triangulation of people, skeleton plausibility, 3D track continuity."""

import numpy as np
import pytest

from closecap.cameras import Rig, project
from closecap.track._synth import TEMPLATE, ring_cameras
from closecap.track.config import TrackConfig
from closecap.track.skeleton import (
    bone_lengths,
    keypoint_distance,
    pelvis,
    plausible,
    triangulate_people,
)
from closecap.track.tracks3d import TrackSet, signature_distance


def views_of(cams, X, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    uv = np.stack([project(c, X) for c in cams]) + rng.normal(0, noise, (len(cams), len(X), 2))
    return np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], -1)  # (V, K, 3)


@pytest.mark.parametrize("k1", [0.0, -0.15])
def test_trimmed_and_ransac_triangulation_agree_and_reject_an_outlier_view(k1):
    cams = ring_cameras(5, k1=k1)
    X = TEMPLATE + np.array([0.2, -0.1, 0.0])
    pts = views_of(cams, X, noise=1.0)
    pts[3, :, :2] += 80.0  # one view is wrong by 80 px everywhere
    rig = Rig(cams)
    Xr, inl_r = triangulate_people(rig, pts[None], outlier_px=20.0)
    Xt, inl_t = triangulate_people(rig, pts[None], outlier_px=20.0, method="trimmed")
    for Y, inl in ((Xr[0], inl_r[0]), (Xt[0], inl_t[0])):
        assert np.abs(Y[:, :3] - X).max() < 0.01
        assert (Y[:, 3] > 0.5).all()
        assert not inl[3].any() and inl[[0, 1, 2, 4]].all()
    np.testing.assert_allclose(Xr[0, :, :3], Xt[0, :, :3], atol=2e-3)


def test_trimmed_triangulation_needs_two_views():
    cams = ring_cameras(3)
    pts = views_of(cams, TEMPLATE)
    pts[1:, :5, 2] = 0.0  # keypoints 0-4 only in view 0
    X, inl = triangulate_people(Rig(cams), pts[None], 20.0, method="trimmed")
    assert (X[0, :5] == 0).all() and not inl[0, :, :5].any()
    assert (X[0, 5:, 3] > 0.9).all()


def test_bones_pelvis_distance_and_plausibility():
    X = np.c_[TEMPLATE, np.ones(23)]
    b = bone_lengths(X)
    assert np.isfinite(b).all() and (b > 0.1).all()
    np.testing.assert_allclose(pelvis(X), TEMPLATE[11:13].mean(0))
    Y = X.copy()
    Y[:, :3] += [0.3, 0, 0]
    Y[0, :3] += 5.0  # one wild keypoint does not move the median distance
    assert keypoint_distance(X[None], Y[None])[0, 0] == pytest.approx(0.3)
    small, big = X.copy(), X.copy()
    small[:, :3] *= 0.2
    big[:, :3] *= 3.0
    assert plausible(np.stack([X, small, big])).tolist() == [True, False, False]
    few = X.copy()
    few[5:, 3] = 0
    assert not plausible(few[None])[0]
    assert signature_distance(b[None], (1.2 * b)[None])[0, 0] == pytest.approx(0.2 / 1.1)


def skeleton_at(offset, scale=1.0):
    return np.c_[TEMPLATE * scale + offset, np.ones(23)]


def test_tracks_keep_identity_with_constant_velocity_and_reidentify_after_gap():
    cfg = TrackConfig(max_track_distance=0.3, reid_distance=0.8)
    ts = TrackSet(cfg)
    a0, b0 = np.array([0.0, 0, 0]), np.array([0.6, 0, 0])
    step = np.array([0.05, 0, 0])
    for f in range(10):
        pts = np.stack([skeleton_at(a0 + f * step), skeleton_at(b0 + f * step, 0.9)])
        keys = ts.assign(pts[::-1] if f % 2 else pts, [-1, -1], np.array([True, True]), f)
        ids = [ts.public_id(k) for k in keys]
        assert (ids[::-1] if f % 2 else ids) == [0, 1]
    # person b leaves for 30 frames and comes back 40 cm further on
    for f in range(10, 40):
        keys = ts.assign(skeleton_at(a0 + f * step)[None], [-1], np.array([True]), f)
        assert ts.public_id(keys[0]) == 0
    back = skeleton_at(b0 + 9 * step + [0.4, 0, 0], 0.9)
    keys = ts.assign(
        np.stack([skeleton_at(a0 + 40 * step), back]), [-1, -1], np.array([True, True]), 40
    )
    assert [ts.public_id(k) for k in keys] == [0, 1]


def test_new_tracks_are_tentative_until_confirmed():
    ts = TrackSet(TrackConfig(confirm_frames=2))
    k = ts.assign(skeleton_at(np.zeros(3))[None], [-1], np.array([True]), 0)
    assert ts.public_id(k[0]) == 0  # present on the first frame: at once
    pts = np.stack([skeleton_at(np.zeros(3)), skeleton_at(np.array([3.0, 0, 0]))])
    k = ts.assign(pts, [-1, -1], np.array([True, True]), 1)
    assert ts.public_id(k[0]) == 0 and ts.public_id(k[1]) == -1
    k = ts.assign(pts, [-1, -1], np.array([True, True]), 2)
    assert ts.public_id(k[1]) == 1
    # a one-frame ghost never gets an identity and is forgotten
    ghost = np.stack([skeleton_at(np.zeros(3)), skeleton_at(np.array([-3.0, 2, 0]))])
    k = ts.assign(ghost, [-1, -1], np.array([True, True]), 3)
    assert ts.public_id(k[1]) == -1
    for f in range(4, 12):
        ts.assign(skeleton_at(np.zeros(3))[None], [-1], np.array([True]), f)
    assert all(t.public >= 0 for t in ts.tracks.values())
    # clusters that may not start a track get no identity
    k = ts.assign(skeleton_at(np.array([9.0, 9, 0]))[None], [-1], np.array([False]), 12)
    assert k == [-1]


def test_seeded_cluster_far_from_prediction_is_not_forced_onto_the_track():
    ts = TrackSet(TrackConfig(max_track_distance=0.3))
    ts.assign(skeleton_at(np.zeros(3))[None], [-1], np.array([True]), 0)
    key = next(iter(ts.tracks))
    far = skeleton_at(np.array([2.0, 0, 0]))[None]
    keys = ts.assign(far, [key], np.array([False]), 1)
    assert keys == [-1]
