"""Virtual rigs, z-buffer occlusion and the 2D noise model."""

import numpy as np
import pytest
from test_eval_penetration import uv_sphere

from closecap.cameras import project
from closecap.eval import noise as N
from closecap.eval import occlusion as O
from closecap.eval import rigs


def test_ring_rig_looks_at_target_and_sees_it_centred():
    cams = rigs.ring_rig(12, radius=4.0, height=2.0, target=(0.5, -0.2, 1.0))
    assert len(cams) == 12 and cams[0].width == 1296 and cams[0].height == 972
    for c in cams:
        uv = project(c, np.array([0.5, -0.2, 1.0]))
        np.testing.assert_allclose(uv, [(1296 - 1) / 2, (972 - 1) / 2], atol=1e-6)
        # a point above the target appears above the image centre (y down)
        assert project(c, np.array([0.5, -0.2, 1.5]))[1] < 971 / 2
        d = np.linalg.norm(c.center[:2] - [0.5, -0.2])
        assert d == pytest.approx(4.0)
    # a 1.8 m person at the centre fills a realistic part of the image
    top = project(cams[0], np.array([0.5, -0.2, 1.8]))[1]
    bottom = project(cams[0], np.array([0.5, -0.2, 0.0]))[1]
    assert 300 < bottom - top < 900


def test_ring_rig_left_right_is_not_mirrored():
    cam = rigs.ring_rig(1, radius=4.0, target=(0, 0, 1))[0]  # at +x looking at -x
    # from +x looking towards the origin (z up), world +y is on the image's right
    assert project(cam, np.array([0, 0.5, 1.0]))[0] > project(cam, np.array([0, -0.5, 1.0]))[0]


def test_select_views_and_sparse_rig():
    cams = rigs.ring_rig(12)
    assert [c.name for c in rigs.select_views(cams, 4, "first")] == [
        "cam01",
        "cam02",
        "cam03",
        "cam04",
    ]
    assert [c.name for c in rigs.select_views(cams, 4)] == ["cam01", "cam04", "cam07", "cam10"]
    with pytest.raises(ValueError):
        rigs.select_views(cams, 13)
    sp = rigs.sparse_rig(3, seed=1)
    assert len(sp) == 3
    for c in sp:
        assert np.all(np.abs(project(c, np.array([0, 0, 1.0])) - [959.5, 539.5]) < 1e-6)


