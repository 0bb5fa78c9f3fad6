"""The paper mode's cross-view matcher (closecap.track.matching) on wide baselines.

A synthetic textured two-person scene (toy body, procedural texture per person,
closecap.eval.images) seen by 4 cameras 90 degrees apart: the body-part colour
evidence pairs the right people across views (Eq. 6 ratio above epsilon = 0.3 for
the same person, below for the other), and the paper tracker keeps the identities
over frames when the detections come in shuffled order.
"""

import numpy as np
import pytest

from closecap.eval import rigs, synth
from closecap.eval.images import scene_images
from closecap.eval.noise import NoiseConfig
from closecap.eval.toybody import toy_body_model
from closecap.keypoints import COCO23_FLIP
from closecap.track import TrackConfig, matching, track_sequence
from closecap.types import FrameDetections

EPS = 0.3  # the paper's Eq. 6 threshold


@pytest.fixture(scope="module")
def scene():
    """4 views 90 degrees apart, two people 1.2 m apart orbiting (front, side, back)."""
    model = toy_body_model()
    cams = rigs.ring_rig(4, size=(648, 486), start_deg=20.0)
    sc = synth.procedural_scene(model, cams, frames=4, seed=1, distance=1.2)
    dets = synth.render_detections(sc, NoiseConfig(false_positive_rate=0.0, miss_rate=0.0))
    images = list(scene_images(sc, seed=1))
    return cams, dets, images


def _arrays(fd):
    kps = [np.array([p.keypoints for p in ps]).reshape(-1, 23, 3) for ps in fd.views]
    boxes = [np.array([p.bbox() for p in ps]).reshape(-1, 4) for ps in fd.views]
    return kps, boxes


def test_samples_mirror_onto_each_other():
    m = matching.SAMPLE_MIRROR
    np.testing.assert_array_equal(m[m], np.arange(len(m)))
    np.testing.assert_allclose(matching.SAMPLES[:, list(COCO23_FLIP)], matching.SAMPLES[m])
    np.testing.assert_allclose(matching.SAMPLES.sum(1), 1.0)


def test_part_samples_read_the_colour_under_the_skeleton():
    img = np.zeros((200, 200, 3), np.uint8)
    img[:, :100] = (0, 0, 255)  # red left half (BGR)
    img[:, 100:] = (255, 0, 0)  # blue right half
    kp = np.zeros((1, 23, 3))
    kp[0, :, :2] = (50, 100)
    kp[0, :, 2] = 0.9
    pts, valid, desc = matching.part_samples(img, kp, radius_frac=0.05, scale=1.0)
    assert valid.all() and np.allclose(pts, (50, 100))
    assert (desc[0, :, 1] > 50).all()  # Lab a* of red: strongly positive
    kp[0, :, 0] = 150
    _, _, desc2 = matching.part_samples(img, kp, radius_frac=0.05, scale=1.0)
    assert (desc2[0, :, 2] < -50).all()  # Lab b* of blue: strongly negative
    kp[0, 5, 2] = 0.05  # left shoulder not confident: its torso samples are not used
    _, valid, _ = matching.part_samples(img, kp, scale=1.0, min_conf=0.3)
    assert not valid[0, 0] and valid[0, -1]


@pytest.mark.parametrize("band", [0.06, None])
def test_wide_baseline_ratios_separate_right_and_wrong_pairs(scene, band):
    cams, dets, images = scene
    right, wrong = [], []
    for f, fd in enumerate(dets.frames):
        kps, boxes = _arrays(fd)
        ev = matching.frame_evidence(
            "parts", images[f], kps, boxes, cams, band=band, colour_threshold=15.0, min_conf=0.3
        )
        ids = dets.view_ids[f]
        for a in range(4):
            for b in range(4):
                if a == b:
                    continue
                r = ev.ratio(a, b)
                for i, pa in enumerate(ids[a]):
                    for j, pb in enumerate(ids[b]):
                        if np.isfinite(r[i, j]):
                            (right if pa == pb else wrong).append(r[i, j])
    right, wrong = np.array(right), np.array(wrong)
    assert len(right) >= 60 and len(wrong) >= 60
    assert (right > EPS).all(), np.sort(right)[:5]
    assert (wrong < EPS).all(), np.sort(wrong)[-5:]


def test_sift_fails_where_the_parts_matcher_holds(scene):
    """The reason for the matcher: SIFT's ratios stay under epsilon for right pairs too."""
    cams, dets, images = scene
    kps, boxes = _arrays(dets.frames[0])
    ev = matching.frame_evidence("sift", images[0], kps, boxes, None, band=None, scale=1.0)
    ids = dets.view_ids[0]
    r = ev.ratio(0, 2)  # opposite views: front and back
    same = [r[i, j] for i, pa in enumerate(ids[0]) for j, pb in enumerate(ids[2]) if pa == pb]
    assert max(same) < EPS


def _shuffled(dets, seed=0):
    rng = np.random.default_rng(seed)
    frames, truth = [], []
    for fd, ids in zip(dets.frames, dets.view_ids, strict=True):
        views, tv = [], []
        for ps, iv in zip(fd.views, ids, strict=True):
            order = rng.permutation(len(ps))
            views.append(tuple(ps[i] for i in order))
            tv.append([int(iv[i]) for i in order])
        frames.append(FrameDetections(fd.frame, tuple(views)))
        truth.append(tv)
    return frames, truth


def test_paper_mode_keeps_identities_across_wide_baseline_views(scene):
    cams, dets, images = scene
    frames, truth = _shuffled(dets)
    cfg = TrackConfig(mode="paper", image_scale=1.0, orb_features=800)
    out = list(track_sequence(frames, cams, cfg, images=images))
    own: dict[int, set[int]] = {}
    for ft, tv in zip(out, truth, strict=True):
        assert len(ft.people) == 2
        for p in ft.people:
            for v, d in enumerate(p.detection_index):
                assert d >= 0
                own.setdefault(p.id, set()).add(tv[v][d])
    assert sorted(own) == [0, 1] and all(len(s) == 1 for s in own.values())
    assert own[0] != own[1]


def test_left_right_flip_found_by_epipolar_geometry(scene):
    cams, dets, _ = scene
    fd, ids = dets.frames[0], dets.view_ids[0]
    kp = np.stack([fd.views[v][list(ids[v]).index(0)].keypoints for v in range(4)])
    F = matching.fundamental_matrices(cams)
    assert not matching.left_right_flips(cams, F, kp).any()
    kp[2] = kp[2][list(COCO23_FLIP)]
    assert matching.left_right_flips(cams, F, kp).tolist() == [False, False, True, False]
