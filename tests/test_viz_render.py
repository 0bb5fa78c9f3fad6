"""The OpenGL renderer draws meshes where the camera model projects them, with occlusion."""

import numpy as np
import pytest

from closecap.cameras import Camera, project

render = pytest.importorskip("closecap.viz.render")
pytest.importorskip("moderngl")


def _box(center, size):
    c = np.asarray(center, float)
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * size / 2 + c
    f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return v, f


def _camera(dist=None):
    K = np.array([[500.0, 0, 330], [0, 520, 235], [0, 0, 1]])
    return Camera(
        name="c",
        K=K,
        dist=np.zeros(5) if dist is None else np.asarray(dist),
        R=np.eye(3),
        t=np.zeros(3),
        width=640,
        height=480,
    )


@pytest.fixture(scope="module")
def renderer():
    try:
        return render.MeshRenderer()
    except Exception as err:  # noqa: BLE001
        pytest.skip(f"no EGL context here: {err}")


def test_silhouette_matches_projection(renderer):
    cam = _camera()
    v, f = _box([0.2, -0.1, 3.0], 0.5)
    rgba = renderer.render(cam, [render.MeshItem(v, f, (1, 0, 0))])
    mask = rgba[..., 3] > 0
    ys, xs = np.nonzero(mask)
    px = project(cam, v)
    # The box's silhouette is the hull of its projected corners: compare the bounds.
    assert abs(xs.min() - px[:, 0].min()) <= 1.5 and abs(xs.max() - px[:, 0].max()) <= 1.5
    assert abs(ys.min() - px[:, 1].min()) <= 1.5 and abs(ys.max() - px[:, 1].max()) <= 1.5


def test_nearer_mesh_occludes_farther(renderer):
    cam = _camera()
    near_v, near_f = _box([0, 0, 2.0], 0.3)
    far_v, far_f = _box([0, 0, 4.0], 1.5)
    # Drawn far-last: the depth test, not the drawing order, must decide.
    rgba = renderer.render(
        cam, [render.MeshItem(near_v, near_f, (1, 0, 0)), render.MeshItem(far_v, far_f, (0, 0, 1))]
    )
    cx, cy = project(cam, np.array([[0, 0, 2.0]]))[0].round().astype(int)
    r, g, b, a = rgba[cy, cx].astype(int)
    assert a == 255 and r > 40 and b == 0
    edge = project(cam, np.array([[0.5, 0, 3.25]]))[0].round().astype(int)
    assert rgba[edge[1], edge[0], 2] > 40 and rgba[edge[1], edge[0], 0] == 0


def test_distortion_moves_the_silhouette_like_project(renderer):
    cam = _camera(dist=[-0.3, 0.1, 0.0, 0.0, 0.0])
    v, f = _box([0.6, 0.4, 2.5], 0.2)
    rgba = renderer.render(cam, [render.MeshItem(v, f, (0, 1, 0))])
    ys, xs = np.nonzero(rgba[..., 3] > 0)
    px = project(cam, v)
    assert abs(xs.mean() - px[:, 0].mean()) < 4 and abs(ys.mean() - px[:, 1].mean()) < 4


def test_look_at_camera_sees_target():
    cam = render.look_at_camera(
        "v", np.array([3.0, 0, 1.5]), np.zeros(3), np.array([0, 0, 1.0]), 320, 240
    )
    assert np.allclose(project(cam, np.zeros((1, 3)))[0], [160, 120])
    above = project(cam, np.array([[0, 0, 0.5]]))[0]
    assert above[1] < 120  # world up is image up


def _scene_meshes():
    """Two boxes, one partly outside the image, one near the image corner."""
    a_v, a_f = _box([0.9, 0.1, 2.0], 0.6)  # crosses the right edge
    b_v, b_f = _box([-0.55, -0.4, 2.2], 0.25)  # top-left, where distortion is strongest
    return [render.MeshItem(a_v, a_f, (1, 0, 0)), render.MeshItem(b_v, b_f, (0, 0, 1))]


@pytest.mark.parametrize("dist", [None, [-0.3, 0.1, 0.001, -0.002, 0.0], [0.25, -0.05, 0, 0, 0]])
@pytest.mark.parametrize("scale", [1.0, 0.5, 0.37])
def test_layer_is_the_full_render_pixel_for_pixel(renderer, dist, scale):
    cam = _camera(dist)
    meshes = _scene_meshes()
    full = renderer.render(cam, meshes, scale=scale)
    renderer.load(meshes)
    layer = renderer.layer(cam, scale=scale)
    assert layer is not None
    h, w = full.shape[:2]
    np.testing.assert_array_equal(layer.paste(w, h), full)
    assert layer.rgba.shape[0] * layer.rgba.shape[1] < 0.8 * h * w  # only a part is drawn