def _square(z):
    v = np.array([[0, 0, z], [10, 0, z], [10, 10, z], [0, 10, z]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return v, f


def test_rasterize_depth_coverage_and_interpolation():
    # a 10 x 10 px square (pixel centres 0..10 inclusive covered on the border)
    v, f = _square(2.0)
    depth = O.rasterize_depth(v[:, :2], v[:, 2], f, (20, 20))
    covered = np.isfinite(depth)
    assert covered.sum() == 121
    assert covered[0:11, 0:11].all() and not covered[11:, :].any()
    np.testing.assert_allclose(depth[covered], 2.0)
    # a tilted plane: depth linear in x
    v[:, 2] = 1.0 + 0.1 * v[:, 0]
    depth = O.rasterize_depth(v[:, :2], v[:, 2], f, (20, 20))
    np.testing.assert_allclose(depth[5, :11], 1.0 + 0.1 * np.arange(11), atol=1e-12)
    # triangles behind the camera are dropped
    v[:, 2] = -1
    assert np.isinf(O.rasterize_depth(v[:, :2], v[:, 2], f, (20, 20))).all()


def test_keypoint_visibility_two_spheres():
    cam = rigs.ring_rig(1, radius=4.0, height=1.0, target=(0, 0, 1.0))[0]  # at +x, level
    front, f = uv_sphere(0.3, (1.0, 0, 1.0))  # nearer the camera
    back, _ = uv_sphere(0.3, (-1.0, 0, 1.0))
    buffers = O.depth_buffers(cam, [front, back], f, scale=0.25)
    assert buffers.shape == (2, 243, 324)
    kps = np.array(
        [
            [[1.3, 0, 1.0], [1.0, 0, 1.0], [1.0, 0, 5.0]],  # front surface, centre, off-image
            [[-1.0, 0, 1.0], [-1.0, 0, 1.7], [-1.3, 0, 1.0]],  # hidden centre, above, hidden back
        ]
    )
    code = O.keypoint_visibility(cam, kps, buffers, scale=0.25)
    assert code[0].tolist() == [O.VISIBLE, O.SELF_OCCLUDED, O.OUTSIDE]
    assert code[1].tolist() == [O.OCCLUDED, O.VISIBLE, O.OCCLUDED]


def _person_xy():
    rng = np.random.default_rng(3)
    xy = np.stack([rng.uniform(400, 500, 23), rng.uniform(200, 700, 23)], -1)
    return xy


def test_noise_clean_is_exact_and_ordered():
    xy = np.stack([_person_xy(), _person_xy() + 300])
    vis = np.zeros((2, 23), int)
    vis[1, 3] = O.OUTSIDE
    people, ids = N.view_detections(
        xy, vis, 1296, 972, N.NoiseConfig.clean(), np.random.default_rng(0)
    )
    assert ids.tolist() == [0, 1]
    np.testing.assert_allclose(people[0].keypoints[:, :2], xy[0])
    assert people[1].keypoints[3, 2] == 0 and people[1].keypoints[4, 2] == 1


def test_noise_is_deterministic_scaled_and_lists_identities():
    xy = np.stack([_person_xy(), _person_xy() + 300])
    vis = np.zeros((2, 23), int)
    cfg = N.NoiseConfig(false_positive_rate=0.0, miss_rate=0.0, swap_rate=0.0, outlier_rate=0)
    a = N.view_detections(xy, vis, 1296, 972, cfg, np.random.default_rng(7))
    b = N.view_detections(xy, vis, 1296, 972, cfg, np.random.default_rng(7))
    assert [p.keypoints.tolist() for p in a[0]] == [p.keypoints.tolist() for p in b[0]]
    # errors scale with person size: a person twice as tall has twice the noise
    errs = {}
    for scale in (1.0, 2.0):
        e = []
        for s in range(200):
            kp = N.noisy_person(xy[0] * scale, vis[0], cfg, np.random.default_rng(s))
            e.append(np.linalg.norm(kp[:, :2] - xy[0] * scale, axis=1).mean())
        errs[scale] = np.mean(e)
    assert errs[2.0] / errs[1.0] == pytest.approx(2.0, rel=0.1)
    # listed ids follow the shuffled order
    for people, ids in [a]:
        for p, i in zip(people, ids, strict=True):
            assert np.linalg.norm(p.keypoints[:, :2] - xy[i], axis=1).mean() < 30


def test_noise_occlusion_swaps_and_false_positives():
    xy = _person_xy()[None]
    vis = np.full((1, 23), O.OCCLUDED)
    cfg = N.NoiseConfig(occluded_drop=1.0, miss_rate=0.0)
    kp = N.noisy_person(xy[0], vis[0], cfg, np.random.default_rng(0))
    assert (kp[:, 2] == 0).all()
    cfg = N.NoiseConfig(swap_rate=1.0, sigma=0.0, outlier_rate=0.0, miss_rate=0.0)
    kp = N.noisy_person(xy[0], np.zeros(23, int), cfg, np.random.default_rng(0))
    np.testing.assert_allclose(kp[5, :2], xy[0][6])  # left shoulder slot holds the right one
    cfg = N.NoiseConfig(false_positive_rate=3.0, miss_rate=0.0)
    people, ids = N.view_detections(
        np.stack([_person_xy()]), np.zeros((1, 23), int), 1296, 972, cfg, np.random.default_rng(1)
    )
    assert (ids == -1).sum() >= 1 and (ids == 0).sum() == 1
    fp = [p for p, i in zip(people, ids, strict=True) if i == -1][0]
    assert fp.score < 0.5
    with pytest.raises(ValueError):
        N.NoiseConfig.preset("nope")


def test_segment_distance_known_cases():
    d, s = O.segment_distance(
        np.array([0.0, 0, 0]), np.array([10.0, 0, 0]), np.array([5.0, -1, 2]), np.array([5.0, 1, 2])
    )
    assert d == pytest.approx(2.0) and s == pytest.approx(0.5)
    d, s = O.segment_distance(
        np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([3.0, 0, 0]), np.array([4.0, 0, 0])
    )  # collinear, apart
    assert d == pytest.approx(2.0) and s == pytest.approx(1.0)


def test_capsule_visibility_person_behind_person():
    cam = rigs.ring_rig(1, radius=4.0, height=1.0, target=(0, 0, 1.0))[0]  # at +x
    from closecap.eval.toybody import toy_body_model

    m = toy_body_model()
    p, b, r, t = m.zero_params(2)
    t[0] = [1.0, 0, 0]  # nearer the camera
    t[1] = [-1.0, 0, 0]
    r[1] = [0, 0, np.pi / 2]  # the back person's arms span the image (world y)
    kp = m.forward(p, b, r, t, vertices=False).keypoints
    code = O.capsule_visibility(cam, kp)
    assert (code[0] != O.OCCLUDED).all()  # the front person is never occluded
    # the back person's pelvis-level joints are hidden by the front torso
    assert code[1, 11] == O.OCCLUDED and code[1, 12] == O.OCCLUDED
    # its wrists stick out sideways (0.7 m from its axis): visible
    assert code[1, 9] == O.VISIBLE and code[1, 10] == O.VISIBLE
    kp[1, 3] = np.nan
    assert O.capsule_visibility(cam, kp)[1, 3] == O.OUTSIDE


def test_rasterize_attributes_nearest_surface_wins():
    v, f = _square(2.0)
    v2, _ = _square(1.0)
    v2[:, :2] += 5  # a nearer square overlapping the lower right quarter
    px = np.concatenate([v[:, :2], v2[:, :2]])
    z = np.concatenate([v[:, 2], v2[:, 2]])
    faces = np.concatenate([f, f + 4])
    attrs = np.concatenate([np.zeros((4, 1)), np.ones((4, 1))])
    depth, att = O.rasterize_attributes(px, z, faces, (20, 20), attrs)
    np.testing.assert_allclose(depth, O.rasterize_depth(px, z, faces, (20, 20)))
    assert att[2, 2, 0] == 0 and att[8, 8, 0] == 1 and att[14, 14, 0] == 1
    assert np.isnan(att[19, 0, 0])


def test_synthetic_images_show_the_front_person():
    from closecap.eval.images import background, person_texture, render_view
    from closecap.eval.toybody import toy_body_model

    m = toy_body_model()
    cam = rigs.ring_rig(1, radius=4.0, height=1.0, target=(0, 0, 1.0))[0]
    p, b, r, t = m.zero_params(2)
    t[0] = [1.0, 0, 0]
    t[1] = [-1.0, 0.05, 0]
    verts = list(m.forward(p, b, r, t).vertices)
    cols = [person_texture(m.rest_mesh(), k) for k in range(2)]
    bg = background(cam, 0)
    img = render_view(cam, verts, m.faces, cols, bg, scale=0.5)
    assert img.shape == (972, 1296, 3) and img.dtype == np.uint8
    u, v = project(cam, np.array([1.0, 0, 1.2])).round().astype(int)  # front torso
    assert np.argmax(img[v, u]) == 2  # person 0 is red (BGR)
    assert np.abs(img[5, 5].astype(int) - bg[5, 5]).max() <= 1
    np.testing.assert_array_equal(img, render_view(cam, verts, m.faces, cols, bg, scale=0.5))
