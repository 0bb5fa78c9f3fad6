"""Sparse rigs (issue #21): people seen by one view keep their identity and their fit;
the fit's settings for few views are chosen per person-frame."""

from __future__ import annotations

import numpy as np
import pytest
from test_fit_support import fitted_keypoints, make_tracks, ring_cameras, smooth_motion
from test_fit_support import stick_body_model as _stick

from closecap.fit import FitConfig, fit_sequence
from closecap.fit.energy import GaussianPosePrior
from closecap.fit.problem import Unit, sparse_scales
from closecap.keypoints import COCO23_FLIP
from closecap.track import TrackConfig, track_sequence
from closecap.track._synth import close_contact_scene
from closecap.track.holdover import back_project
from closecap.types import FrameDetections, FrameTracks, Person2D, TrackedPerson

PRIOR = GaussianPosePrior(69, 0.5)


def _hide(scene, person: int, view: int, frames: range) -> list[FrameDetections]:
    """The scene's frames with ``person``'s detection removed from ``view`` in ``frames``."""
    out = []
    for f, (fr, truth) in enumerate(zip(scene.frames, scene.truth, strict=True)):
        views = list(fr.views)
        if f in frames:
            views[view] = tuple(
                d for d, t in zip(fr.views[view], truth[view], strict=True) if t != person
            )
        out.append(FrameDetections(fr.frame, tuple(views)))
    return out


def test_a_person_seen_by_one_view_keeps_the_identity():
    scene = close_contact_scene(num_views=2, num_frames=50, false_positive_rate=0.0, seed=3)
    frames = _hide(scene, 1, 1, range(20, 36))  # partner occluded in view 1 for 16 frames
    tracks = list(track_sequence(frames, scene.cams, TrackConfig()))
    ids = [{p.id for p in ft.people} for ft in tracks]
    assert all(len(s) == 2 for s in ids[2:])
    assert len(set().union(*ids)) == 2  # no new identity after the occlusion
    for ft in tracks[20:36]:
        held = [p for p in ft.people if (p.detection_index >= 0).sum() == 1]
        assert len(held) == 1 and held[0].detection_index[1] == -1
        # the held skeleton: the one view's directions at the predicted depth
        truth = scene.points3d[ft.frame]
        X = held[0].keypoints3d
        ok = X[:, 3] > 0
        err = [np.linalg.norm(X[ok, :3] - t[ok], axis=-1).mean() for t in truth]
        assert min(err) < 0.25  # the depth drifts with the constant-velocity prediction
    off = list(track_sequence(frames, scene.cams, TrackConfig(hold_frames=0)))
    assert all(len(ft.people) == 1 for ft in off[21:36])


def test_back_project_keeps_the_pixels_and_takes_the_depth():
    from closecap.cameras import Rig, project

    cams = ring_cameras(2)
    rig = Rig.from_cameras(cams)
    X = np.random.default_rng(0).normal(0, 0.3, (23, 3)) + [0, 0, 1.0]
    px = project(cams[0], X)
    nxy = rig.normalize(px[None], np.zeros(1, int))[0]
    pred = np.concatenate([X + [0.0, 0.0, 0.0], np.ones((23, 1))], 1)
    conf = np.full(23, 0.8)
    conf[3] = 0.0
    out = back_project(rig, 0, nxy, conf, pred)
    np.testing.assert_allclose(out[conf > 0, :3], X[conf > 0], atol=1e-6)
    assert out[3, 3] == 0 and np.allclose(out[conf > 0, 3], 0.3 * 0.8)


def test_sparse_settings_are_chosen_per_unit():
    cfg = FitConfig.for_mode()
    units = [
        Unit(0, 0, np.zeros((1, 23, 2)), np.zeros((1, 23)), np.ones(1), np.zeros(10), num_views=n)
        for n in (0, 1, 2, 3, 4)
    ]
    prior, temporal = sparse_scales(units, cfg)
    s = cfg.sparse.pose_prior_scale
    np.testing.assert_allclose(prior, [1, s, s, s, 1])
    np.testing.assert_allclose(temporal, [1, cfg.sparse.single_view_temporal_scale, 1, 1, 1])
    prior, temporal = sparse_scales(units, FitConfig.for_mode("paper"))
    assert (prior == 1).all() and (temporal == 1).all()


@pytest.fixture(scope="module")
def model():
    return _stick()


