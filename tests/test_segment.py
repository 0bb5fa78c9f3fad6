"""Person masks from the segmentation model: crops, boxes, installation, the mask source."""

from __future__ import annotations

import hashlib
import io
import os
import tarfile
from pathlib import Path

import numpy as np
import pytest

from closecap.cli import main
from closecap.detect import segment
from closecap.detect.masks import open_mask_source
from closecap.detect.segment import (
    crop_matrix,
    extract_model,
    find_model,
    install_model,
    keypoint_box,
)
from closecap.errors import CloseCapError, InputError
from closecap.pipeline.config import SilhouetteOptions
from closecap.pipeline.masks import refines_shape, track_boxes
from closecap.track.records import write_tracks_frame
from closecap.types import FrameTracks, TrackedPerson

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DEMO = DATA / "pose2sim" / "Demo_MultiPerson" / "videos"


def _tgz(path: Path, member: str, data: bytes) -> Path:
    with tarfile.open(path, "w:gz") as tf:
        info = tarfile.TarInfo(member)
        info.size = len(data)
        tf.addfile(info, io.BytesIO(data))
    return path


def test_crop_matrix_maps_the_box_onto_the_model_input():
    A = crop_matrix((100, 200, 300, 600), factor=1.0, size=256)
    assert np.allclose(A @ np.array([200.0, 400.0, 1.0]), [127.5, 127.5])  # centre
    top, bottom = A @ np.array([200.0, 200.0, 1.0]), A @ np.array([200.0, 600.0, 1.0])
    assert np.isclose(bottom[1] - top[1], 256.0)  # the longer side fills the crop
    assert np.isclose(crop_matrix((0, 0, 400, 100), factor=1.1)[0, 0], 256 / 440)


def test_keypoint_box_pads_the_confident_keypoints():
    kp = np.zeros((23, 3))
    kp[:5] = [[10, 0, 0.9], [20, 100, 0.9], [15, 50, 0.9], [12, 30, 0.9], [500, 900, 0.1]]
    assert np.allclose(keypoint_box(kp), [10 - 8, -12, 20 + 8, 112])
    kp[:, 2] = 0.0
    assert keypoint_box(kp) is None


def test_missing_model_names_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setenv("CLOSECAP_CACHE", str(tmp_path))
    with pytest.raises(InputError, match="closecap masks install"):
        find_model()
    with pytest.raises(InputError, match="closecap masks install"):
        open_mask_source(["c"], [(64, 48)], object(), source="segment", boxes_of=lambda f: [[]])
    # "auto" without the model falls back to the take's median (refused: too short)
    src = open_mask_source(["c"], [(64, 48)], _Reader(3), boxes_of=lambda f: [[]])
    assert src.kind == "take" and "too short" in src.refused["c"]


def test_run_with_segment_source_and_no_model_is_one_line_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CLOSECAP_CACHE", str(tmp_path))
    with pytest.raises(InputError) as err:
        open_mask_source(["c"], [(8, 8)], _Reader(1), source="segment", boxes_of=lambda f: [[]])
    assert "\n" not in str(err.value)
    code = main(["masks", "install", "--from", str(tmp_path / "missing.tgz")])
    out = capsys.readouterr()
    assert code == 2 and len(out.err.strip().splitlines()) == 1 and "missing.tgz" in out.err


def test_extract_model_checks_member_and_checksum(tmp_path, monkeypatch):
    data = b"not really a model"
    good = _tgz(tmp_path / "p.tgz", segment.MEMBER, data)
    with pytest.raises(InputError, match="SHA-256"):
        extract_model(good, tmp_path / "m.tflite")
    other = _tgz(tmp_path / "q.tgz", "package/other.tflite", data)
    with pytest.raises(InputError, match="cannot take"):
        extract_model(other, tmp_path / "m.tflite")
    monkeypatch.setattr(segment, "MODEL_SHA256", hashlib.sha256(data).hexdigest())
    out = install_model(tmp_path / "cache", good)
    assert out == tmp_path / "cache" / "segment" / segment.MODEL_NAME
    assert out.read_bytes() == data


