"""Marker selection by landmark rules, marker error statistics, the toy body model."""

import numpy as np
import pytest

from closecap.eval import markers as MK
from closecap.eval.penetration import winding_numbers
from closecap.eval.toybody import toy_body_model


@pytest.fixture(scope="module")
def toy():
    return toy_body_model()


def test_toy_model_is_a_closed_body_with_keypoints(toy):
    p, b, r, t = toy.zero_params(1)
    out = toy.forward(p, b, r, t)
    kp = out.keypoints[0]
    assert kp.shape == (23, 3)
    assert kp[0, 2] > 1.6 and kp[15, 2] < 0.15  # nose high, ankle low
    # torso centre inside the mesh, a point in front of the chest outside
    w = winding_numbers(np.array([[0, 0, 1.2], [0, -0.5, 1.2]]), out.vertices[0], toy.faces)
    assert w[0] > 0.5 and w[1] < 0.5
    # beta 0 scales the body about the feet
    b[0, 0] = 1.0
    taller = toy.forward(p, b, r, t).keypoints[0]
    assert taller[0, 2] == pytest.approx(kp[0, 2] * 1.1)


def test_body_frame_of_the_toy(toy):
    p, b, r, t = toy.zero_params(1)
    kp = toy.forward(p, b, r, t).keypoints[0]
    np.testing.assert_allclose(MK.body_frame(kp), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-9)
    # rotating the person rotates its frame
    r[0] = [0, 0, np.pi / 2]
    kp2 = toy.forward(p, b, r, t).keypoints[0]
    np.testing.assert_allclose(MK.body_frame(kp2)[0], [1, 0, 0], atol=1e-9)


def test_marker_rules_pick_distinct_surface_points_where_named(toy):
    p, b, r, t = toy.zero_params(1)
    out = toy.forward(p, b, r, t)
    v, kp = out.vertices[0], out.keypoints[0]
    ids = MK.model_marker_vertices(toy)
    assert len(ids) == len(MK.MARKER_NAMES) == 38
    assert len(set(ids.tolist())) == 38
    pos = dict(zip(MK.MARKER_NAMES, v[ids], strict=True))
    assert pos["head_top"][2] > kp[0, 2]  # above the nose
    assert pos["sternum"][1] < 0 < pos["back_mid"][1]  # front is -y on the toy
    assert pos["left_thigh"][0] > 0 > pos["right_thigh"][0]
    assert pos["left_heel"][2] < 0.2 and pos["left_heel"][1] > pos["left_toe"][1]


def test_marker_error_stats_known_values():
    ids = np.array([0, 2])
    gt_verts = np.zeros((3, 4, 3))
    pred = gt_verts.copy()
    pred[0, 0, 0] = 0.01  # frame 0: errors 10, 0 mm -> mean 5
    pred[1, :, 0] = 0.02  # frame 1: 20, 20 -> 20
    pred[2, 2, 1] = 0.03  # frame 2: 0, 30 -> 15
    err = MK.marker_errors(pred, gt_verts[:, ids], ids)
    s = MK.marker_error_stats(err)
    assert s["mean"] == pytest.approx(40 / 3)
    assert s["std"] == pytest.approx(np.std([5, 20, 15]))
    assert s["std_all"] == pytest.approx(np.std([10, 0, 20, 20, 0, 30]))
    assert s["frames"] == 3


def test_stored_default_markers_match_the_rules():
    from closecap.body import load_body_model
    from closecap.errors import CloseCapError

    try:
        model = load_body_model("default")
    except CloseCapError:
        pytest.skip("default body model absent")
    ids = MK.model_marker_vertices(model)
    assert len(set(ids.tolist())) == 38 and ids.max() < model.num_vertices
    p, b, r, t = model.zero_params(1)
    out = model.forward(p, b, r, t)
    ruled = MK.select_marker_vertices(out.vertices[0], out.keypoints[0])
    v = out.vertices[0]
    assert np.linalg.norm(v[ids] - v[ruled], axis=1).max() < 0.03
    pos = dict(zip(MK.MARKER_NAMES, v[ids], strict=True))
    fwd, left, up = MK.body_frame(out.keypoints[0])
    hip = 0.5 * (out.keypoints[0, 11] + out.keypoints[0, 12])
    assert (pos["sternum"] - hip) @ fwd > 0.05 and (pos["upper_back"] - hip) @ fwd < 0
    assert (pos["left_thigh"] - hip) @ left > 0.1 and (pos["right_thigh"] - hip) @ left < -0.1
    assert (pos["head_top"] - pos["navel"]) @ up > 0.6