def test_one_upload_serves_every_view(renderer):
    meshes = _scene_meshes()
    cams = [_camera(), _camera([-0.2, 0.05, 0, 0, 0])]
    cams.append(
        render.look_at_camera(
            "top", np.array([0, -3.0, 2.0]), np.array([0, 0, 2.0]), np.array([0, 0, 1.0]), 320, 240
        )
    )
    full = [renderer.render(c, meshes, scale=0.5) for c in cams]
    renderer.load(meshes)
    for c, f in zip(cams, full, strict=True):
        layer = renderer.layer(c, scale=0.5)
        assert layer is not None
        np.testing.assert_array_equal(layer.paste(f.shape[1], f.shape[0]), f)


def test_layer_of_nothing_in_view_and_of_a_mesh_at_the_camera(renderer):
    cam = _camera([-0.3, 0.1, 0, 0, 0])
    v, f = _box([0, 0, -3.0], 0.5)  # behind the camera
    renderer.load([render.MeshItem(v, f, (1, 0, 0))])
    assert (renderer.layer(cam) is None) or not renderer.layer(cam).rgba[..., 3].any()
    v, f = _box([8.0, 0, 2.0], 0.5)  # far to the side, out of the picture
    renderer.load([render.MeshItem(v, f, (1, 0, 0))])
    layer = renderer.layer(cam)
    assert layer is None or not layer.rgba[..., 3].any()
    renderer.load([])
    assert renderer.layer(cam) is None
    # a box around the camera: clipped by the near plane, drawn over the whole image
    v, f = _box([0, 0, 0.3], 1.0)
    meshes = [render.MeshItem(v, f, (0, 1, 0))]
    full = renderer.render(cam, meshes)
    renderer.load(meshes)
    layer = renderer.layer(cam)
    assert layer is not None
    np.testing.assert_array_equal(layer.paste(640, 480), full)


def test_composite_layer_matches_composite_of_the_full_layer(renderer):
    cam = _camera([-0.3, 0.1, 0, 0, 0])
    meshes = _scene_meshes()
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    full = renderer.render(cam, meshes, scale=0.5)
    renderer.load(meshes)
    layer = renderer.layer(cam, scale=0.5)
    assert layer is not None
    for opacity in (0.7, 1.0):
        got = image.copy()
        render.composite_layer(got, layer, opacity)
        np.testing.assert_array_equal(got, render.composite(image, full, opacity))


def test_composite_is_the_rounded_blend_and_keeps_uncovered_pixels():
    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    rgba = rng.integers(0, 256, (40, 50, 4), dtype=np.uint8)
    rgba[:10, ..., 3] = 0  # uncovered
    rgba[10:20, ..., 3] = 255  # covered
    for opacity in (0.7, 1.0):
        got = render.composite(image, rgba, opacity)
        w = opacity * rgba[..., 3:4] / 255.0
        exact = image * (1 - w) + rgba[..., 2::-1] * w
        assert np.abs(got - exact).max() <= 0.51  # rounded (float32 weights)
        np.testing.assert_array_equal(got[:10], image[:10])
        if opacity == 1.0:
            np.testing.assert_array_equal(got[10:20], rgba[10:20, :, 2::-1])


def test_closed_and_oriented():
    _, f = _box([0, 0, 0], 1.0)
    assert render.closed_and_oriented(f)
    assert render.closed_and_oriented(f[:, ::-1])  # inward-facing is still consistent
    assert not render.closed_and_oriented(f[2:])  # a face missing: open
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]  # one triangle against its neighbours
    assert not render.closed_and_oriented(flipped)


def test_winding_and_open_meshes_do_not_lose_faces(renderer):
    # Closed meshes are drawn one-sided (insides culled): a box wound inside-out must look
    # the same as the box; an open box must show its inside through the hole.
    cam = _camera()
    v, f = _box([0, 0, 2.0], 0.5)
    ref = renderer.render(cam, [render.MeshItem(v, f, (1, 0, 0))])
    inside_out = renderer.render(cam, [render.MeshItem(v, f[:, ::-1].copy(), (1, 0, 0))])
    np.testing.assert_array_equal(inside_out, ref)
    near = [i for i, tri in enumerate(f) if (v[tri, 2] < 2.0).all()]  # the side facing us
    assert len(near) == 2
    open_box = np.delete(f, near, axis=0)
    rgba = renderer.render(cam, [render.MeshItem(v, open_box, (1, 0, 0))])
    cx, cy = project(cam, np.array([[0, 0, 2.0]]))[0].round().astype(int)
    assert rgba[cy, cx, 3] == 255  # the far inside wall
    assert (rgba[..., 3] > 0).sum() == pytest.approx((ref[..., 3] > 0).sum(), rel=0.02)