def test_a_person_seen_by_one_view_is_fitted_from_the_warm_start(model):
    rng = np.random.default_rng(7)
    cams = ring_cameras(2)
    seq = smooth_motion(rng, 8, [0.3, -0.2, 0.1, 0.0], [0, 0, 0.3], [0.2, 0.1, 0.0])

    def one_view_late(pid, f, kp2d):
        kp2d = kp2d.copy()
        if f >= 4:
            kp2d[1, :, 2] = 0.0
        return kp2d

    frames, truth = make_tracks(model, cams, {0: seq}, rng, noise_px=1.0, corrupt=one_view_late)
    cfg = FitConfig(shape_window=3)
    out = list(fit_sequence(frames, cams, model, cfg, prior=PRIOR))
    assert [len(fb.people) for fb in out] == [1] * 8
    for fb in out[4:]:
        body = fb.people[0]
        assert body.extra["views"] == 1 and body.extra["init"] == "warm"
        err = np.linalg.norm(fitted_keypoints(model, body) - truth[0][fb.frame], axis=1).mean()
        assert err < 0.08
    off = list(fit_sequence(frames, cams, model, cfg.updated(single_view=False), prior=PRIOR))
    assert [len(fb.people) for fb in off] == [1] * 4 + [0] * 4


def test_bench_takes_3_views_and_a_views_setting(capsys):
    from closecap import cli
    from closecap.commands.bench import config_from_args
    from closecap.eval.bench import BenchConfig

    assert 3 in BenchConfig().views and 3 in BenchConfig.quick().views
    args = cli.build_parser().parse_args(["bench", "--views", "2", "3"])
    assert config_from_args(args).views == (2, 3)
    assert cli.main(["bench", "--views", "13"]) == 2
    assert "--views" in capsys.readouterr().err


def _mirror_first_view(scene, person: int, view: int, frame: int) -> list[FrameDetections]:
    """The scene's frames with ``person``'s detection in ``view`` left/right swapped at
    ``frame`` (a detector's swap on the frame the person first appears)."""
    out = []
    perm = list(COCO23_FLIP)
    for f, (fr, truth) in enumerate(zip(scene.frames, scene.truth, strict=True)):
        views = list(fr.views)
        if f == frame:
            views[view] = tuple(
                Person2D(d.keypoints[perm], d.box, d.score) if t == person else d
                for d, t in zip(fr.views[view], truth[view], strict=True)
            )
        out.append(FrameDetections(fr.frame, tuple(views)))
    return out


def test_a_mirrored_first_frame_does_not_mirror_the_track_for_good():
    # two views: a new person's first view swapped makes the other view swap to agree
    # (both orientations fit the epipolar geometry alike); the detector's own labels of
    # the next frames (neither swapped) must win over the mirrored track
    scene = close_contact_scene(num_views=2, num_frames=12, false_positive_rate=0.0, seed=5)
    frames = _mirror_first_view(scene, 1, 0, 0)
    tracks = list(track_sequence(frames, scene.cams, TrackConfig()))
    perm = list(COCO23_FLIP)
    for ft in tracks[1:]:
        truth = scene.points3d[ft.frame]
        for p in ft.people:
            X = p.keypoints3d
            ok = X[:, 3] > 0
            errs = [np.linalg.norm(X[ok, :3] - t[ok], axis=1).mean() for t in truth]
            right = min(errs)
            flip = truth[int(np.argmin(errs))][perm]
            mirror = np.linalg.norm(X[ok, :3] - flip[ok], axis=1).mean()
            assert right < 0.12 and right < 0.5 * mirror, (ft.frame, p.id, right, mirror)


def test_a_person_relabelled_by_the_tracker_is_fitted_afresh(model):
    # the tracker swaps a person's left and right between two frames (it corrected a
    # mirrored track): the previous fit is a mirror image, no warm start
    from closecap.fit.motion import relabelled

    rng = np.random.default_rng(3)
    X = rng.normal(0, 0.3, (23, 3)) + [0, 0, 1.0]
    skel = np.concatenate([X, np.ones((23, 1))], 1)
    moved = skel + [0.02, 0.0, 0.0, 0.0]
    assert not relabelled(skel, moved)
    assert relabelled(skel, moved[list(COCO23_FLIP)])
    cams = ring_cameras(2)
    seq = smooth_motion(rng, 6, [0.3, -0.2, 0.1, 0.0], [0, 0, 0.3], [0.2, 0.1, 0.0])

    frames, _ = make_tracks(model, cams, {0: seq}, rng, noise_px=1.0)
    perm = list(COCO23_FLIP)
    for f in range(3):  # the first three frames mirrored in 2D and in 3D
        p = frames[f].people[0]
        flipped = TrackedPerson(
            p.id, p.detection_index, p.keypoints2d[:, perm], p.keypoints3d[perm]
        )
        frames[f] = FrameTracks(frames[f].frame, (flipped,))
    out = list(fit_sequence(frames, cams, model, FitConfig(shape_window=2), prior=PRIOR))
    inits = [fb.people[0].extra["init"] for fb in out]
    assert inits[3] == "scratch" and inits[4:] == ["warm"] * 2
