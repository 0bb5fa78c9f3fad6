from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap.cameras import (
    Camera,
    Rig,
    fundamental_matrix,
    look_at,
    pixel_rays,
    project,
    undistort_pixels,
)
from closecap.errors import CalibrationError, CloseCapError


def rot(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def random_camera(rng, ndist=5, model="pinhole", name="c"):
    f = rng.uniform(500, 2000)
    K = np.array([[f, 0, rng.uniform(300, 700)], [0, f * rng.uniform(0.95, 1.05), 400], [0, 0, 1]])
    if model == "fisheye":
        dist = rng.uniform(-0.05, 0.05, 4)
    else:
        dist = np.zeros(ndist)
        if ndist:
            dist[:2] = rng.uniform(-0.2, 0.2, 2)
            dist[2:4] = rng.uniform(-0.002, 0.002, 2)
            if ndist >= 5:
                dist[4] = rng.uniform(-0.05, 0.05)
            if ndist == 8:
                dist[5:] = rng.uniform(-0.05, 0.05, 3)
    return Camera(name, K, dist, rot(rng), rng.normal(size=3), 1000, 800, model)


def points_in_front(rng, cam, n=200):
    xc = np.column_stack([rng.uniform(-0.5, 0.5, (n, 2)), np.ones(n)]) * rng.uniform(1, 8, (n, 1))
    return (xc - cam.t) @ cam.R  # world = R^T (xc - t)


def ring_rig(n=6, radius=4.0, with_dist=True):
    rng = np.random.default_rng(7)
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        R, t = look_at([radius * np.cos(a), radius * np.sin(a), 2.0 + 0.3 * (i % 2)], (0, 0, 1))
        dist = [-0.1, 0.05, 0.001, -0.001, 0.0] if with_dist else []
        K = [[1000 + 20 * i, 0, 960], [0, 1000 + 20 * i, 540], [0, 0, 1]]
        cams.append(Camera(f"cam{i:02d}", K, dist, R, t, 1920, 1080))
    pts = rng.uniform([-1, -1, 0.2], [1, 1, 1.8], (23, 3))
    return cams, pts


@pytest.mark.parametrize("ndist", [0, 4, 5, 8])
def test_project_matches_opencv(ndist):
    rng = np.random.default_rng(ndist)
    for _ in range(5):
        cam = random_camera(rng, ndist)
        X = points_in_front(rng, cam)
        ours = project(cam, X)
        rvec, _ = cv2.Rodrigues(cam.R)
        ref, _ = cv2.projectPoints(X, rvec, cam.t, cam.K, cam.dist if ndist else None)
        assert np.abs(ours - ref[:, 0]).max() < 1e-6


def test_project_fisheye_matches_opencv():
    rng = np.random.default_rng(3)
    for _ in range(5):
        cam = random_camera(rng, model="fisheye")
        X = points_in_front(rng, cam)
        rvec, _ = cv2.Rodrigues(cam.R)
        ref, _ = cv2.fisheye.projectPoints(X[:, None], rvec, cam.t, cam.K, cam.dist)
        assert np.abs(project(cam, X) - ref[:, 0]).max() < 1e-6


def test_project_any_batch_shape_and_behind_is_nan():
    rng = np.random.default_rng(0)
    cam = random_camera(rng)
    X = points_in_front(rng, cam, 24)
    assert np.allclose(project(cam, X.reshape(2, 3, 4, 3)).reshape(-1, 2), project(cam, X))
    behind = cam.center - 2 * cam.viewing_direction
    assert np.isnan(project(cam, behind)).all()
    assert Rig([cam, cam]).project(X).shape == (2, 24, 2)


def test_rig_project_matches_per_camera():
    rng = np.random.default_rng(9)
    cams = [
        random_camera(rng, 5),
        random_camera(rng, 0),
        random_camera(rng, model="fisheye"),
        random_camera(rng, 8),
        random_camera(rng, 4),
    ]
    X = points_in_front(rng, cams[0], 40)
    X = np.vstack([X, cams[1].center - cams[1].viewing_direction])  # behind camera 1
    ours = Rig(cams).project(X)
    for v, cam in enumerate(cams):
        assert np.allclose(ours[v], project(cam, X), equal_nan=True, rtol=0, atol=1e-9)
    assert np.isnan(ours[1, -1]).all()


def test_rig_undistort_matches_per_camera():
    rng = np.random.default_rng(12)
    cams = [
        random_camera(rng, 5),
        random_camera(rng, 0),
        random_camera(rng, model="fisheye"),
        random_camera(rng, 8),
    ]
    px = rng.uniform(100, 700, (4, 30, 2))
    ours = Rig(cams).undistort(px)
    for v, cam in enumerate(cams):
        assert np.allclose(ours[v], undistort_pixels(cam, px[v]), rtol=0, atol=1e-9)
    with pytest.raises(ValueError):
        Rig(cams).undistort(px[:3])


@pytest.mark.parametrize("model,ndist", [("pinhole", 5), ("pinhole", 8), ("fisheye", 4)])
def test_undistort_and_rays_round_trip(model, ndist):
    rng = np.random.default_rng(11)
    cam = random_camera(rng, ndist, model)
    X = points_in_front(rng, cam)
    px = project(cam, X)
    ideal = undistort_pixels(cam, px)
    Xc = X @ cam.R.T + cam.t
    expected = (Xc[:, :2] / Xc[:, 2:]) @ cam.K[:2, :2].T + cam.K[:2, 2]
    assert np.abs(ideal - expected).max() < 1e-6
    o, d = pixel_rays(cam, px)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1)
    assert np.allclose(o, cam.center)
    # the ray passes through the point: distance from X to the line
    v = X - o
    dist = np.linalg.norm(v - np.sum(v * d, -1, keepdims=True) * d, axis=-1)
    assert dist.max() < 1e-8


