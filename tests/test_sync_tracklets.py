"""2D tracklets for the synchronisation: the detector's left-right swaps undone and missed
detections filled in before a view is sampled (closecap.calib.sync_signal)."""

import dataclasses

import numpy as np
import pytest

from closecap.calib.sync import synchronise
from closecap.calib.sync_signal import ViewMotion, chains, fill_gaps, link_people, unmirror
from closecap.eval import rigs
from closecap.eval.noise import NoiseConfig
from closecap.eval.occlusion import keypoint_visibility
from closecap.eval.synth import procedural_scene, render_detections
from closecap.eval.toybody import load_model
from closecap.keypoints import COCO23_FLIP
from closecap.pipeline.sync import motion_of

K = 17
MIRROR = list(COCO23_FLIP[:K])


def _person(cx: float, t: float) -> np.ndarray:
    """(K, 2) a person facing the camera, its left keypoints at +x, moving right."""
    rng = np.random.default_rng(0)
    base = rng.uniform(-40, 40, (K, 2))
    left = np.array([MIRROR[k] > k for k in range(K)])  # left keypoints have odd COCO index
    base[left, 0] = np.abs(base[left, 0]) + 20
    base[~left & (np.arange(K) > 0), 0] = -np.abs(base[~left & (np.arange(K) > 0), 0]) - 20
    base[:, 1] *= 4  # a tall person (size ~ 320 px)
    return base + np.array([cx + 2.0 * t, 500.0])


def _view(F=12, mirrored=(), missing=()):
    xy = np.zeros((F, 2, K, 2))
    conf = np.zeros((F, 2, K))
    for f in range(F):
        for p, cx in enumerate((300.0, 900.0)):
            if (f, p) in missing:
                continue
            kp = _person(cx, f)
            xy[f, p] = kp[MIRROR] if (f, p) in mirrored else kp
            conf[f, p] = 0.9
    return ViewMotion("v", xy, conf, 30.0)


def test_mirrored_frames_are_mirrored_back():
    view = _view(mirrored={(4, 0), (7, 1), (8, 1)})
    links = link_people(view)
    assert links.flip[3, 0] and links.flip[4, 0] and not links.flip[5, 0]
    assert (links.nxt[:-1] >= 0).all()  # the swapped frames stay in their tracklets
    fixed = unmirror(view, links)
    np.testing.assert_allclose(fixed.xy, _view().xy)
    np.testing.assert_array_equal(fixed.conf, _view().conf)


def test_a_long_mirrored_run_is_kept():
    """A tracklet mirrored from frame 3 on (a person turning, not a swap) is left alone."""
    view = _view(mirrored={(f, 0) for f in range(3, 12)})
    links = link_people(view)
    assert links.flip[2, 0]
    np.testing.assert_array_equal(unmirror(view, links).xy, view.xy)


def test_missed_detection_filled_from_its_neighbours():
    view = _view(missing={(5, 1)})
    links = link_people(view)
    assert links.nxt[4, 1] == -1 and links.nxt2[4, 1] == 1
    filled, nxt = fill_gaps(view, links)
    np.testing.assert_allclose(filled.xy[5, 1], _view().xy[5, 1])  # linear motion: exact
    assert filled.conf.shape == view.conf.shape  # the missing person's own slot was free
    assert (nxt[:-1] >= 0).all()
    ch = chains(nxt, 3)
    assert (ch[5, 1] >= 0).all()  # one tracklet through the gap


def test_fill_gaps_adds_a_slot_when_the_frame_has_none_free():
    xy = np.zeros((3, 1, K, 2))
    conf = np.zeros((3, 1, K))
    for f in (0, 2):
        xy[f, 0] = _person(300.0, f)
        conf[f, 0] = 0.9
    # frame 1 shows someone else far away in the only slot
    xy[1, 0] = _person(1500.0, 1)
    conf[1, 0] = 0.9
    view = ViewMotion("v", xy, conf, 30.0)
    filled, nxt = fill_gaps(view, link_people(view))
    assert filled.conf.shape[1] == 2
    np.testing.assert_allclose(filled.xy[1, 1], _person(300.0, 1))
    assert nxt[0, 0] == 1 and nxt[1, 1] == 0


def _no_occlusion(cam, kp, f):
    return keypoint_visibility(cam, kp, np.full((0, 1, 1), np.inf))


@pytest.fixture(scope="module")
def scene():
    return procedural_scene(load_model("toy"), rigs.ring_rig(4), frames=80, seed=1)


@pytest.mark.parametrize("noise, within", [(dict(swap_rate=0.1), 0.15), (dict(miss_rate=0.1), 0.1)])
def test_subframe_offsets_with_swaps_and_misses(scene, noise, within):
    """Left-right swaps or missed detections (10 % of the people) with the detector's
    noise otherwise: sub-frame offsets within 0.15 / 0.1 frame (0.35 and 0.35 before swaps
    were undone and gaps filled: a swapped or missing person at the nearest frame moved the
    cost as the offset crossed half frames; 0.12 and 0.06 now)."""
    cfg = dataclasses.replace(
        NoiseConfig(), outlier_rate=0, swap_rate=0, miss_rate=0, false_positive_rate=0
    )
    cfg = dataclasses.replace(cfg, **noise)
    shift = np.array([0.0, 0.4, -1.7, 2.3])
    dets = render_detections(
        scene, noise=cfg, seed=3, visibility_fn=_no_occlusion, time_shift=shift
    )
    views = [
        motion_of(c.name, [fr.views[v] for fr in dets.frames], 30.0)
        for v, c in enumerate(scene.cams)
    ]
    res = synchronise(views, scene.cams)
    assert np.abs(res.offsets - shift).max() < within
