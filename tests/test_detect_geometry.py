"""Letterbox geometry, its inverse, NMS and the YOLO output decoding (NumPy only)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from closecap.detect.base import DetectConfig, decode_pose_output
from closecap.detect.geometry import (
    PAD_VALUE,
    box_iou,
    input_size_for,
    letterbox_geometry,
    letterbox_image,
    nms,
    xywh_to_xyxy,
)


def test_input_size_follows_orientation():
    assert input_size_for((1088, 1920)) == (384, 640)  # portrait: w=384, h=640
    assert input_size_for((1920, 1080)) == (640, 384)  # landscape
    assert input_size_for((640, 640)) == (640, 640)
    assert input_size_for((1920, 1080), long_side=960) == (960, 544)


def test_letterbox_matches_ultralytics_rounding():
    box = letterbox_geometry((1088, 1920), (384, 640))
    assert box.scale == pytest.approx(1 / 3)
    assert box.resized == (363, 640)
    # (384 - 363) / 2 = 10.5 -> left round(10.4) = 10, right 11
    assert (box.pad_x, box.pad_y) == (10, 0)


@given(
    sw=st.integers(16, 4000),
    sh=st.integers(16, 4000),
    dw=st.sampled_from([320, 384, 640, 960]),
    dh=st.sampled_from([320, 384, 640, 960]),
)
@settings(max_examples=60, deadline=None)
def test_letterbox_round_trip_and_bounds(sw, sh, dw, dh):
    box = letterbox_geometry((sw, sh), (dw, dh))
    assert 0 < box.resized[0] <= dw and 0 < box.resized[1] <= dh
    assert box.pad_x >= 0 and box.pad_y >= 0
    assert box.pad_x + box.resized[0] <= dw and box.pad_y + box.resized[1] <= dh
    pts = np.array([[0.0, 0.0], [sw, sh], [sw / 3, sh / 7]])
    np.testing.assert_allclose(box.to_image(box.to_input(pts)), pts, atol=1e-9 * max(sw, sh))
    # The image's corners map inside the input, within one pixel of the scaled area.
    far = box.to_input(np.array([sw, sh], float))
    assert far[0] <= box.pad_x + box.resized[0] + 1 and far[1] <= box.pad_y + box.resized[1] + 1


def test_letterbox_image_places_pixels_where_geometry_says():
    img = np.zeros((1920, 1088, 3), np.uint8)
    img[600:660, 300:360] = 255  # a white square, centre (330, 630) - half-pixel offsets aside
    box = letterbox_geometry((1088, 1920), (384, 640))
    out = letterbox_image(img, box)
    assert out.shape == (640, 384, 3)
    assert (out[:, : box.pad_x] == PAD_VALUE).all()  # left padding
    assert (out[:, box.pad_x + box.resized[0] :] == PAD_VALUE).all()  # right padding
    ys, xs = np.nonzero(out[..., 0] > 128)
    centre_in = np.array([xs.mean() + 0.5, ys.mean() + 0.5])  # pixel centres
    np.testing.assert_allclose(box.to_image(centre_in), [330, 630], atol=2.0)
    # A reusable buffer gives the same result.
    buf = np.full((640, 384, 3), PAD_VALUE, np.uint8)
    np.testing.assert_array_equal(letterbox_image(img, box, buf), out)


def _nms_reference(boxes, scores, thr):
    keep = []
    for i in sorted(range(len(scores)), key=lambda i: (-scores[i], i)):
        if all(box_iou(boxes[i], boxes[[k]])[0] <= thr for k in keep):
            keep.append(i)
    return keep


@given(st.integers(0, 40), st.floats(0.1, 0.9), st.integers(0, 10_000))
@settings(max_examples=60, deadline=None)
def test_nms_equals_brute_force(n, thr, seed):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 100, (n, 2))
    wh = rng.uniform(5, 40, (n, 2))
    boxes = np.concatenate([xy, xy + wh], axis=1)
    scores = rng.uniform(0, 1, n)
    got = nms(boxes, scores, thr).tolist()
    assert got == _nms_reference(boxes, scores, thr)


def test_nms_suppresses_duplicates_keeps_separate():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], float)
    scores = np.array([0.8, 0.9, 0.7])
    assert nms(boxes, scores, 0.5).tolist() == [1, 2]
    assert nms(boxes, scores, 0.99).tolist() == [1, 0, 2]
    assert nms(np.zeros((0, 4)), np.zeros(0)).tolist() == []


def test_xywh_to_xyxy():
    np.testing.assert_allclose(xywh_to_xyxy(np.array([10.0, 20, 4, 6])), [8, 17, 12, 23])


def test_decode_maps_back_to_image_and_keeps_best():
    box = letterbox_geometry((1088, 1920), (384, 640))
    a = 10
    raw = np.zeros((56, a), np.float32)
    # Person: box centred at input (100, 200), 40x120; keypoint j at input (100 + j, 200 + j).
    for anchor, score in ((3, 0.9), (4, 0.6)):  # two overlapping candidates
        raw[:4, anchor] = [100, 200, 40, 120]
        raw[4, anchor] = score
        kp = np.stack([100 + np.arange(17), 200 + np.arange(17), np.full(17, 0.8)], 1)
        raw[5:, anchor] = kp.ravel()
    raw[:5, 7] = [300, 300, 10, 10, 0.1]  # below conf
    people = decode_pose_output(raw, box, DetectConfig(conf=0.25, iou=0.7))
    assert len(people) == 1
    p = people[0]
    assert p.score == pytest.approx(0.9)
    assert p.keypoints.shape == (23, 3)
    assert (p.keypoints[17:, 2] == 0).all()  # no feet from a COCO-17 model
    np.testing.assert_allclose(p.keypoints[:17, 2], 0.8, atol=1e-6)
    np.testing.assert_allclose(
        p.keypoints[5, :2], box.to_image(np.array([105.0, 205.0])), atol=1e-4
    )
    np.testing.assert_allclose(
        p.box, box.to_image(np.array([[80.0, 140], [120, 260]])).ravel(), atol=1e-4
    )
    assert decode_pose_output(np.zeros((56, 5), np.float32), box, DetectConfig()) == []


def _skeleton(cx, cy):
    rng = np.random.default_rng(int(cx * 7 + cy))
    xy = np.stack([cx + rng.uniform(-20, 20, 17), cy + rng.uniform(-50, 50, 17)], 1)
    return np.concatenate([xy, np.full((17, 1), 0.9)], 1)


def test_pose_aware_nms_keeps_people_in_contact():
    from closecap.detect.geometry import keypoint_oks

    boxes = np.array([[0, 0, 40, 100], [2, 1, 41, 101], [1, 0, 40, 100]], float)
    scores = np.array([0.9, 0.8, 0.7])
    a = _skeleton(20, 50)
    duplicate = a + np.array([1.5, -1.0, 0.0])  # same person, a pixel or two off
    other = _skeleton(22, 48)  # another person in the same box
    kps = np.stack([a, duplicate, other])
    oks = keypoint_oks(a, kps, area=4000)
    assert oks[0] == pytest.approx(1.0) and oks[1] > 0.9 and oks[2] < 0.3
    assert nms(boxes, scores, 0.7).tolist() == [0]  # box NMS loses the second person
    assert nms(boxes, scores, 0.7, keypoints=kps, oks_threshold=0.5).tolist() == [0, 2]
    # No confident keypoints: falls back to box NMS.
    blind = kps.copy()
    blind[:, :, 2] = 0
    assert nms(boxes, scores, 0.7, keypoints=blind, oks_threshold=0.5).tolist() == [0]


def test_overlay_draws_on_a_copy():
    from closecap.types import Person2D
    from closecap.viz.overlay2d import draw_people

    img = np.zeros((200, 100, 3), np.uint8)
    kp = np.zeros((23, 3))
    kp[5] = [30, 60, 0.9]  # left shoulder
    kp[7] = [30, 120, 0.9]  # left elbow: one limb drawn
    kp[9] = [80, 180, 0.1]  # left wrist below min_conf: not drawn
    out = draw_people(img, [Person2D(keypoints=kp, box=np.array([10.0, 40, 60, 150]), score=0.9)])
    assert img.max() == 0  # input untouched
    assert out[90, 30].any()  # on the shoulder-elbow line
    assert out[40, 35].any() and out[150, 35].any()  # box edges
    assert not out[190, 90].any()  # nothing near the unconfident wrist


def test_one_palette_for_every_picture():
    """Detection overlays, track overlays, meshes and plots take person colours from viz.colors."""
    import closecap.viz.overlay2d as overlay2d
    from closecap.viz.colors import person_bgr, person_color, person_hex

    for i in range(10):
        r, g, b = person_color(i)
        assert person_bgr(i) == (round(255 * b), round(255 * g), round(255 * r))
        assert person_hex(i) == "#" + "".join(f"{round(255 * c):02x}" for c in (r, g, b))

    assert overlay2d.person_bgr is person_bgr