def test_undistort_matches_opencv_iterative():
    rng = np.random.default_rng(5)
    cam = random_camera(rng, 5)
    px = project(cam, points_in_front(rng, cam, 50))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    ref = cv2.undistortPoints(px[:, None], cam.K, cam.dist, None, None, cam.K, crit)[:, 0]
    assert np.abs(undistort_pixels(cam, px) - ref).max() < 1e-4


def test_center_and_projection_matrix():
    cams, pts = ring_rig(with_dist=False)
    for cam in cams:
        assert np.allclose(cam.R @ cam.center + cam.t, 0)
        h = np.column_stack([pts, np.ones(len(pts))]) @ cam.P.T
        assert np.allclose(h[:, :2] / h[:, 2:], project(cam, pts))


def test_fundamental_matrix_epipolar_constraint():
    cams, pts = ring_rig()
    for a, b in [(0, 1), (0, 3), (2, 5)]:
        F = fundamental_matrix(cams[a], cams[b])
        xa = undistort_pixels(cams[a], project(cams[a], pts))
        xb = undistort_pixels(cams[b], project(cams[b], pts))
        ha = np.column_stack([xa, np.ones(len(xa))])
        hb = np.column_stack([xb, np.ones(len(xb))])
        assert np.abs(np.sum(hb @ F * ha, axis=1)).max() < 1e-9
        rig = Rig(cams)
        assert rig.epipolar_distance(a, b, xa, xb).max() < 1e-6
        # a point moved 10 px off its epipolar line is ~5 px away symmetrically (mean)
        line = F @ ha[0]
        n = line[:2] / np.linalg.norm(line[:2])
        dist = rig.epipolar_distance(a, b, xa[0], xb[0] + 10 * n)
        assert 3 < dist < 15


def test_triangulate_exact_without_noise():
    cams, pts = ring_rig(12)
    uv = Rig(cams).project(pts)
    p2d = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=-1)
    out = Rig(cams).triangulate(p2d)[0]
    assert out.shape == (23, 4)
    assert np.abs(out[:, :3] - pts).max() < 1e-9
    assert np.all(out[:, 3] > 0.99)


