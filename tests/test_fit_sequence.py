import itertools

import numpy as np
import pytest
from test_fit_support import (
    fitted_keypoints,
    make_tracks,
    ring_cameras,
    smooth_motion,
    stick_body_model,
)

from closecap.fit import FitConfig, fit_sequence
from closecap.fit.collision import max_overlap, model_radii
from closecap.fit.energy import GaussianPosePrior
from closecap.types import FrameBodies

PRIOR = GaussianPosePrior(69, 0.5)


@pytest.fixture(scope="module")
def model():
    return stick_body_model()


def _mpjpe(model, out, truth):
    errs = []
    for fb in out:
        for b in fb.people:
            errs.append(
                np.linalg.norm(fitted_keypoints(model, b) - truth[b.id][fb.frame], axis=1).mean()
            )
    return 1000 * float(np.mean(errs))


def test_paper_mode_fits_each_frame_from_scratch(model):
    rng = np.random.default_rng(0)
    cams = ring_cameras(8)
    seq = smooth_motion(rng, 3, [0.5, -0.3, 0.2, 0.0], [0, 0, 0.4], [0.1, 0.2, 0.0])
    frames, truth = make_tracks(model, cams, {0: seq}, rng, noise_px=2.0)
    out = list(fit_sequence(frames, cams, model, FitConfig.for_mode("paper"), prior=PRIOR))
    assert [fb.frame for fb in out] == [0, 1, 2]
    assert _mpjpe(model, out, truth) < 12.0
    for fb in out:
        ex = fb.people[0].extra
        assert ex["init"] == "scratch" and ex["iterations"] > 0 and ex["reprojection_px"] < 4
    # shapes are per frame: not all identical
    assert not np.allclose(out[0].people[0].shapes, out[1].people[0].shapes)


@pytest.mark.slow
def test_default_mode_one_shape_per_person_streaming(model):
    rng = np.random.default_rng(1)
    cams = ring_cameras(6)
    people = {
        3: smooth_motion(rng, 8, [0.6, 0.2, -0.3, 0.0], [0, 0, 0.3], [0.6, 0.0, 0.0]),
        7: smooth_motion(rng, 8, [-0.5, 0.1, 0.4, 0.0], [0, 0, 2.8], [-0.6, 0.1, 0.0]),
    }
    frames, truth = make_tracks(model, cams, people, rng, noise_px=2.0)
    consumed = []

    def source():
        for fr in frames:
            consumed.append(fr.frame)
            yield fr

    cfg = FitConfig.for_mode("default", shape_window=4, shape_samples=4)
    gen = fit_sequence(source(), cams, model, cfg, prior=PRIOR)
    first = next(gen)
    assert isinstance(first, FrameBodies) and first.frame == 0
    assert len(consumed) <= 5  # bounded buffering: the window, not the sequence
    out = [first] + list(gen)
    assert [fb.frame for fb in out] == list(range(8))
    for pid in (3, 7):
        shapes = [b.shapes for fb in out for b in fb.people if b.id == pid]
        assert len(shapes) == 8
        assert all(np.array_equal(s, shapes[0]) for s in shapes)
    assert _mpjpe(model, out, truth) < 12.0
    inits = [b.extra["init"] for fb in out[1:] for b in fb.people]
    assert inits.count("warm") == len(inits)
    assert all(b.extra["reprojection_px"] < 5 for fb in out for b in fb.people)


def test_a_disagreeing_view_is_down_weighted(model):
    rng = np.random.default_rng(2)
    cams = ring_cameras(6)
    seq = smooth_motion(rng, 3, [0.2, 0.0, 0.0, 0.0], [0, 0, 1.0], [0.0, 0.0, 0.0])

    def corrupt(pid, f, kp2d):
        kp2d = kp2d.copy()
        kp2d[2, :, :2] += [60.0, -40.0]  # view 2 is off by a constant 72 px
        return kp2d

    frames, truth = make_tracks(model, cams, {0: seq}, rng, noise_px=1.5, corrupt=corrupt)
    base = dict(shape_window=2, shape_samples=2, collision_weight=0.0)
    robust = list(fit_sequence(frames, cams, model, FitConfig().updated(**base), prior=PRIOR))
    naive = list(
        fit_sequence(
            frames,
            cams,
            model,
            FitConfig().updated(view_robust=False, sigma_rel=None, sigma_px=1e4, **base),
            prior=PRIOR,
        )
    )
    e_robust, e_naive = _mpjpe(model, robust, truth), _mpjpe(model, naive, truth)
    assert e_robust < 10.0
    assert e_robust < 0.5 * e_naive


