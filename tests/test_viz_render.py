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
