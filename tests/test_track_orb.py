"""The paper's image-feature similarities (Eq. 1-7) and its spatio-temporal tracker,
on synthetic textured images: each person is a distinct random texture."""

import cv2
import numpy as np
import pytest

from closecap.cameras import Rig
from closecap.track import TrackConfig, orb, track_sequence
from closecap.track._synth import ring_cameras
from closecap.track.hungarian import assign_max_score, greedy_max_score
from closecap.track.spatial import SpatioTemporalTracker
from closecap.track.temporal import Slot, keypoint_similarity, penalize
from closecap.types import FrameDetections, Person2D

H, W = 480, 640


def texture(seed, h=240, w=120):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST)
    for _ in range(25):
        c = tuple(int(x) for x in rng.integers(0, 255, 3))
        cv2.circle(
            img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(3, 15)), c, -1
        )
    return img


TEX = [texture(1), texture(2)]
GRID = np.array([[x, y] for y in np.linspace(0.05, 0.95, 6) for x in (0.2, 0.5, 0.8)])[:23]


def person(box):
    x0, y0, x1, y1 = box
    n = len(GRID)
    kp = np.zeros((23, 3))
    kp[:n, 0] = x0 + GRID[:, 0] * (x1 - x0)
    kp[:n, 1] = y0 + GRID[:, 1] * (y1 - y0)
    kp[:n, 2] = 0.9
    return Person2D(kp, box=np.array(box, float))


def boxes_at(view, frame):
    """People's boxes in a view: scale and place differ per view, drift over time."""
    s = [1.0, 0.8, 1.2][view]
    out = []
    for p in range(2):
        x0 = 80 + 260 * p + 4 * frame + 30 * view
        y0 = 60 + 10 * view
        out.append((x0, y0, x0 + 120 * s, y0 + 240 * s))
    return out


def render(view, frame, seed=0):
    rng = np.random.default_rng((seed, view, frame))
    img = cv2.GaussianBlur(rng.integers(0, 60, (H, W, 3), dtype=np.uint8), (5, 5), 0)
    for p, (x0, y0, x1, y1) in enumerate(boxes_at(view, frame)):
        x0, y0, x1, y1 = (int(round(v)) for v in (x0, y0, x1, y1))
        img[y0:y1, x0:x1] = cv2.resize(TEX[p], (x1 - x0, y1 - y0))
    return img


def scene(num_frames=6, shuffle_seed=0):
    rng = np.random.default_rng(shuffle_seed)
    frames, images, truth = [], [], []
    for f in range(num_frames):
        views, tv = [], []
        for v in range(3):
            order = rng.permutation(2)
            b = boxes_at(v, f)
            views.append(tuple(person(b[i]) for i in order))
            tv.append(list(order))
        frames.append(FrameDetections(f, tuple(views)))
        images.append([render(v, f) for v in range(3)])
        truth.append(tv)
    return frames, images, truth


def test_box_helpers():
    pts = np.array([[5.0, 5.0], [50.0, 50.0]])
    inb = orb.points_in_boxes(pts, np.array([[0, 0, 10, 10], [40, 40, 60, 60]], float))
    assert inb.tolist() == [[True, False], [False, True]]
    kp = np.array([[[10.0, 20.0, 1.0], [0.0, 0.0, 0.0]]])
    kb = orb.keypoint_boxes(kp, np.array([[0, 0, 100, 200]], float), 0.1)
    np.testing.assert_allclose(kb[0, 0], [0, 10, 20, 30])  # side 10% of 200
    assert not orb.points_in_boxes(np.array([[0.5, 0.5]]), kb[0, 1])[0]  # empty box


def test_temporal_similarities_prefer_the_same_person():
    b0 = np.array(boxes_at(0, 0))
    b1 = np.array(boxes_at(0, 1))
    f0 = orb.detect_features(render(0, 0), b0, "orb", 2000, 1.0)
    f1 = orb.detect_features(render(0, 1), b1, "orb", 2000, 1.0)
    m = orb.match_features(f0, f1)
    assert len(m) > 50
    k0 = np.stack([person(b).keypoints for b in b0])
    k1 = np.stack([person(b).keypoints for b in b1])
    pd = orb.pose_similarity(f0, f1, m, k0, b0, k1, b1, 0.1)  # Eq. 1
    bo = orb.box_similarity(f0, f1, m, b0, b1)  # Eq. 2
    for s in (pd, bo, pd + bo):
        assert s[0, 0] > 3 * s[0, 1] and s[1, 1] > 3 * s[1, 0]
    assert bo.max() <= 0.5  # BI / (features in B1 + features in B2)


def test_cross_view_sift_similarity_prefers_the_same_person():
    ba, bb = np.array(boxes_at(0, 0)), np.array(boxes_at(2, 0))
    fa = orb.detect_features(render(0, 0), ba, "sift", 2000, 1.0)
    fb = orb.detect_features(render(2, 0), bb, "sift", 2000, 1.0)
    m = orb.match_features(fa, fb, ratio=0.8)
    bd = orb.match_ratio(fa, fb, m, ba, bb, per="b")  # Eq. 5
    r = orb.match_ratio(fa, fb, m, ba, bb, per="a")  # Eq. 6-7 ratio
    for s in (bd, r):
        assert s[0, 0] > 3 * s[0, 1] and s[1, 1] > 3 * s[1, 0]


