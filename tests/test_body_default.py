"""The embedded default model (exported from anny by tools/export_anny.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_body_jacobian import _random_x, _split, finite_differences

from closecap.body import load_body_model
from closecap.body.model import DEFAULT_MODEL
from closecap.keypoints import COCO23_FLIP, COCO23_NAMES


@pytest.fixture(scope="module")
def model():
    return load_body_model("default")


def test_layout(model):
    assert (model.num_joints, model.num_betas, model.num_vertices) == (24, 10, 13718)
    assert model.posedirs is None and model.up_axis == "z"
    assert model.joint_names[0] == "pelvis" and model.joint_names[23] == "right_hand"
    np.testing.assert_allclose(model.keypoint_regressor.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(model.weights.sum(1), 1.0, atol=1e-12)


def test_mean_shape_stands_upright_on_the_floor(model):
    rest = model.rest_mesh()
    assert abs(rest[:, 2].min()) < 2e-3  # mean of meshes each put on z = 0
    assert 1.55 < rest[:, 2].max() < 1.85
    kp = dict(zip(COCO23_NAMES, model.keypoints(*model.zero_params())[0], strict=True))
    z = {k: v[2] for k, v in kp.items()}
    assert z["nose"] > z["left_shoulder"] > z["left_hip"] > z["left_knee"] > z["left_ankle"]
    assert z["left_ankle"] > z["left_heel"] > -0.01
    assert kp["left_shoulder"][0] > 0.1 and kp["right_shoulder"][0] < -0.1  # +X is left
    assert kp["nose"][1] < kp["left_ear"][1]  # faces -Y
    assert kp["left_big_toe"][1] < kp["left_heel"][1] - 0.15


def test_mean_shape_is_left_right_symmetric(model):
    kp = model.keypoints(*model.zero_params())[0]
    mirrored = kp[list(COCO23_FLIP)] * [-1, 1, 1]
    np.testing.assert_allclose(kp, mirrored, atol=3e-3)


def test_betas_change_shape_and_joints_follow(model):
    poses, betas, rh, th = model.zero_params(2)
    heights = []
    for b in (-2.0, 2.0):
        betas[:] = 0
        betas[0, 0] = b
        heights.append(np.ptp(model.rest_mesh(betas[0])[:, 2]))
    assert abs(heights[1] - heights[0]) > 0.1  # the first component is mostly size
    betas = np.zeros((2, 10))
    betas[0, 0], betas[1, 0] = -2.0, 2.0
    out = model.forward(poses, betas, rh, th)
    for b in range(2):
        rest = out.vertices[b]
        np.testing.assert_allclose(out.joints[b], model.J_regressor @ rest, atol=1e-12)
    knee = model.joint_names.index("left_knee")
    assert abs(out.joints[0, knee, 2] - out.joints[1, knee, 2]) > 0.03


def test_default_jacobian_matches_finite_differences(model):
    x = _random_x(model, 1, np.random.default_rng(5), pose_scale=0.5)
    out = model.jacobian(*_split(model, x), joints=True)
    dk, dj = finite_differences(model, x)
    np.testing.assert_allclose(out.d_keypoints, dk, atol=2e-7)
    np.testing.assert_allclose(out.d_joints, dj, atol=2e-7)
    mesh = model.forward(*_split(model, x))
    np.testing.assert_allclose(out.keypoints, mesh.keypoints, atol=1e-12)


def test_provenance_records_the_checks():
    meta = json.loads(DEFAULT_MODEL.with_suffix(".json").read_text())
    checks = meta["checks"]
    assert checks["pca_variance_kept"] > 0.999
    assert checks["posed_vertex_error_m"]["mean"] < 0.005
    assert "anny" in meta["source"] and "CC0" in meta["source"]
