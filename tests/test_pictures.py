"""closecap.pipeline.pictures: the overlays drawn once per frame for all views, over the part of
each image the people cover, are the pictures of the whole-image path (render every view in
full, remap, blend the whole image), frame for frame; missing images keep the video's timing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from closecap.cameras import Camera, look_at
from closecap.eval.toybody import toy_body_model
from closecap.pipeline import pictures
from closecap.pipeline.sequence import PersonSequence

pytest.importorskip("moderngl", reason="mesh overlays need the render extra")
render = pytest.importorskip("closecap.viz.render")

T = 6


@pytest.fixture(scope="module")
def renderer():
    try:
        return render.MeshRenderer()
    except Exception as err:  # noqa: BLE001
        pytest.skip(f"no EGL context here: {err}")


def _cameras() -> list[Camera]:
    """Two views of the people from 3 m, one with strong lens distortion."""
    cams = []
    for k, (dist, angle) in enumerate(((np.zeros(5), 0.0), ([-0.25, 0.08, 0.001, 0, 0], 0.6))):
        eye = np.array([3 * np.sin(angle), -3 * np.cos(angle), 0.2])
        R, t = look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))
        K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
        cams.append(Camera(f"v{k}", K, np.asarray(dist, float), R, t, 320, 240))
    return cams


def _people(model) -> list[PersonSequence]:
    out = []
    J = model.num_joints
    for i, x in enumerate((-0.35, 0.4)):
        present = np.ones(T, bool)
        if i == 1:
            present[1] = False  # person 1 leaves for a frame: the meshes' layout changes
        Th = np.tile([x, 0.0, 0.0], (T, 1)) + np.linspace(0, 0.3, T)[:, None] * [0, 1, 0]
        out.append(
            PersonSequence(
                id=i,
                frames=np.arange(T),
                poses=np.random.default_rng(i).normal(0, 0.15, (T, J * 3)),
                Rh=np.tile([np.pi / 2, 0, 0], (T, 1)),
                Th=Th,
                present=present,
                betas=np.zeros(model.num_betas),
                shapes=np.zeros((T, model.num_betas)),
                reprojection_px=np.full(T, 2.0),
                confidence=np.ones(T),
            )
        )
    return out


def _images(root, cams, missing=None) -> list:
    rng = np.random.default_rng(0)
    paths = []
    for cam in cams:
        d = root / "images" / cam.name
        d.mkdir(parents=True)
        for f in range(T):
            img = rng.integers(0, 255, (cam.height, cam.width, 3), dtype=np.uint8)
            cv2.imwrite(str(d / f"{f:04d}.png"), img)
            if missing == (cam.name, f):
                (d / f"{f:04d}.png").write_bytes(b"not a png")  # undecodable
        paths.append(d)
    return paths


def _expected(renderer, cams, paths, model, people, scale):
    """Every overlay frame through the whole-image path."""
    out = {}
    for t in range(T):
        meshes = pictures.frame_meshes(model, people, t)
        for cam, d in zip(cams, paths, strict=True):
            img = cv2.imread(str(d / f"{t:04d}.png"))
            small = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            small = render.composite(small, renderer.render(cam, meshes, scale=scale))
            pictures._label(small, f"{cam.name}  frame {t}")
            out[(cam.name, t)] = small
    return out


def _written(monkeypatch):
    frames: dict[str, list[np.ndarray]] = {}

    class Writer:
        def __init__(self, path, fps, **options):
            self.name = path.stem
            self.options = options
            frames[self.name] = []

        def write(self, frame):
            frames[self.name].append(frame.copy())

        def close(self):
            return "ok"

        def abort(self):
            pass

    monkeypatch.setattr(pictures, "VideoWriter", Writer)
    return frames


@pytest.mark.parametrize("scale", [0.5, 1.0])
def test_overlays_are_the_whole_image_pictures(tmp_path, monkeypatch, renderer, scale):
    model = toy_body_model()
    cams, people = _cameras(), _people(model)
    paths = _images(tmp_path, cams)
    frames = _written(monkeypatch)
    thumbs, videos = pictures.write_overlays(
        tmp_path / "out", cams, paths, model, people, range(T), "all", scale, 2, renderer, False
    )
    assert [v for v, _ in videos] == ["v0", "v1"] and len(thumbs) == 4
    expected = _expected(renderer, cams, paths, model, people, scale)
    for cam in cams:
        assert len(frames[cam.name]) == T
        for t, got in enumerate(frames[cam.name]):
            np.testing.assert_array_equal(got, expected[(cam.name, t)], err_msg=f"{cam.name} {t}")
    # the people are drawn: pixels away from the label differ from the plain image
    plain = cv2.resize(
        cv2.imread(str(paths[1] / "0003.png")),
        None,
        fx=scale,
        fy=scale,
        interpolation=cv2.INTER_AREA,
    )
    below_label = slice(45, None)
    assert (frames["v1"][3][below_label] != plain[below_label]).any(-1).mean() > 0.005


def test_a_missing_image_repeats_the_last_frame(tmp_path, monkeypatch, renderer):
    model = toy_body_model()
    cams, people = _cameras(), _people(model)
    paths = _images(tmp_path, cams, missing=("v1", T - 1))  # v1's last image is damaged
    frames = _written(monkeypatch)
    pictures.write_overlays(
        tmp_path / "out", cams, paths, model, people, range(T), "all", 0.5, 0, renderer, False
    )
    assert len(frames["v0"]) == len(frames["v1"]) == T
    np.testing.assert_array_equal(frames["v1"][-1], frames["v1"][-2])


def test_renders_are_the_whole_image_pictures(tmp_path, renderer):
    model = toy_body_model()
    people = _people(model)
    got = pictures.write_renders(tmp_path, model, people, np.array([0, 0, 1.0]), renderer)
    assert len(got) == 3
    img = cv2.imread(str(tmp_path / got[0][1]))
    assert img.shape == (960, 1280, 3)
    assert (img != 40).any(-1).mean() > 0.02  # people drawn on the grey background


@pytest.mark.parametrize("size", [(240, 320), (241, 323), (1920, 1088)])
def test_shrink_is_inter_area(size):
    # the halving takes INTER_LINEAR_EXACT's path: the same pixels as INTER_AREA's
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, size + (3,), dtype=np.uint8)
    for scale in (0.5, 0.25, 0.7):
        want = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(pictures.shrink(img, scale), want, err_msg=f"{scale}")