def test_eq4_penalty_and_keypoint_fallback():
    kp = np.array([[0, 0, 1.0], [0, 0, 0.5], [0, 0, 0.0]])
    np.testing.assert_allclose(penalize(kp)[:, 2], [0.5, 0.25, 0.0])  # c * mean(c)
    a = np.stack([person(b).keypoints for b in boxes_at(0, 0)])
    ba = np.array(boxes_at(0, 0))
    s = keypoint_similarity(a, ba, a[::-1], ba[::-1], 0.1)
    assert s[0, 1] > s[0, 0] and s[1, 0] > s[1, 1]


def test_greedy_eq7_differs_from_hungarian():
    score = np.array([[10.0, 9.0], [9.0, 0.0]])
    assert greedy_max_score(score) == [(0, 0), (1, 1)]
    assert sorted(assign_max_score(score)) == [(0, 1), (1, 0)]


def labels(out, truth):
    """For each output id, the set of true people its detections belong to."""
    own = {}
    for ft, tv in zip(out, truth, strict=True):
        for p in ft.people:
            for v, d in enumerate(p.detection_index):
                if d >= 0:
                    own.setdefault(p.id, set()).add(int(tv[v][d]))
    return own


@pytest.mark.parametrize("mode", ["paper", "temporal"])
def test_paper_tracker_labels_views_and_frames_consistently(mode):
    frames, images, truth = scene(num_frames=4)
    cams = ring_cameras(3, size=(W, H))
    cfg = TrackConfig(mode=mode, image_scale=1.0, orb_features=800)
    out = list(track_sequence(frames, cams, cfg, images=images))
    own = labels(out, truth)
    assert sorted(own) == [0, 1] and all(len(s) == 1 for s in own.values())
    assert own[0] != own[1]
    assert all(len(f.people) == 2 for f in out)


@pytest.mark.parametrize("matcher", ["parts", "sift"])
def test_spatial_step_repairs_a_wrong_label_eq6_eq7(matcher):
    frames, images, truth = scene(num_frames=3)
    cams = ring_cameras(3, size=(W, H))
    cfg = TrackConfig(  # these flat textures have no 3D geometry: no epipolar band
        mode="paper",
        image_scale=1.0,
        orb_features=800,
        spatial_matcher=matcher,
        match_epipolar=None,
    )
    tr = SpatioTemporalTracker(Rig(cams), cfg, spatial=True)
    for f in range(2):
        tr.step(frames[f], images[f])
    good = [[s.detection for s in tr.slots[v]] for v in range(3)]
    tr.slots[1] = tr.slots[1][::-1]  # corrupt view 1's labels
    kps = [np.stack([p.keypoints for p in fv]) for fv in frames[1].views]
    boxes = [np.stack([p.bbox() for p in fv]) for fv in frames[1].views]
    cross = tr._cross_view(images[1], kps, boxes)
    tr._spatial(kps, boxes, cross)
    assert tr.relabels >= 1
    assert [[s.detection for s in tr.slots[v]] for v in range(3)] == good


def test_carried_pose_keeps_label_with_penalised_confidence():
    frames, images, truth = scene(num_frames=3)
    cams = ring_cameras(3, size=(W, H))
    lost = list(frames)
    views = list(lost[2].views)
    views[0] = views[0][:1]  # one person missing in view 0 on frame 2
    lost[2] = FrameDetections(2, tuple(views))
    out = list(
        track_sequence(
            lost,
            cams,
            TrackConfig(mode="temporal", image_scale=1.0, orb_features=800),
            images=images,
        )
    )
    carried = [p for p in out[2].people if p.detection_index[0] < 0]
    assert len(carried) == 1
    prev = next(p for p in out[1].people if p.id == carried[0].id)
    c_prev = prev.keypoints2d[0, :, 2]
    np.testing.assert_allclose(carried[0].keypoints2d[0, :, 2], c_prev * c_prev.mean())


def test_slot_defaults():
    assert Slot().keypoints is None and Slot().detection == -1


@pytest.mark.parametrize("lost", ["carried", "false_positive"])
def test_spatial_step_gives_a_missed_person_back_its_label(lost):
    """The temporal step lost a person in one view (its label carries the old pose, or
    holds a false positive) while its detection is there: Eq. 6-7 hand the detection
    back (the free detection passes Eq. 6 for the label, the carried pose cannot)."""
    frames, images, truth = scene(num_frames=3)
    cams = ring_cameras(3, size=(W, H))
    cfg = TrackConfig(mode="paper", image_scale=1.0, orb_features=800, match_epipolar=None)
    tr = SpatioTemporalTracker(Rig(cams), cfg, spatial=True)
    for f in range(2):
        tr.step(frames[f], images[f])
    good = [[s.detection for s in tr.slots[v]] for v in range(3)]
    kps = [np.stack([p.keypoints for p in fv]) for fv in frames[1].views]
    boxes = [np.stack([p.bbox() for p in fv]) for fv in frames[1].views]
    s = tr.slots[1][0]
    if lost == "carried":
        tr.slots[1][0] = Slot(penalize(s.keypoints), s.box, -1, 1)
    else:  # a false positive (a pose on the background) took the label
        fp = person((500, 300, 560, 420))
        views = list(frames[1].views)
        views[1] = views[1] + (fp,)
        kps[1] = np.concatenate([kps[1], fp.keypoints[None]])
        boxes[1] = np.concatenate([boxes[1], fp.bbox()[None]])
        tr.slots[1][0] = Slot(fp.keypoints, fp.bbox(), 2, 0)
    cross = tr._cross_view(images[1], kps, boxes)
    tr._spatial(kps, boxes, cross)
    assert [[s.detection for s in tr.slots[v]] for v in range(3)] == good
