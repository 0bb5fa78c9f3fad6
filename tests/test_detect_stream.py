"""Person crops, mirrored inputs and the per-view detection stream (closecap.detect.stream)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from closecap.cli import main
from closecap.detect import StreamConfig, StreamDetector, create_detector
from closecap.detect.base import DetectConfig, decode_pose_output
from closecap.detect.crops import (
    COCO17_FLIP,
    crop_for_box,
    crop_image,
    merge_flipped,
    pick_person,
    unflip_raw,
)
from closecap.detect.geometry import box_iou
from closecap.detect.runner import detect_views
from closecap.errors import InputError
from closecap.keypoints import NUM_KEYPOINTS
from closecap.types import Person2D

DEMO = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pose2sim"


def _person(box, score=0.9, shift=0.0) -> Person2D:
    b = np.asarray(box, float)
    kp = np.zeros((NUM_KEYPOINTS, 3))
    kp[:17, 0] = np.linspace(b[0], b[2], 17) + shift
    kp[:17, 1] = np.linspace(b[1], b[3], 17)
    kp[:17, 2] = 0.9
    return Person2D(keypoints=kp, box=b, score=score)


# ---- crop geometry ----------------------------------------------------------------------
def test_crop_covers_the_box_with_the_input_aspect_and_maps_back():
    crop = crop_for_box(np.array([100.0, 200, 300, 800]), (160, 256), (1088, 1920), margin=0.1)
    x0, y0, x1, y1 = crop.region
    assert x0 <= 80 and y0 <= 140 and x1 >= 320 and y1 >= 860  # box grown by 10 % per side
    assert (x1 - x0) / (y1 - y0) == pytest.approx(160 / 256)
    xy = np.array([[123.0, 456.0], [300.0, 800.0]])
    assert np.allclose(crop.to_image(crop.to_input(xy)), xy)


def test_crop_image_samples_the_region_and_pads_outside():
    img = np.zeros((100, 200, 3), np.uint8)
    img[40:60, 90:110] = 255  # a white square centred at (100, 50)
    crop = crop_for_box(np.array([80.0, 30, 120, 70]), (64, 64), (200, 100), margin=0.5)
    out = crop_image(img, crop)
    centre = crop.to_input(np.array([100.0, 50.0])).round().astype(int)
    assert out[centre[1], centre[0]].tolist() == [255, 255, 255]
    corner = crop_image(img, crop_for_box(np.array([0.0, 0, 10, 10]), (64, 64), (200, 100)))
    assert corner[0, 0].tolist() == [114, 114, 114]  # left of and above the image


def test_unflip_raw_mirrors_x_renames_left_right_and_is_an_involution():
    rng = np.random.default_rng(0)
    raw = rng.uniform(0, 100, (56, 7)).astype(np.float32)
    out = unflip_raw(raw, 160)
    kp_in = raw[5:].reshape(17, 3, -1)
    kp_out = out[5:].reshape(17, 3, -1)
    assert np.allclose(out[0], 160 - raw[0]) and np.allclose(out[1:5], raw[1:5])
    left_wrist, right_wrist = 9, 10
    assert COCO17_FLIP[left_wrist] == right_wrist
    assert np.allclose(kp_out[left_wrist, 0], 160 - kp_in[right_wrist, 0])
    assert np.allclose(kp_out[left_wrist, 1:], kp_in[right_wrist, 1:])
    assert np.allclose(unflip_raw(out, 160), raw, atol=1e-4)


def test_mirrored_input_decodes_to_the_same_person():
    """A raw output and its mirror image (what a mirrored input gives a symmetric model)
    decode, after unflip_raw, to the same keypoints and names."""
    raw = np.zeros((56, 1), np.float32)
    raw[:5, 0] = [50, 60, 20, 40, 0.9]
    kp = raw[5:, 0].reshape(17, 3)
    kp[:, 0] = np.arange(17) * 2 + 30
    kp[:, 1] = np.arange(17) + 40
    kp[:, 2] = 0.8
    mirrored = raw.copy()
    mirrored[0] = 160 - raw[0]
    mk = mirrored[5:, 0].reshape(17, 3)
    mk[:] = kp[COCO17_FLIP]
    mk[:, 0] = 160 - mk[:, 0]
    crop = crop_for_box(np.array([0.0, 0, 160, 256]), (160, 256), (1000, 1000), margin=0.0)
    a = decode_pose_output(raw[:, 0:1], crop, DetectConfig())[0]
    b = decode_pose_output(unflip_raw(mirrored, 160), crop, DetectConfig())[0]
    assert np.allclose(a.keypoints, b.keypoints, atol=1e-4)


def test_merge_flipped_averages_pairs_and_keeps_the_unpaired():
    a, far = _person([0, 0, 100, 200]), _person([500, 0, 600, 200])
    merged = merge_flipped([a, far], [_person([2, 0, 102, 200], shift=4.0)])
    assert np.allclose(merged[0].keypoints[:17, 0], a.keypoints[:17, 0] + 3.0)  # (2 + 4) / 2
    assert merged[1] is far


def test_pick_person_takes_the_most_overlapping_or_none():
    a, b = _person([0, 0, 100, 200]), _person([60, 0, 160, 200])
    assert pick_person([a, b], np.array([50.0, 0, 150, 200])) is b
    assert pick_person([a, b], np.array([400.0, 0, 500, 200])) is None


# ---- the stream, with a stand-in model ---------------------------------------------------
class _Model:
    def __init__(self, size):
        self.size = size


class FakeBase:
    """Knows the true boxes of the people per image (by the image's value); a full pass
    finds all of them, a crop the ones whose box centre lies in the crop's region."""

    name = "fake-onnx"

    def __init__(self, truth):
        self.truth = truth  # {image value: [boxes]}
        self.full_calls = 0

    def _people(self, image):
        return [_person(b) for b in self.truth[int(image[0, 0, 0])]]

    def detect_batch(self, images, flip=False):
        self.full_calls += len(images)
        return [self._people(img) for img in images]

    def model_at(self, size):
        return _Model(size)

    def infer(self, model, batch, maps, flip=False):
        out = []
        for crop in maps:
            r = crop.region
            found = []
            for p in self.current:
                c = (p.box[:2] + p.box[2:]) / 2
                if r[0] <= c[0] <= r[2] and r[1] <= c[1] <= r[3]:
                    found.append(p)
            out.append(found)
        return out


def _stream(truth, **cfg):
    base = FakeBase(truth)
    det = StreamDetector(base, StreamConfig(crops=True, crop_size=256, **cfg))
    return base, det


def _step(base, det, frame, value):
    img = np.full((400, 600, 3), value, np.uint8)
    base.current = base._people(img)
    return det.detect_stream(frame, [0], [img])[0]


def test_full_pass_every_n_frames_and_crops_in_between():
    truth = {1: [[100, 100, 160, 300], [300, 100, 360, 300]]}
    base, det = _stream(truth, every=4)
    for f in range(9):
        assert len(_step(base, det, f, 1)) == 2
    assert base.full_calls == 3  # frames 0, 4, 8
    assert det.counts.crops == 18 and det.counts.lost == 0


def test_a_lost_person_gets_a_full_pass_in_the_same_frame():
    truth = {1: [[100, 100, 160, 300], [300, 100, 360, 300]], 2: [[100, 100, 160, 300]]}
    base, det = _stream(truth, every=10)
    _step(base, det, 0, 1)
    assert len(_step(base, det, 1, 2)) == 1  # the second person left: full pass at once
    assert base.full_calls == 2 and det.counts.lost == 1
    assert len(_step(base, det, 2, 2)) == 1
    assert base.full_calls == 2  # the stream goes on with crops


def test_a_gap_restarts_the_stream_and_views_are_separate():
    truth = {1: [[100, 100, 160, 300]]}
    base, det = _stream(truth, every=10)
    _step(base, det, 0, 1)
    _step(base, det, 1, 1)
    assert base.full_calls == 1
    _step(base, det, 5, 1)  # frames 2-4 not given
    assert base.full_calls == 2
    img = np.full((400, 600, 3), 1, np.uint8)
    det.detect_stream(6, ["other view"], [img])
    assert base.full_calls == 3


def test_two_crops_keeping_the_same_person_count_as_lost():
    # two boxes at frame 0 (full pass), but at frame 1 both crops see only one person
    truth = {1: [[100, 100, 160, 300], [110, 100, 170, 300]], 2: [[100, 100, 160, 300]]}
    base, det = _stream(truth, every=10)
    _step(base, det, 0, 1)
    assert len(_step(base, det, 1, 2)) == 1
    assert det.counts.lost == 1


def test_a_person_moving_is_followed_by_its_crops():
    truth = {v: [[100 + 8 * v, 100, 160 + 8 * v, 300]] for v in range(20)}
    base, det = _stream(truth, every=100)
    for f in range(20):
        (p,) = _step(base, det, f, f)
        assert box_iou(p.box, np.array([truth[f][0]], float))[0] > 0.99
    assert base.full_calls == 1


def test_stream_config_refuses_bad_combinations():
    with pytest.raises(ValueError, match="crop pass"):
        StreamConfig(every=5, crops=False)
    with pytest.raises(ValueError, match="multiple of 32"):
        StreamConfig(crops=True, crop_size=250)
    assert StreamConfig().plain and not StreamConfig(flip=True).plain
    assert StreamConfig(crop_size=320).crop_input == (224, 320)


def test_torch_backend_refuses_stream_options():
    with pytest.raises(InputError, match="onnx"):
        create_detector("torch", stream=StreamConfig(flip=True))


def test_cli_refuses_every_without_crops(tmp_path, capsys):
    (tmp_path / "v").mkdir()
    rc = main(
        ["detect", "--images", str(tmp_path / "v"), "--out", str(tmp_path / "o")]
        + ["--no-detector-crops", "--detect-every", "5"]
    )
    assert rc == 2
    assert "crop pass" in capsys.readouterr().err


def test_detect_every_alone_turns_the_windows_on():
    from closecap.commands.detect import stream_options

    class Args:
        detect_every = 10
        detector_crops = None
        crop_size = None
        detector_flip = None

    assert stream_options(Args()) == StreamConfig(every=10, windows=True)
    Args.detector_crops = True
    assert stream_options(Args()) == StreamConfig(every=10, crops=True)
    Args.detect_every = Args.detector_crops = None
    assert stream_options(Args()).plain  # the default: the full image on every frame


def test_run_config_takes_the_detect_keys(tmp_path):
    from closecap.commands.run import build_config
    from closecap.pipeline.config import DetectOptions

    toml = tmp_path / "job.toml"
    toml.write_text("[detect]\nevery = 5\ncrops = true\ncrop_size = 320\nflip = true\n")
    args = _run_args(["--config", str(toml), "--detect-every", "3"])
    cfg = build_config(args)
    assert cfg.detect.stream() == StreamConfig(every=3, crops=True, crop_size=320, flip=True)
    with pytest.raises(ValueError):
        DetectOptions(every=4, crops=False)


def _run_args(extra):
    import argparse

    from closecap.commands import run as run_cmd

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    run_cmd.register(sub)
    return parser.parse_args(["run", "--videos", "v", "--calib", "c.toml", "--out", "o", *extra])


# ---- the real model ----------------------------------------------------------------------
def _real_weights():
    from closecap.detect.weights import find_weights

    try:
        return find_weights()
    except InputError:
        pytest.skip("YOLO11n-pose weights not in the cache (closecap detect export)")


def _demo_frames(i):
    from closecap.io.frames import open_views

    videos = sorted((DEMO / "Demo_MultiPerson" / "videos").glob("*.mp4"))
    if not videos:
        pytest.skip("demo videos not found")
    with open_views(videos) as r:
        return [r[j] for j in i]


@pytest.mark.slow
def test_real_crops_find_the_people_of_the_full_pass(tmp_path):
    weights = _real_weights()
    frames = _demo_frames([0, 1, 2])
    plain = create_detector("onnx", weights)
    det = create_detector(
        "onnx", weights, stream=StreamConfig(every=2, crops=True, crop_size=256, flip=True)
    )
    for i, images in enumerate(frames):
        ref = plain.detect_batch(images)
        got = det.detect_stream(i, range(4), images)
        assert [len(p) for p in got] == [len(p) for p in ref] == [3, 3, 2, 2]
        for r, g in zip(ref, got, strict=True):
            for p in g:
                q = pick_person(r, p.box, min_iou=0.5)
                assert q is not None
                # the same skeleton, up to a whole-body left/right swap (the full pass
                # takes the man in cam02 for seen from behind on these frames: wrong)
                d = min(
                    np.median(np.linalg.norm(q.keypoints[:17, :2] - kp[:17, :2], axis=1))
                    for kp in (p.keypoints, p.keypoints[list(COCO17_FLIP)])
                )
                assert d < 25  # pixels of a 1920-px image
    assert det.counts.full == 8 and det.counts.crops == 30 and det.counts.lost == 0


def test_runner_records_the_passes(tmp_path):
    import cv2

    d = tmp_path / "imgs" / "cam01"
    d.mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(d / f"{i:06d}.png"), np.full((400, 600, 3), 1, np.uint8))
    base, det = _stream({1: [[100, 100, 160, 300]]}, every=10)
    base.current = [_person([100, 100, 160, 300])]
    detect_views([d], det, tmp_path / "out", progress=False)
    info = json.loads((tmp_path / "out" / "detect_info.json").read_text())
    assert info["passes"]["full"] == 1 and info["passes"]["crops"] == 3