@pytest.mark.parametrize("offset", [1e3, 1e5])
def test_triangulate_far_from_world_origin(offset):
    """A geo-referenced world (rig 100 km from the origin) keeps sub-micrometre accuracy."""
    cams, pts = ring_rig(6)
    o = np.array([offset, -offset, offset / 2])
    moved = [Camera(c.name, c.K, c.dist, c.R, c.t - c.R @ o, c.width, c.height) for c in cams]
    p2d = np.concatenate([Rig(moved).project(pts + o), np.ones((6, 23, 1))], axis=-1)
    assert np.abs(Rig(moved).triangulate(p2d)[0][:, :3] - (pts + o)).max() < 1e-6
    assert np.abs(Rig(moved).triangulate(p2d, "ransac")[0][:, :3] - (pts + o)).max() < 1e-6


def test_triangulate_confidence_and_missing_views():
    cams, pts = ring_rig(4)
    uv = Rig(cams).project(pts)
    conf = np.ones(uv.shape[:2])
    conf[1:, 0] = 0  # point 0 seen by one view only
    conf[2:, 1] = 0  # point 1 by exactly two views
    conf[0, 2] = 0.0
    uv[0, 2] += 500  # a wrong observation with zero confidence is ignored
    uv[3, 3] = np.nan  # NaN pixels count as missing
    p2d = np.concatenate([uv, conf[..., None]], axis=-1)
    out = Rig(cams).triangulate(p2d)[0]
    assert out[0, 3] == 0 and np.isnan(out[0, :3]).all()
    assert out[1, 3] > 0.9 and np.allclose(out[1, :3], pts[1], atol=1e-8)
    assert np.allclose(out[2:, :3], pts[2:], atol=1e-8)
    assert np.all((out[:, 3] >= 0) & (out[:, 3] <= 1))
    # quality follows the confidences
    p2d[..., 2] = 0.5
    assert np.allclose(Rig(cams).triangulate(p2d)[0][4:, 3], 0.5, atol=1e-3)


def test_triangulate_weights_matter():
    cams, pts = ring_rig(6)
    uv = Rig(cams).project(pts)
    uv[0] += 30.0  # one biased view
    conf = np.ones(uv.shape[:2])
    hi = Rig(cams).triangulate(np.concatenate([uv, conf[..., None]], -1))[0]
    conf[0] = 0.05
    lo = Rig(cams).triangulate(np.concatenate([uv, conf[..., None]], -1))[0]
    e_hi = np.linalg.norm(hi[:, :3] - pts, axis=1).mean()
    e_lo = np.linalg.norm(lo[:, :3] - pts, axis=1).mean()
    assert e_lo < 0.2 * e_hi


def test_ransac_rejects_corrupted_view():
    cams, pts = ring_rig(6)
    rng = np.random.default_rng(1)
    uv = Rig(cams).project(pts) + rng.normal(scale=0.5, size=(6, 23, 2))
    uv[2] += rng.uniform(80, 200, (23, 2))  # one view totally wrong
    uv[4, :5] = rng.uniform(0, 1000, (5, 2))  # and some wrong points in another
    p2d = np.concatenate([uv, np.ones((6, 23, 1))], axis=-1)
    plain = Rig(cams).triangulate(p2d)[0]
    robust, inliers = Rig(cams).triangulate(p2d, "ransac", threshold_px=10)
    assert inliers.shape == (6, 23)
    assert not inliers[2].any()
    assert not inliers[4, :5].any() and inliers[4, 5:].all()
    assert inliers[[0, 1, 3, 5]].all()
    err_r = np.linalg.norm(robust[:, :3] - pts, axis=1)
    err_p = np.linalg.norm(plain[:, :3] - pts, axis=1)
    assert err_r.max() < 0.01 < err_p.mean()
    rep = Rig(cams).reprojection_errors(robust, p2d)
    assert np.median(rep[inliers]) < 1.5
    assert robust[:, 3].min() > 0.9


def test_ransac_clean_data_keeps_every_view():
    cams, pts = ring_rig(5)
    rng = np.random.default_rng(3)
    uv = Rig(cams).project(pts) + rng.normal(scale=0.5, size=(5, 23, 2))
    p2d = np.concatenate([uv, np.ones((5, 23, 1))], axis=-1)
    p2d[0, :3, 2] = 0  # a few unseen points
    robust, inliers = Rig(cams).triangulate(p2d, "ransac")
    plain = Rig(cams).triangulate(p2d)[0]
    assert np.array_equal(inliers, p2d[..., 2] > 0)
    assert np.allclose(robust, plain)