def test_install_without_npm_says_how(tmp_path, monkeypatch):
    monkeypatch.setattr(segment.shutil, "which", lambda name: None)
    with pytest.raises(CloseCapError, match="npm") as err:
        install_model(tmp_path)
    assert "--from" in str(err.value)


class _Reader:
    """A MultiViewReader stand-in of ``n`` grey 48x64 frames, one view."""

    def __init__(self, n):
        self.n = n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return [np.full((48, 64, 3), 100, np.uint8)]


class _Segmenter:
    """Marks each box's pixels (the real model is tested below on the demo)."""

    def __init__(self, cover=1.0):
        self.calls, self.cover = 0, cover

    def segment_people(self, image, boxes, scale=1.0):
        self.calls += 1
        h, w = round(image.shape[0] * scale), round(image.shape[1] * scale)
        m = np.zeros((h, w), np.uint8)
        for x0, y0, x1, y1 in boxes:
            m[int(y0 * scale) : int(y1 * scale), int(x0 * scale) : int(x1 * scale)] = 1
        return m, np.full(len(boxes), self.cover)


def test_segment_source_masks_boxes_of_tracks_and_caches(tmp_path):
    kp = np.zeros((2, 23, 3))
    kp[0, :4] = [[100, 100, 0.9], [140, 100, 0.9], [100, 300, 0.9], [140, 300, 0.9]]
    person = TrackedPerson(0, np.array([0, -1]), kp, np.zeros((23, 4)))
    write_tracks_frame(tmp_path, FrameTracks(3, (person,)), ["a", "b"])
    boxes_of = track_boxes(tmp_path, 2)
    assert len(boxes_of(3)[0]) == 1 and boxes_of(3)[1] == [] and boxes_of(4) == [[], []]
    seg = _Segmenter()
    src = open_mask_source(
        ["a", "b"], [(400, 400)] * 2, _Reader(1), boxes_of=boxes_of, segmenter=seg, scale=0.25
    )
    assert src.kind == "segment" and src.usable
    images = [np.zeros((400, 400, 3), np.uint8)] * 2
    fm = src.masks(3, images)
    assert fm.views[0].shape == (100, 100) and fm.views[0][25:75, 25:35].all()
    assert fm.views[1] is None  # nobody tracked there: no mask (an empty one would score 0)
    calls = seg.calls
    assert src.masks(3, images) is fm and seg.calls == calls  # cached
    # a person the model missed (its mask covers too little of its box): no mask there
    missed = open_mask_source(
        ["a", "b"],
        [(400, 400)] * 2,
        _Reader(1),
        boxes_of=boxes_of,
        segmenter=_Segmenter(cover=0.05),
        scale=0.25,
    )
    assert missed.masks(3, images).views == (None, None)


@pytest.mark.needs_data
@pytest.mark.skipif(not segment.available(), reason="segmentation model or LiteRT missing")
def test_real_model_segments_the_people_of_a_demo_frame():
    from closecap.detect.segment import PersonSegmenter
    from closecap.io.frames import open_views

    if not (DEMO / "cam01.mp4").is_file():
        pytest.skip("demo videos missing")
    reader = open_views([DEMO / "cam01.mp4"], ["cam01"])
    try:
        image = reader[10][0]
    finally:
        reader.close()
    seg = PersonSegmenter()
    # the woman in the front of cam01, frame 10 (box of the detector, pixels)
    box = (478, 786, 965, 1750)
    m, cover = seg.segment_people(image, [box], scale=0.25)
    assert m.shape == (480, 272) and 0.2 < cover[0] < 0.6
    x0, y0, x1, y1 = (int(round(v * 0.25)) for v in box)
    inside = m[y0:y1, x0:x1].mean()
    outside = (m.sum() - m[y0:y1, x0:x1].sum()) / (m.size - m[y0:y1, x0:x1].size)
    assert 0.25 < inside < 0.8 and outside < 0.01


