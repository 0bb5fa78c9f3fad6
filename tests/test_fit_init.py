import numpy as np
import pytest
from test_fit_support import random_pose, rodrigues, stick_body_model

from closecap.fit.init import init_global, kabsch, rotmat_to_rotvec


def test_kabsch_recovers_rotation_and_translation():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(6, 3))
    R = rodrigues(np.array([0.3, -1.2, 2.0]))
    t = np.array([1.0, -2.0, 0.5])
    Rf, tf = kabsch(src, src @ R.T + t)
    np.testing.assert_allclose(Rf, R, atol=1e-12)
    np.testing.assert_allclose(tf, t, atol=1e-12)


@pytest.mark.parametrize(
    "rv",
    [
        [0, 0, 0],
        [0.1, 0.2, -0.3],
        [0, 0, np.pi - 1e-6],
        [np.pi / np.sqrt(2), np.pi / np.sqrt(2), 0],
        [2.0, -1.0, 0.5],
    ],
)
def test_rotvec_round_trip(rv):
    rv = np.asarray(rv, float)
    back = rotmat_to_rotvec(rodrigues(rv))
    np.testing.assert_allclose(rodrigues(back), rodrigues(rv), atol=1e-6)


def test_init_global_places_model_on_skeleton():
    """Rh/Th found from a torso-only skeleton reproduce the true global placement."""
    model = stick_body_model()
    rng = np.random.default_rng(1)
    betas = np.array([0.3, 0.0, -0.2, 0.1])
    Rh, Th = np.array([0.2, -0.1, 2.5]), np.array([1.0, -0.5, 0.05])
    pose = random_pose(rng, 0.0)
    kp = model.keypoints(pose[None], betas[None], Rh[None], Th[None])[0]
    kp3d = np.zeros((23, 4))
    kp3d[[5, 6, 11, 12], :3] = kp[[5, 6, 11, 12]]
    kp3d[[5, 6, 11, 12], 3] = 1.0
    Rf, Tf = init_global(model, betas, kp3d)
    np.testing.assert_allclose(rodrigues(Rf), rodrigues(Rh), atol=1e-9)
    np.testing.assert_allclose(Tf, Th, atol=1e-9)


def test_init_global_falls_back_and_reports_missing():
    model = stick_body_model()
    kp3d = np.zeros((23, 4))
    assert init_global(model, np.zeros(4), kp3d) is None
    kp3d[0] = [1.0, 2.0, 1.6, 0.9]
    Rh, Th = init_global(model, np.zeros(4), kp3d)
    assert np.allclose(Rh, 0)
    nose = model.keypoints(np.zeros((1, 72)), np.zeros((1, 4)), Rh[None], Th[None])[0, 0]
    np.testing.assert_allclose(nose, [1.0, 2.0, 1.6], atol=1e-9)


def test_monocular_points_land_near_the_true_depth():
    from test_fit_support import project, ring_cameras

    from closecap.fit.frame import _monocular_points

    model = stick_body_model()
    cams = ring_cameras(3)
    Th = np.array([0.8, -0.6, 0.0])
    kp = model.keypoints(np.zeros((1, 72)), np.zeros((1, 4)), np.zeros((1, 3)), Th[None])[0]
    px = project(cams, kp)
    conf = np.zeros((3, 23))
    conf[1] = 0.9  # only view 1 sees the person
    pts = _monocular_points(cams, px, conf)
    assert np.all(pts[:, 3] == 0.9)
    cam = cams[1]
    depth_true = (cam.R @ kp.mean(0) + cam.t)[2]
    depth_est = (cam.R @ pts[:, :3].mean(0) + cam.t)[2]
    assert abs(depth_est - depth_true) < 0.25 * depth_true
    # the back-projected points reproject onto the detections
    np.testing.assert_allclose(project([cam], pts[:, :3])[0], px[1], atol=1e-6)