def test_collision_keeps_close_bodies_apart(model):
    """Observations biased into each other make bodies overlap unless the penalty acts."""
    rng = np.random.default_rng(3)
    cams = ring_cameras(8)
    a = smooth_motion(rng, 2, [0.0] * 4, [0, 0, 0.0], [0.0, 0.0, 0.0], scale=0.05, step=0.0)
    b = smooth_motion(rng, 2, [0.0] * 4, [0, 0, np.pi], [0.0, -0.30, 0.0], scale=0.05, step=0.0)
    frames, truth = make_tracks(model, cams, {0: a, 1: b}, rng, noise_px=0.5, skel_noise=0.0)
    # bias: person 1's 2D comes from a body 8 cm closer to person 0
    shifted = [(p, be, Rh, Th + [0, 0.08, 0]) for p, be, Rh, Th in b]
    biased, _ = make_tracks(model, cams, {0: a, 1: shifted}, rng, noise_px=0.5, skel_noise=0.0)
    frames = [
        type(fr)(fr.frame, (fr.people[0], bf.people[1]))
        for fr, bf in zip(frames, biased, strict=True)
    ]
    radii = model_radii(model)  # what the fitter uses for this model
    true_overlap = max_overlap(truth[0][0], truth[1][0], radii=radii)
    res = {}
    for w in (0.0, 2e6):
        cfg = FitConfig().updated(
            collision_weight=w,
            shape_window=1,
            shape_samples=1,
            temporal_pose_weight=0.0,
            temporal_trans_weight=0.0,
        )
        out = list(fit_sequence(frames, cams, model, cfg, prior=PRIOR))
        last = out[-1].people
        res[w] = max_overlap(
            fitted_keypoints(model, last[0]), fitted_keypoints(model, last[1]), radii=radii
        )
    assert res[0.0] > true_overlap + 0.04
    assert res[2e6] < true_overlap + 0.01


def test_people_with_too_few_views_are_skipped(model):
    rng = np.random.default_rng(4)
    cams = ring_cameras(4)
    seq = smooth_motion(rng, 2, [0.0] * 4, [0, 0, 0.0], [0.0, 0.0, 0.0])

    def only_one_view(pid, f, kp2d):
        kp2d = kp2d.copy()
        kp2d[1:, :, 2] = 0.0
        return kp2d

    frames, _ = make_tracks(model, cams, {0: seq}, rng, corrupt=only_one_view)
    out = list(fit_sequence(frames, cams, model, FitConfig(), prior=PRIOR))
    assert [len(fb.people) for fb in out] == [0, 0]


def test_error_falls_with_more_views(model):
    rng = np.random.default_rng(5)
    seq = smooth_motion(rng, 2, [0.3, 0.0, 0.0, 0.0], [0, 0, 0.5], [0.0, 0.0, 0.0])
    errs = []
    for n in (2, 8):
        cams = ring_cameras(n)
        frames, truth = make_tracks(model, cams, {0: seq}, np.random.default_rng(9), noise_px=4.0)
        out = list(
            itertools.islice(
                fit_sequence(frames, cams, model, FitConfig(shape_window=2), prior=PRIOR), 2
            )
        )
        errs.append(_mpjpe(model, out, truth))
    assert errs[1] < errs[0]


def test_one_view_is_fitted_from_a_monocular_placement(model):
    """Seen by a single camera (no triangulated skeleton), min_views=1 still places the
    body at the right depth and fits the image."""
    rng = np.random.default_rng(6)
    cams = ring_cameras(4)
    seq = smooth_motion(rng, 1, [0.0] * 4, [0, 0, 0.4], [1.6, 1.1, 0.0], scale=0.1)

    def one_view(pid, f, kp2d):
        kp2d = kp2d.copy()
        kp2d[1:, :, 2] = 0.0
        return kp2d

    frames, truth = make_tracks(model, cams, {0: seq}, rng, noise_px=1.0, corrupt=one_view)
    frames = [
        type(fr)(
            fr.frame,
            tuple(
                type(p)(p.id, p.detection_index, p.keypoints2d, np.zeros((23, 4)))
                for p in fr.people
            ),
        )
        for fr in frames
    ]
    out = list(fit_sequence(frames, cams, model, FitConfig(min_views=1), prior=PRIOR))
    body = out[0].people[0]
    assert body.extra["reprojection_px"] < 5.0
    kp = fitted_keypoints(model, body)
    # depth is the weak direction of one view: the body centre within 25 cm
    assert np.linalg.norm(kp.mean(0) - truth[0][0].mean(0)) < 0.25


def test_a_jump_the_warm_start_cannot_follow_is_recovered(model):
    """The person turns around between two frames: the warm start is stuck facing the
    wrong way (high reprojection error) and the refit from scratch takes over."""
    rng = np.random.default_rng(7)
    cams = ring_cameras(6)
    seq = smooth_motion(
        rng, 6, [0.2, 0.0, 0.0, 0.0], [0, 0, 0.3], [0.2, 0.1, 0.0], scale=0.15, step=0.01
    )
    seq[5] = (seq[5][0], seq[5][1], np.array([0, 0, 0.3 + np.pi]), seq[5][3] + [0.5, 0, 0])
    frames, truth = make_tracks(model, cams, {0: seq}, rng, noise_px=1.0)
    res = {}
    for rf in (0.0, 2.0):
        out = list(
            fit_sequence(
                frames, cams, model, FitConfig(shape_window=3, recover_factor=rf), prior=PRIOR
            )
        )
        last = out[5].people[0]
        err = np.linalg.norm(fitted_keypoints(model, last) - truth[0][5], axis=1).mean()
        res[rf] = (1000 * err, last.extra["init"])
    assert res[2.0][1] == "recovered"
    assert res[2.0][0] < 15.0
    assert res[0.0][0] > 2 * res[2.0][0]
