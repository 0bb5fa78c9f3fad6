"""closecap run from images (detect stage included) with a replaying stand-in detector.

The stand-in reads back the synthetic scene's detections: every image encodes its view and
frame in its first pixels, so the whole pipeline (frame reading, detect stage, resume, overlays)
runs as with a real detector, without model weights.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap import cli
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.io.openpose import read_openpose_frame

FRAMES = 12


def _needs_render() -> None:
    """Mesh overlays need the ``render`` extra (moderngl, imageio-ffmpeg): skip without it."""
    pytest.importorskip("moderngl", reason="mesh overlays need the render extra")
    pytest.importorskip("imageio_ffmpeg", reason="overlay videos need the render extra")


class ReplayDetector:
    name = "replay"

    def __init__(self, scene: Path, views: list[str]):
        self.scene, self.views = scene, views

    def detect(self, image):
        v, f = int(image[0, 0, 0]), int(image[0, 1, 0])
        folder = self.scene / "keypoints" / self.views[v]
        return list(read_openpose_frame(sorted(folder.glob("*.json"))[f]))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("imgscene")
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8, size=(320, 240)), 4)
    scene = synth.procedural_scene(model, cams, frames=FRAMES, seed=5)
    synth.write_scene(scene, synth.render_detections(scene, seed=5), root / "scene")
    for v, cam in enumerate(cams):
        d = root / "images" / cam.name
        d.mkdir(parents=True)
        for f in range(FRAMES):
            img = np.full((cam.height, cam.width, 3), 90, np.uint8)
            img[0, 0], img[0, 1] = v, f
            cv2.imwrite(str(d / f"{f:04d}.png"), img)
    write_toy_model(root / "toy.npz")
    return root, [c.name for c in cams]


@pytest.fixture
def replay(monkeypatch, setup):
    root, names = setup
    import closecap.detect as det

    monkeypatch.setattr(
        det, "create_detector", lambda *a, **k: ReplayDetector(root / "scene", names)
    )


def _args(root: Path, images: Path, out: Path, *extra):
    return [
        "run",
        "--no-progress",
        "--images",
        str(images),
        "--calib",
        str(root / "scene" / "calib"),
        "--out",
        str(out),
        "--model",
        str(root / "toy.npz"),
        *extra,
    ]


def _copy_images(root: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(root / "images", dst)
    return dst


def test_images_to_report_with_overlays(setup, replay, tmp_path, viewer_status):
    _needs_render()
    root, names = setup
    out = tmp_path / "out"
    assert cli.main(_args(root, root / "images", out, "--overlays", "thumbs")) == 0
    assert len(list((out / "keypoints2d" / names[0]).glob("*_keypoints.json"))) == FRAMES
    assert len(list((out / "smpl").glob("*.json"))) == FRAMES
    thumbs = list((out / "overlays").rglob("*.jpg"))
    assert thumbs, "overlays were not written"
    img = cv2.imread(str(thumbs[0]))
    assert img is not None and (np.abs(img.astype(int) - 90).max(-1) > 40).sum() > 50
    assert "overlays/" in (out / "report.html").read_text()
    status = viewer_status(out / "report.html")  # the fitted people play in the 3D viewer
    assert status["ready"] == "1" and status["meshes"] == "2", status
    assert status["frames"] == str(FRAMES) and int(status["body-pixels"]) > 500, status


def test_view_ending_early(setup, replay, tmp_path, capsys):
    root, names = setup
    imgs = _copy_images(root, tmp_path / "images")
    for p in sorted((imgs / names[2]).glob("*.png"))[-3:]:
        p.unlink()
    out = tmp_path / "out"
    assert cli.main(_args(root, imgs, out)) == 2
    err = capsys.readouterr().err
    assert "different frame counts" in err and "--allow-truncate" in err
    assert err.count("\n") == 1
    assert cli.main(_args(root, imgs, out, "--allow-truncate", "--until", "fit")) == 0
    assert len(list((out / "smpl").glob("*.json"))) == FRAMES - 3


def test_corrupted_frame(setup, replay, tmp_path):
    root, names = setup
    imgs = _copy_images(root, tmp_path / "images")
    (sorted((imgs / names[1]).glob("*.png"))[4]).write_bytes(b"not a png at all")
    out = tmp_path / "out"
    assert cli.main(_args(root, imgs, out, "--until", "fit")) == 0
    # The unreadable frame is left for a later run to retry; tracking sees no detections there.
    assert len(list((out / "keypoints2d" / names[1]).glob("*.json"))) == FRAMES - 1
    tracks = json.loads((out / "tracks" / "tracks_000004.json").read_text())
    assert all(p["detection_index"][1] == -1 for p in tracks["people"])
    assert len(list((out / "smpl").glob("*.json"))) == FRAMES


def test_overlay_videos_one_per_view(setup, replay, tmp_path):
    _needs_render()
    root, names = setup
    imgs = _copy_images(root, tmp_path / "images")
    (sorted((imgs / names[0]).glob("*.png"))[6]).write_bytes(b"broken")
    out = tmp_path / "out"
    assert cli.main(_args(root, imgs, out, "--overlays", "all")) == 0
    for name in names:
        cap = cv2.VideoCapture(str(out / "overlays" / f"{name}.mp4"))
        n = 0
        while cap.read()[0]:
            n += 1
        assert n == FRAMES, name  # the broken frame is repeated, timing kept
    assert not list((out / "overlays").glob("*.part*"))
    assert "overlays/" + names[0] + ".mp4" in (out / "report.html").read_text()