def test_ransac_too_few_views():
    cams, pts = ring_rig(3)
    p2d = np.concatenate([Rig(cams).project(pts), np.ones((3, 23, 1))], axis=-1)
    p2d[1:, :4, 2] = 0
    out, inl = Rig(cams).triangulate(p2d, "ransac")
    assert (out[:4, 3] == 0).all() and not inl[:, :4].any()
    assert np.allclose(out[4:, :3], pts[4:], atol=1e-8)


def test_bad_cameras_raise_calibration_error_naming_camera():
    K = np.diag([1000.0, 1000, 1])
    good = dict(K=K, dist=np.zeros(5), R=np.eye(3), t=np.zeros(3), width=10, height=10)
    Camera("ok", **good)
    bad = [
        dict(K=np.eye(2)),
        dict(dist=np.zeros(3)),
        dict(R=np.eye(3) * 1.1),
        dict(R=np.diag([1.0, 1, -1])),
        dict(t=[0, np.nan, 0]),
        dict(K=np.diag([1000.0, np.inf, 1])),
        dict(width=0),
        dict(model="orthographic"),
    ]
    for change in bad:
        with pytest.raises(CalibrationError, match="camera 'camX'") as err:
            Camera("camX", **{**good, **change})
        assert isinstance(err.value, CloseCapError) and "\n" not in str(err.value)


def test_camera_is_frozen_and_snaps_rotation():
    rng = np.random.default_rng(2)
    R = rot(rng) + 1e-6
    cam = Camera("a", np.eye(3), [], R, np.zeros(3), 4, 4)
    assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-14)
    with pytest.raises(ValueError):
        cam.K[0, 0] = 3
    with pytest.raises(AttributeError):
        cam.name = "b"


def mixed_rig(rng):
    """Distorted pinhole (5 and 8 coefficients, skew), undistorted and fisheye cameras."""
    cams = [
        random_camera(rng, 5, name="a"),
        random_camera(rng, 0, name="b"),
        random_camera(rng, model="fisheye", name="c"),
        random_camera(rng, 8, name="d"),
    ]
    K = cams[1].K.copy()
    K[0, 1] = 2.5  # skew
    cams[1] = Camera("b", K, [], cams[1].R, cams[1].t, 1000, 800)
    return cams


def test_rig_project_batches_and_ideal_pinhole():
    rng = np.random.default_rng(21)
    cams = mixed_rig(rng)
    rig = Rig(cams)
    X = points_in_front(rng, cams[0], 30).reshape(2, 15, 3)
    ours = rig.project(X)
    assert ours.shape == (2, 4, 15, 2)
    ideal = rig.project(X, distorted=False)
    for v, cam in enumerate(cams):
        assert np.allclose(ours[:, v], project(cam, X), equal_nan=True, rtol=0, atol=1e-9)
        h = X @ cam.P[:, :3].T + cam.P[:, 3]
        ok = h[..., 2] > 0
        ref = h[..., :2] / h[..., 2:]
        assert np.allclose(ideal[:, v][ok], ref[ok], rtol=0, atol=1e-9)
        assert np.isnan(ideal[:, v][~ok]).all()
    # the pinhole constants the fit's Jacobian uses: p = M X + m
    p = X[0] @ rig.M[0].T + rig.m[0]
    assert np.allclose(p[:, :2] / p[:, 2:], ideal[0, 0], rtol=0, atol=1e-9)


