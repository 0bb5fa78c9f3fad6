"""The report's masks made ahead of the export (a distributed run's task): the masks the
export would make itself, and not used once the tracks or settings they depend on change."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap.calib import read_calibration
from closecap.commands.run import build_config, register
from closecap.errors import InputError
from closecap.eval import rigs
from closecap.eval.synth import write_rig
from closecap.pipeline.masks import RunMasks, fit_reads_masks
from closecap.pipeline.report_masks import (
    cached_masks,
    masks_path,
    report_frames,
    write_report_masks,
)
from closecap.track.records import track_file

FRAMES = 30


def _job(tmp_path: Path, *extra: str):
    cams = rigs.select_views(rigs.ring_rig(8), 3)
    write_rig(cams, tmp_path / "calib")
    rng = np.random.default_rng(0)
    for c in cams:
        (tmp_path / "keypoints" / c.name).mkdir(parents=True)
        (tmp_path / "masks" / c.name).mkdir(parents=True)
        for f in range(FRAMES):
            doc = {"version": 1.3, "people": []}
            name = f"{c.name}_{f:012d}_keypoints.json"
            (tmp_path / "keypoints" / c.name / name).write_text(json.dumps(doc))
            img = np.zeros((c.height, c.width), np.uint8)
            x, y = rng.integers(0, c.width // 2), rng.integers(0, c.height // 2)
            img[y : y + c.height // 3, x : x + c.width // 4] = 255
            if not (c.name == cams[1].name and f == 5):  # a report frame of one view has none
                cv2.imwrite(str(tmp_path / "masks" / c.name / f"{f:06d}.png"), img)
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = ["run", "--keypoints", str(tmp_path / "keypoints"), "--calib", str(tmp_path / "calib")]
    args += ["--masks", str(tmp_path / "masks"), "--out", str(tmp_path / "out"), *extra]
    cfg = build_config(parser.parse_args(args))
    (tmp_path / "out" / "tracks").mkdir(parents=True)
    return cfg, read_calibration(tmp_path / "calib")


def test_report_masks_are_the_masks_of_the_run(tmp_path):
    cfg, cams = _job(tmp_path)
    frames = range(2, FRAMES)
    write_report_masks(cfg, cams, cfg.out, frames)
    cached = cached_masks(cfg, cams, cfg.out, frames)
    assert cached is not None
    src, reader = cached.get()
    run_masks = RunMasks(cfg, cams)
    want = run_masks.get()[0]
    assert src.usable and src.refused == want.refused and reader is None
    assert 5 in report_frames(frames) and src.masks(5).views[1] is None
    for f in report_frames(frames):
        got, ref = src.masks(f).views, want.masks(f, None).views
        assert len(got) == len(ref) == 3
        for a, b in zip(got, ref, strict=True):
            assert (a is None) == (b is None)
            if a is not None:
                assert a.dtype == b.dtype and np.array_equal(a, b)
    run_masks.close()


def test_report_masks_of_other_tracks_or_frames_are_not_used(tmp_path):
    cfg, cams = _job(tmp_path)
    frames = range(FRAMES)
    write_report_masks(cfg, cams, cfg.out, frames)
    assert cached_masks(cfg, cams, cfg.out, frames) is not None
    assert cached_masks(cfg, cams, cfg.out, range(1, FRAMES)) is None  # other frames
    f = report_frames(frames)[3]
    track_file(cfg.out / "tracks", f).write_text("{}")  # other tracks there
    assert cached_masks(cfg, cams, cfg.out, frames) is None
    masks_path(cfg.out).write_bytes(b"not an npz")
    assert cached_masks(cfg, cams, cfg.out, frames) is None


def test_no_report_masks_ahead_when_every_frame_writes_its_masks(tmp_path):
    cfg, cams = _job(tmp_path, "--write-masks")
    write_report_masks(cfg, cams, cfg.out, range(FRAMES))
    assert cached_masks(cfg, cams, cfg.out, range(FRAMES)) is None


def test_masks_made_ahead_in_a_thread_are_those_the_report_would_make(tmp_path, monkeypatch):
    cfg, cams = _job(tmp_path, "--silhouettes", "report")
    assert not fit_reads_masks(cfg)  # the fit reads none: the thread may read the images
    frames = range(FRAMES)
    ahead = RunMasks(cfg, cams)
    ahead.start_ahead(report_frames(frames))
    ahead.wait()
    src = ahead.get()[0]
    asked = []
    monkeypatch.setattr(src, "masks", lambda f, images=None: asked.append(f))
    fresh = RunMasks(cfg, cams)
    for f in report_frames(frames):
        got, ref = ahead.masks(f).views, fresh.masks(f).views
        for a, b in zip(got, ref, strict=True):
            assert (a is None) == (b is None)
            if a is not None:
                assert np.array_equal(a, b)
    assert not asked  # not made a second time
    ahead.close()
    fresh.close()


def test_an_error_opening_the_masks_in_the_thread_is_raised_in_the_run(tmp_path, monkeypatch):
    import closecap.pipeline.masks as masks_mod

    cfg, cams = _job(tmp_path, "--silhouettes", "report")
    calls = []

    def refuse(*args):
        calls.append(1)
        raise InputError("no segmentation model", fix="install it")

    monkeypatch.setattr(masks_mod, "mask_source", refuse)
    run_masks = RunMasks(cfg, cams)
    run_masks.start_ahead([0, 1])
    with pytest.raises(InputError, match="no segmentation model"):
        run_masks.wait()
    with pytest.raises(InputError, match="no segmentation model"):
        run_masks.get()  # the fit's or the report's opening: the same error, not a retry
    assert calls == [1]
    run_masks.close()


def test_the_fit_reads_the_masks_only_where_they_refine_the_shape(tmp_path):
    assert fit_reads_masks(_job(tmp_path / "a")[0])  # the user's masks, mode auto
    assert not fit_reads_masks(_job(tmp_path / "b", "--silhouettes", "report")[0])
    assert fit_reads_masks(_job(tmp_path / "c", "--silhouettes", "shape")[0])