@pytest.mark.needs_data
@pytest.mark.skipif(not segment.available(), reason="segmentation model or LiteRT missing")
def test_a_crop_that_returns_the_other_person_is_a_miss():
    # cam03, frame 54 of the demo: the man's box (from his tracked keypoints, pixels) next to
    # the woman; the model segments her, and most of "his" mask lies outside his box. Before
    # the MIN_OWN check it passed the MIN_COVER check (his box 15-19 % covered by her) and
    # the report scored his body against her silhouette.
    from closecap.detect.segment import MIN_COVER, PersonSegmenter
    from closecap.io.frames import open_views

    if not (DEMO / "cam03.mp4").is_file():
        pytest.skip("demo videos missing")
    reader = open_views([DEMO / "cam03.mp4"], ["cam03"])
    try:
        image = reader[54][0]
    finally:
        reader.close()
    seg = PersonSegmenter()
    _, cover = seg.segment_people(image, [(301, 336, 672, 1255), (190, 475, 404, 1060)], 0.25)
    assert cover[0] == 0.0  # the man: someone else's mask
    assert cover[1] > MIN_COVER  # the woman: her own


def test_auto_mode_refines_the_shape_only_with_the_users_masks():
    assert SilhouetteOptions().mode == "auto"
    assert refines_shape("auto", "user") and refines_shape("auto", "background")
    assert not refines_shape("auto", "segment") and not refines_shape("auto", "take")
    assert refines_shape("shape", "segment") and not refines_shape("report", "user")


def test_litert_delegate_line_is_held_back_and_other_stderr_passes(capfd):
    # The delegate line LiteRT's C++ runtime prints when a model is loaded must not land in
    # a run's output; anything else written to fd 2 meanwhile (a real error) must.
    with segment._quiet_litert():
        os.write(2, segment._LITERT_NOISE + b"\n")
        os.write(2, b"ERROR: something real\n")
    err = capfd.readouterr().err
    assert "XNNPACK" not in err
    assert "ERROR: something real" in err


def _run_args(extra):
    import argparse

    from closecap.commands import run as run_cmd

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    run_cmd.register(sub)
    return parser.parse_args(["run", "--videos", "v", "--calib", "c.toml", "--out", "o", *extra])


def test_limb_silhouettes_option_and_the_fitters_mask_arguments(tmp_path):
    """--limb-silhouettes W reaches the fitter as frame_silhouette_weight with the masks
    (the shape not refined with the model's masks in mode auto); off by default; a
    negative weight is the user's error."""
    from closecap.commands.run import build_config
    from closecap.pipeline.masks import fit_masks

    assert build_config(_run_args([])).silhouettes.limbs == 0.0
    cfg = build_config(_run_args(["--limb-silhouettes", "1.5"]))
    assert cfg.silhouettes.limbs == 1.5
    with pytest.raises(InputError, match="limb-silhouettes"):
        build_config(_run_args(["--limb-silhouettes", "-1"]))

    class _Found:
        def __init__(self, kind):
            self.kind, self.usable = kind, True

        def masks(self, frame, images):
            return f"masks of {frame}"

    class _RunMasks:
        def __init__(self, kind):
            self.kind = kind

        def get(self):
            return _Found(self.kind), None

    assert fit_masks(_RunMasks("segment"), build_config(_run_args([])), [], tmp_path) == {}
    kw = fit_masks(_RunMasks("segment"), cfg, [], tmp_path)
    assert kw["silhouette_weight"] == 0.0 and kw["frame_silhouette_weight"] == 1.5
    assert kw["masks"](7) == "masks of 7"
    kw = fit_masks(_RunMasks("user"), build_config(_run_args([])), [], tmp_path)
    assert kw["silhouette_weight"] == 1.0 and kw["frame_silhouette_weight"] == 0.0
    off = build_config(_run_args(["--limb-silhouettes", "1", "--silhouettes", "report"]))
    assert fit_masks(_RunMasks("segment"), off, [], tmp_path) == {}