def test_rig_normalize_and_undistort_by_rows():
    rng = np.random.default_rng(22)
    cams = mixed_rig(rng)
    rig = Rig(cams)
    X = points_in_front(rng, cams[0], 20)
    px = rig.project(X)
    px = np.where(np.isfinite(px), px, 400.0)
    nxy = rig.normalize(px)
    for v, cam in enumerate(cams):
        assert np.allclose(rig.to_pixels(nxy)[v], undistort_pixels(cam, px[v]), atol=1e-7)
    # rows tagged with their view: the same numbers in any order
    views = np.array([3, 0, 2, 2, 1, 0])
    rows = px[views, :5]
    assert np.allclose(rig.normalize(rows, views), nxy[views, :5], rtol=0, atol=1e-12)
    und = rig.undistort(rows, views)
    assert np.allclose(und, rig.undistort(px)[views, :5], rtol=0, atol=1e-9)
    assert np.allclose(rig.normalize(und, views, distorted=False), nxy[views, :5], atol=1e-12)
    with pytest.raises(ValueError):
        rig.normalize(rows, views[:3])


def test_rig_epipolar_distance_matches_a_direct_formula():
    cams, pts = ring_rig(6)
    rig = Rig(cams)
    rng = np.random.default_rng(4)
    a, b = 1, 4
    xa = rng.uniform(0, 1900, (10, 2))
    xb = rng.uniform(0, 1000, (10, 2))
    # Hartley & Zisserman (9.1): F = [e_b]_x P_b P_a^+ with e_b = P_b C_a
    Pa, Pb = cams[a].P, cams[b].P
    e = Pb @ np.append(cams[a].center, 1.0)
    ex = np.array([[0, -e[2], e[1]], [e[2], 0, -e[0]], [-e[1], e[0], 0]])
    F = ex @ Pb @ np.linalg.pinv(Pa)
    ha, hb = np.c_[xa, np.ones(10)], np.c_[xb, np.ones(10)]
    la, lb = ha @ F.T, hb @ F
    d_b = np.abs((hb * la).sum(1)) / np.hypot(la[:, 0], la[:, 1])
    d_a = np.abs((ha * lb).sum(1)) / np.hypot(lb[:, 0], lb[:, 1])
    assert np.allclose(rig.epipolar_distance(a, b, xa, xb), 0.5 * (d_a + d_b), rtol=1e-9)
    norm = rig.epipolar_distance(a, b, xa, xb, normalized=True)
    ref = 0.5 * (d_a / rig.focal[a] + d_b / rig.focal[b])
    assert np.allclose(norm, ref, rtol=1e-9)
    assert np.allclose(rig.fundamental(a, b), rig.F[a, b])
    assert np.allclose(abs(np.sum(F * rig.F[a, b])), np.linalg.norm(F))  # same up to scale


def test_rig_dlt_matches_opencv_triangulate_points():
    cams, pts = ring_rig(2, with_dist=False)
    rig = Rig(cams)
    rng = np.random.default_rng(5)
    uv = rig.project(pts) + rng.normal(scale=0.5, size=(2, 23, 2))
    X, inl = rig.triangulate(np.concatenate([uv, np.ones((2, 23, 1))], -1))
    h = cv2.triangulatePoints(cams[0].P, cams[1].P, uv[0].T, uv[1].T)
    ref = (h[:3] / h[3]).T
    assert inl.all()
    # two views: the linear least-squares point and OpenCV's homogeneous DLT agree to
    # far below the noise (0.5 px ~ 2 mm here)
    assert np.abs(X[:, :3] - ref).max() < 2e-4
    assert np.abs(X[:, :3] - pts).max() < 0.02


def test_rig_trimmed_drops_the_outlier_view_like_ransac():
    cams, pts = ring_rig(6)
    rig = Rig(cams)
    rng = np.random.default_rng(6)
    uv = rig.project(pts) + rng.normal(scale=0.5, size=(6, 23, 2))
    uv[3, :10] += 150.0  # one view wrong for ten points
    p2d = np.concatenate([uv, np.ones((6, 23, 1))], -1)
    p2d[0, 20:, 2] = 0  # three points seen by five views
    p2d[1:, 22, 2] = 0  # and one by a single view
    ransac, inl_r = rig.triangulate(p2d, "ransac")
    trimmed, inl_t = rig.triangulate(p2d, "trimmed")
    assert np.array_equal(inl_t, inl_r)
    assert not inl_t[3, :10].any() and inl_t[3, 10:22].all()
    ok = np.arange(23) < 22
    assert np.abs(trimmed[ok, :3] - ransac[ok, :3]).max() < 1e-6
    assert np.abs(trimmed[ok, 3] - ransac[ok, 3]).max() < 1e-6
    assert np.isnan(trimmed[22, :3]).all() and trimmed[22, 3] == 0 and not inl_t[:, 22].any()
    # the same from normalized coordinates in the points-first layout
    conf = p2d[..., 2]
    X, inl = rig.triangulate_normalized(
        rig.normalize(uv).transpose(1, 0, 2), conf.T, "trimmed", layout="points"
    )
    assert np.allclose(X, trimmed, equal_nan=True) and np.array_equal(inl, inl_t.T)
    with pytest.raises(ValueError, match="method"):
        rig.triangulate(p2d, "svd")


