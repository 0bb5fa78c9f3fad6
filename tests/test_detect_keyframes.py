"""Keyframes: the detector on every k-th frame, the frames between interpolated."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from closecap.detect import KeyframeDetector, StreamConfig, StreamDetector, create_detector
from closecap.detect.keyframes import fill_between, interpolate, pair_people
from closecap.detect.runner import detect_sequence, detect_views
from closecap.keypoints import NUM_KEYPOINTS
from closecap.types import Person2D

W, H = 640, 480  # image size; the stand-in's full pass input is the image itself (scale 1)


def _person(x: float, y: float = 100.0, wrist: float = 0.0, conf: float = 0.9) -> Person2D:
    """A 17-keypoint figure with its top-left keypoint at (x, y); the left wrist (9)
    shifted right by ``wrist`` pixels."""
    kp = np.zeros((NUM_KEYPOINTS, 3))
    kp[:17, 0] = x + np.arange(17) * 3.0
    kp[:17, 1] = y + np.arange(17) * 15.0
    kp[9, 0] += wrist
    kp[:17, 2] = conf
    box = np.array([kp[:17, 0].min(), kp[:17, 1].min(), kp[:17, 0].max(), kp[:17, 1].max()])
    return Person2D(keypoints=kp, box=box, score=0.9)


class _Model:
    def __init__(self, size):
        self.size = size


class FakeBase:
    """A full pass returns the people of the image's frame (its value) from ``truth``;
    ``detected`` lists the frames it ran on."""

    name = "fake-onnx"

    def __init__(self, truth):
        self.truth = truth  # {frame: [Person2D]}
        self.detected: list[int] = []

    def detect_batch(self, images, flip=False):
        frames = [int(img[0, 0, 0]) for img in images]
        self.detected += frames
        return [list(self.truth[f]) for f in frames]

    def model_for(self, size):
        return _Model(size)


def _image(frame: int) -> np.ndarray:
    return np.full((H, W, 3), frame, np.uint8)


def _run(truth, frames, **cfg):
    """Push ``frames`` of one view, then flush: (base, detector, {frame: Ready})."""
    base = FakeBase(truth)
    det = KeyframeDetector(StreamDetector(base, StreamConfig(**cfg)))
    got = {}
    for f in frames:
        for r in det.push(f, [0], [_image(f)]):
            assert r.frame not in got
            got[r.frame] = r
    for r in det.flush():
        assert r.frame not in got
        got[r.frame] = r
    return base, det, got


def test_slow_people_are_interpolated_between_keyframes():
    truth = {f: [_person(100 + 2 * f), _person(400 - f)] for f in range(10)}
    base, det, got = _run(truth, range(10), keyframes=3, keyframe_move=20)
    assert base.detected == [0, 3, 6, 9]
    assert sorted(got) == list(range(10))
    for f in range(10):
        assert got[f].filled == (f % 3 != 0)
        want = sorted(truth[f], key=lambda p: p.keypoints[0, 0])
        have = sorted(got[f].people, key=lambda p: p.keypoints[0, 0])
        for p, q in zip(want, have, strict=True):
            np.testing.assert_allclose(q.keypoints, p.keypoints, atol=1e-9)  # linear motion
    assert det.counts.interpolated == 6 and det.counts.images == 4


def test_a_fast_limb_forces_a_detection_of_the_frames_between():
    # the left wrist swings 40 px per frame from frame 4 to 6, the body still
    wrist = {f: 40.0 * min(max(f - 3, 0), 3) for f in range(13)}
    truth = {f: [_person(100, wrist=wrist[f])] for f in range(13)}
    base, det, got = _run(truth, range(13), keyframes=3, keyframe_move=20)
    # 0 and 3 agree; 3 -> 6 moved 120 px: 4, 5 detected, then 7 (fast ahead: stride 1);
    # 6 -> 7 still: the stride goes back to 3 (10, 12 at the end)
    assert base.detected[:5] == [0, 3, 6, 4, 5]
    assert 7 in base.detected and 8 not in base.detected
    assert det.counts.why["move"] == 2
    for f in (4, 5):
        assert not got[f].filled
        np.testing.assert_allclose(got[f].people[0].keypoints, truth[f][0].keypoints)
    # without a limit the wrist is interpolated through the swing
    base, det, got = _run(truth, range(13), keyframes=3)
    assert base.detected == [0, 3, 6, 9, 12]


def test_a_lost_track_forces_a_detection_of_the_frames_between():
    # the second person leaves after frame 4
    truth = {f: [_person(100), _person(400)] if f <= 4 else [_person(100)] for f in range(10)}
    base, det, got = _run(truth, range(10), keyframes=3)
    assert base.detected[:4] == [0, 3, 6, 4]  # 3 and 6 disagree: 4 and 5 detected
    assert 5 in base.detected and 7 in base.detected  # and the frame after 6 too
    assert det.counts.why["disagree"] == 2
    assert [len(got[f].people) for f in range(10)] == [2] * 5 + [1] * 5


def test_a_person_entering_forces_a_detection_too():
    truth = {f: [_person(100)] + ([_person(400)] if f >= 2 else []) for f in range(4)}
    base, _, got = _run(truth, range(4), keyframes=3)
    assert sorted(base.detected) == [0, 1, 2, 3]
    assert [len(got[f].people) for f in range(4)] == [1, 1, 2, 2]


def test_a_gap_settles_the_waiting_frames_and_restarts():
    truth = {f: [_person(100 + f)] for f in range(12)}
    base, _, got = _run(truth, [0, 1, 2, 3, 4, 8, 9, 10], keyframes=3)
    # 0 keyframe, 1-2 wait, 3 keyframe, 4 waits; the gap makes 4 a keyframe; 8 restarts
    assert base.detected == [0, 3, 4, 8, 10]
    assert sorted(got) == [0, 1, 2, 3, 4, 8, 9, 10]
    assert got[9].filled and not got[4].filled


def test_views_are_separate_and_detected_together_on_keyframes():
    truth = {f: [_person(100 + f)] for f in range(7)}
    base = FakeBase(truth)
    det = KeyframeDetector(StreamDetector(base, StreamConfig(keyframes=3)))
    calls = []
    real = base.detect_batch

    def batch(images, flip=False):
        calls.append(len(images))
        return real(images, flip)

    base.detect_batch = batch  # type: ignore[method-assign]
    got = [r for f in range(7) for r in det.push(f, ["a", "b"], [_image(f), _image(f)])]
    got += det.flush()
    assert sorted((r.frame, r.key) for r in got) == [(f, k) for f in range(7) for k in "ab"]
    assert calls == [2, 2, 2]  # frames 0, 3, 6: both views in one call


def test_pairing_interpolation_and_fill():
    a, b = _person(100), _person(110)
    assert pair_people([a, _person(400)], [_person(402), b]) == [(0, 1), (1, 0)]
    assert pair_people([a], []) is None and pair_people([], []) == []
    assert pair_people([a], [_person(500)]) is None  # no overlap: lost and new
    mid = interpolate(a, _person(110, conf=0.5), 0.5)
    np.testing.assert_allclose(mid.keypoints[:17, 0], a.keypoints[:17, 0] + 5)
    assert np.all(mid.keypoints[:17, 2] == 0.5)  # the lower confidence
    np.testing.assert_allclose(mid.box, (a.box + b.box) / 2)
    filled = fill_between([a], [b], [1 / 3, 2 / 3], max_move=20)
    assert filled.people is not None and len(filled.people) == 2 and filled.move == 10
    assert fill_between([a], [b], [0.5], max_move=5).why == "move"
    assert fill_between([a], [a, b], [0.5]).why == "disagree"


def test_keyframes_config_and_detector():
    with pytest.raises(ValueError, match="not person crops"):
        StreamConfig(keyframes=3, crops=True, every=10)
    with pytest.raises(ValueError, match="keyframes"):
        StreamConfig(keyframes=0)
    assert not StreamConfig(keyframes=2).plain
    assert StreamConfig(keyframes=2).mode == "keyframes"
    assert StreamConfig(keyframes=2, windows=True, every=20).mode == "windows"


def test_windows_follow_people_across_the_skipped_frames():
    """Windows between full passes plan from the last keyframe, the motion per frame
    times the frames skipped."""
    from test_detect_windows import FakeBase as WindowBase
    from test_detect_windows import _person as box_person

    boxes = {f: ([300 + 6 * f, 300, 400 + 6 * f, 700], 0.9) for f in range(10)}
    base = WindowBase({f: [boxes[f]] for f in range(10)})
    stream = StreamDetector(base, StreamConfig(every=20, windows=True, keyframes=3))
    det = KeyframeDetector(stream)
    got = {}
    for f in range(10):
        img = np.full((960, 1280, 3), f, np.uint8)
        base.current = [box_person(*boxes[f])]
        for r in det.push(f, [0], [img]):
            got[r.frame] = r
    for r in det.flush():
        got[r.frame] = r
    assert base.full_calls == 1  # frame 0; frames 3, 6, 9 in windows
    assert stream.counts.windows == 3 and stream.counts.interpolated == 6
    for f in range(10):
        np.testing.assert_allclose(got[f].people[0].box, boxes[f][0], atol=1e-6)


def test_runner_and_sequence_settle_every_frame(tmp_path):
    import cv2

    d = tmp_path / "imgs" / "cam01"
    d.mkdir(parents=True)
    for i in range(7):
        cv2.imwrite(str(d / f"{i:06d}.png"), _image(i))
    truth = {f: [_person(100 + 2 * f)] for f in range(7)}
    seen = []
    det = KeyframeDetector(StreamDetector(FakeBase(truth), StreamConfig(keyframes=3)))
    detect_views(
        [d], det, tmp_path / "out", progress=False, on_frame=lambda v, f, img, p: seen.append(f)
    )
    files = sorted((tmp_path / "out" / "cam01").glob("*.json"))
    assert len(files) == 7 and sorted(seen) == list(range(7))
    info = json.loads((tmp_path / "out" / "detect_info.json").read_text())
    assert info["passes"]["images"] == 3 and info["passes"]["interpolated"] == 4
    x = json.loads(files[4].read_text())["people"][0]["pose_keypoints_2d"][0]
    assert x == pytest.approx(108.0)  # frame 4, interpolated between 3 and 6
    det = KeyframeDetector(StreamDetector(FakeBase(truth), StreamConfig(keyframes=3)))
    frames = list(detect_sequence([d], det))
    assert [fd.frame for fd in frames] == list(range(7))
    assert frames[5].views[0][0].keypoints[0, 0] == pytest.approx(110.0)


def _args(argv):
    from closecap.commands.detect import add_stream_options

    p = argparse.ArgumentParser()
    add_stream_options(p)
    return p.parse_args(argv)


def test_cli_options_reach_the_keyframes():
    from closecap.commands.detect import stream_options

    assert stream_options(_args(["--detect-mode", "keyframes"])) == StreamConfig(keyframes=3)
    got = stream_options(_args(["--detect-mode", "windows", "--keyframes", "2"]))
    assert got == StreamConfig(every=20, windows=True, keyframes=2)
    got = stream_options(_args(["--keyframes", "3", "--keyframe-move", "25"]))
    assert got == StreamConfig(keyframes=3, keyframe_move=25)
    assert stream_options(_args(["--detect-mode", "full"]), StreamConfig(keyframes=3)).plain
    assert isinstance(create_detector_stub(StreamConfig(keyframes=3)), KeyframeDetector)


def create_detector_stub(stream: StreamConfig):
    """create_detector with the onnx detector replaced by the stand-in (no weights)."""
    import closecap.detect as detect_pkg

    real = detect_pkg.YoloOnnxDetector
    detect_pkg.YoloOnnxDetector = lambda *a, **k: FakeBase({})  # type: ignore[assignment,misc]
    try:
        return create_detector("onnx", stream=stream)
    finally:
        detect_pkg.YoloOnnxDetector = real  # type: ignore[misc]


def test_cli_refuses_keyframes_with_crops(tmp_path, capsys):
    from closecap.cli import main

    (tmp_path / "v").mkdir()
    argv = ["detect", "--images", str(tmp_path / "v"), "--out", str(tmp_path / "o")]
    assert main([*argv, "--detect-mode", "crops", "--keyframes", "3"]) == 2
    err = capsys.readouterr().err
    assert "not person crops" in err and "Traceback" not in err


def test_run_config_takes_the_keyframe_keys(tmp_path):
    from closecap.commands import run as run_cmd
    from closecap.commands.run import build_config

    toml = tmp_path / "job.toml"
    toml.write_text("[detect]\nkeyframes = 3\nkeyframe_move = 30\n")
    parser = argparse.ArgumentParser()
    run_cmd.register(parser.add_subparsers())
    argv = ["run", "--videos", "v", "--calib", "c.toml", "--out", "o", "--config", str(toml)]
    cfg = build_config(parser.parse_args(argv))
    assert cfg.detect.stream() == StreamConfig(keyframes=3, keyframe_move=30)
    cfg = build_config(parser.parse_args([*argv, "--keyframes", "2"]))
    assert cfg.detect.stream().keyframes == 2


@pytest.mark.slow
def test_cli_keyframes_on_the_demo_write_every_frame(tmp_path):
    from pathlib import Path

    from closecap.cli import main
    from closecap.detect.weights import find_weights
    from closecap.errors import InputError

    try:
        find_weights()
    except InputError:
        pytest.skip("YOLO11n-pose weights not in the cache (closecap detect export)")
    video = (
        Path(__file__).resolve().parents[1]
        / ".."
        / "shared"
        / "data"
        / "pose2sim"
        / "Demo_MultiPerson"
        / "videos"
        / "cam02.mp4"
    )
    if not video.is_file():
        pytest.skip("demo videos not found")
    out = tmp_path / "kp"
    argv = ["detect", "--videos", str(video), "--out", str(out), "--frames", "0:5"]
    assert main([*argv, "--detect-mode", "keyframes", "--no-progress"]) == 0
    assert len(list((out / "cam02").glob("*_keypoints.json"))) == 5
    info = json.loads((out / "detect_info.json").read_text())
    assert info["keyframes"] == 3
    passes = info["passes"]
    # keyframes 0 and 3, frame 4 the last one; 1 and 2 interpolated unless detected anyway
    assert passes["images"] + passes["interpolated"] == 5
    assert passes["interpolated"] + sum(passes["why"].values()) == 2
