"""Quality measures without ground truth, and the foreground mask sources' bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from closecap.body import load_body_model
from closecap.detect.masks import (
    MaskSource,
    clean_mask,
    difference_mask,
    moving_camera,
    open_mask_source,
    take_background,
)
from closecap.errors import InputError
from closecap.eval.occlusion import depth_buffers
from closecap.eval.quality import body_height, motion_stats, silhouette_scores
from closecap.eval.rigs import make_camera


@pytest.fixture(scope="module")
def model():
    return load_body_model("default")


def _cam():
    return make_camera("a", [3.5, 0.0, 1.0], [0, 0, 0.9], size=(400, 500))


def _verts(model, dx=0.0):
    poses, betas, Rh, Th = model.zero_params()
    return model.forward(poses, betas, Rh, Th + [dx, 0.0, 0.0]).vertices[0]


def test_silhouette_scores_of_the_true_mask_are_perfect(model):
    cam = _cam()
    people = {0: _verts(model, -0.25), 1: _verts(model, 0.3)}
    faces = np.asarray(model.faces)
    fg = np.isfinite(depth_buffers(cam, list(people.values()), faces, 0.5).min(0))
    scores = silhouette_scores(cam, fg, people, faces)
    for p, r in scores.values():
        assert p == pytest.approx(1.0) and r == pytest.approx(1.0)
    # a body shifted sideways: part of it off the mask, part of the mask uncovered
    moved = {0: _verts(model, -0.1), 1: people[1]}
    p0, r0 = silhouette_scores(cam, fg, moved, faces)[0]
    assert p0 < 0.95 and r0 < 0.95
    # clutter far from every body counts for no one
    fg2 = fg.copy()
    fg2[:20, :20] = True
    assert silhouette_scores(cam, fg2, people, faces)[0][1] == pytest.approx(1.0)


def test_motion_stats_and_height(model):
    T = 10
    X = np.zeros((T, 17, 3))
    X[:, 0, 0] = np.arange(T) * 0.01  # 0.6 m/s at 60 fps
    X[6, 3] = [0.5, 0.0, 0.0]  # one jump in and out
    present = np.ones(T, bool)
    m = motion_stats(X, present, 60.0)
    assert m["jump_m"] == pytest.approx(0.5) and m["jump_frame"] in (6, 7)
    assert m["max"] == pytest.approx(30.0)
    assert m["p50"] == pytest.approx(0.0)
    present[6] = False  # the jump spans an absent frame: not a frame-to-frame step
    assert motion_stats(X, present, 60.0)["jump_m"] == pytest.approx(0.01)
    assert 1.4 < body_height(model, np.zeros(model.num_betas)) < 2.0


def test_difference_mask_and_cleaning():
    rng = np.random.default_rng(0)
    bg = rng.integers(60, 190, (120, 100, 3)).astype(np.uint8)
    img = bg.copy()
    img[30:90, 40:70] = 250  # a person
    img[5, 5] = 0  # a speck of noise
    m = difference_mask(img, bg)
    assert m[30:90, 40:70].all() and m.sum() == 60 * 30
    assert clean_mask(np.pad(np.ones((50, 50)), 10)).sum() == 2500


class _Reader:
    def __init__(self, frames):
        self.frames = frames

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        return [self.frames[i]]


def _take(n, shift=0.0):
    y, x = np.mgrid[0:400, 0:400]
    base = (128 + 100 * np.sign(np.sin(x / 4.0) * np.sin(y / 5.0))).astype(np.uint8)
    base = np.repeat(base[..., None], 3, axis=2)  # a textured wall
    out = []
    for i in range(n):
        M = np.float32([[1, 0, shift * i / n], [0, 1, 0]])
        f = cv2.warpAffine(base, M, (400, 400), borderMode=cv2.BORDER_REFLECT)
        f[100:200, 100 + i % 50 : 150 + i % 50] = 255
        out.append(f)
    return out


def test_take_background_refuses_short_takes_and_moving_cameras():
    short = take_background(_Reader(_take(20)), 0, "a", 0.5, min_frames=100)
    assert short.image is None and "too short" in short.reason and "20 frames" in short.reason
    ok = take_background(_Reader(_take(120)), 0, "a", 0.5, min_frames=100)
    assert ok.image is not None and ok.reason == ""
    moving = take_background(_Reader(_take(120, shift=40.0)), 0, "a", 0.5, min_frames=100)
    assert moving.image is None and "moves" in moving.reason
    assert moving_camera(np.stack([cv2.resize(f, (200, 200)) for f in _take(30)])) == ""


def test_user_masks_of_the_wrong_size_name_the_file(tmp_path):
    (tmp_path / "a").mkdir()
    cv2.imwrite(str(tmp_path / "a" / "000000.png"), np.zeros((50, 60), np.uint8))
    with pytest.raises(InputError) as err:
        open_mask_source(["a"], [(400, 500)], masks_dir=tmp_path)
    assert "000000.png" in str(err.value.path) and "400x500" in str(err.value)
    cv2.imwrite(str(tmp_path / "a" / "000000.png"), np.full((500, 400), 255, np.uint8))
    src = open_mask_source(["a"], [(400, 500)], masks_dir=tmp_path)
    assert isinstance(src, MaskSource) and src.usable
    fm = src.masks(0, None)
    assert fm.views[0].shape == (125, 100) and fm.views[0].all()
    assert src.masks(1, None).views[0] is None  # no file for that frame
    cv2.imwrite(str(tmp_path / "a" / "000001.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(InputError):
        src.masks(1, None)