def test_rig_is_frozen_and_keeps_no_state_elsewhere():
    import dataclasses

    import closecap.cameras.rig as rig_module
    import closecap.cameras.triangulation as tri_module

    cams, pts = ring_rig(4)
    rig = Rig(cams)
    assert len(rig) == 4 and rig.names == tuple(c.name for c in cams)
    assert Rig.from_cameras(rig) is rig and Rig.from_cameras(cams) == rig
    with pytest.raises(dataclasses.FrozenInstanceError):
        rig.focal = rig.focal * 2
    for name in ("K", "Rt", "focal", "M", "m", "F", "basis", "P_cat", "trimmed_basis"):
        with pytest.raises(ValueError):
            getattr(rig, name).flat[0] = 1.0
    # no module-level caches (the old ones were keyed by id())
    for mod in (rig_module, tri_module):
        assert not [k for k, v in vars(mod).items() if isinstance(v, dict) and k[:2] != "__"]
    # a rig of other cameras gives their numbers, however the objects were allocated
    moved = [Camera(c.name, c.K, c.dist, c.R, c.t + 0.1, c.width, c.height) for c in cams]
    assert not np.allclose(Rig(moved).project(pts), rig.project(pts))
    with pytest.raises(ValueError):
        Rig([])


def test_rig_reproduces_the_pre_rig_functions():
    """The numbers of project_rig, undistort_rig, triangulate, triangulate_robust and the
    tracker's trimmed_points before the Rig replaced them (tests/data/cameras, written by
    make_rig_reference.py at commit c8699a9), on a rig with distortion, skew and fisheye."""
    ref = np.load(Path(__file__).parent / "data" / "cameras" / "rig_reference.npz")
    cams = [
        Camera(f"c{i}", ref["K"][i], ref["dist"][i, : ref["ndist"][i]], ref["R"][i], ref["t"][i],
               *ref["size"][i], "fisheye" if ref["fisheye"][i] else "pinhole")
        for i in range(len(ref["K"]))
    ]  # fmt: skip
    rig = Rig(cams)
    p2d = ref["p2d"]
    assert np.allclose(rig.project(ref["X"]), ref["project"], rtol=0, atol=1e-9)
    assert np.allclose(rig.undistort(p2d[..., :2]), ref["undistort"], rtol=0, atol=1e-9)
    X, inl = rig.triangulate(p2d)
    assert np.allclose(X, ref["dlt"], rtol=0, atol=1e-12, equal_nan=True)
    X, inl = rig.triangulate(p2d, "ransac", threshold_px=15.0)
    assert np.allclose(X, ref["ransac"], rtol=0, atol=1e-12, equal_nan=True)
    assert np.array_equal(inl, ref["ransac_inliers"]) and (~inl[2]).sum() > 40
    X, inl = rig.triangulate(p2d, "trimmed", threshold_px=25.0)
    done = ref["trimmed"][:, 3] > 0  # the old kernel wrote 0 where not triangulated
    assert np.allclose(X[done], ref["trimmed"][done], rtol=0, atol=1e-12)
    assert np.isnan(X[~done, :3]).all() and (X[~done, 3] == 0).all()
    assert np.array_equal(inl[:, done], ref["trimmed_inliers"][:, done])


def test_rig_iterates_its_cameras():
    cams, _ = ring_rig(3)
    rig = Rig(cams)
    assert list(rig) == cams and Rig.from_cameras(list(rig)) == rig
