"""Windows of the full pass around groups of people (closecap.detect.regions) and the
stream's windows mode (closecap.detect.stream, ``StreamConfig(windows=True)``)."""

from __future__ import annotations

import numpy as np
import pytest

from closecap.detect import StreamConfig, StreamDetector
from closecap.detect.geometry import (
    box_iou,
    input_size_for,
    letterbox_geometry,
    letterbox_image,
)
from closecap.detect.regions import (
    Window,
    at_inner_edge,
    cut_window,
    group_boxes,
    grow_box,
    place_window,
    plan_windows,
    window_size,
)
from closecap.keypoints import NUM_KEYPOINTS
from closecap.types import Person2D


def _person(box, score=0.9) -> Person2D:
    b = np.asarray(box, float)
    kp = np.zeros((NUM_KEYPOINTS, 3))
    kp[:17, 0] = np.linspace(b[0], b[2], 17)
    kp[:17, 1] = np.linspace(b[1], b[3], 17)
    kp[:17, 2] = 0.9
    return Person2D(keypoints=kp, box=b, score=score)


# ---- geometry ----------------------------------------------------------------------------
def test_grow_box_adds_a_share_of_the_height_and_the_motion():
    g = grow_box(np.array([100.0, 100, 150, 300]), 0.1, np.array([5.0, -3, 5, -3]))
    np.testing.assert_allclose(g, [75, 77, 175, 323])


def test_window_size_rounds_up_to_the_step_within_the_limit():
    assert window_size(np.array([0.0, 0, 65, 100]), 64, (384, 640)) == (128, 128)
    assert window_size(np.array([0.0, 0, 10, 10]), 32, (384, 640)) == (64, 64)
    assert window_size(np.array([0.0, 0, 900, 900]), 64, (384, 640)) == (384, 640)


def test_people_in_contact_share_a_window_people_apart_do_not():
    touching = [np.array([100.0, 100, 160, 300]), np.array([150.0, 110, 210, 310])]
    ((union, members),) = group_boxes(touching, 32, (640, 480))
    assert members == (0, 1)
    np.testing.assert_allclose(union, [100, 100, 210, 310])
    apart = [np.array([0.0, 100, 60, 300]), np.array([500.0, 100, 560, 300])]
    assert [m for _, m in group_boxes(apart, 32, (640, 480))] == [(0,), (1,)]
    # near enough that one window costs no more pixels than two: merged
    near = [np.array([0.0, 0, 60, 200]), np.array([68.0, 0, 128, 200])]
    assert [m for _, m in group_boxes(near, 64, (640, 480))] == [(0, 1)]


def test_place_window_centres_and_stays_inside_the_image():
    assert place_window(np.array([100.0, 100, 164, 164]), (128, 128), (640, 480)) == (68, 68)
    assert place_window(np.array([0.0, 0, 20, 20]), (128, 128), (640, 480)) == (0, 0)
    assert place_window(np.array([620.0, 460, 640, 480]), (128, 128), (640, 480)) == (512, 352)
    # wider than the scaled image: centred like the letterbox's padding
    assert place_window(np.array([0.0, 0, 363, 600]), (384, 640), (363, 640))[0] == -10


def test_a_window_at_the_full_scale_holds_the_letterbox_pixels():
    rng = np.random.default_rng(0)
    img = cv2_blur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
    size = input_size_for((640, 480), 320)  # scale 0.5
    lb = letterbox_geometry((640, 480), size)
    full = letterbox_image(img, lb)
    (win,) = plan_windows([np.array([200.0, 100, 400, 400])], (640, 480), lb.scale, size, 32)
    assert win.scale == pytest.approx(lb.scale)
    got = cut_window(img, win).astype(int)
    x0, y0 = win.x0 + lb.pad_x, win.y0 + lb.pad_y
    want = full[y0 : y0 + win.size[1], x0 : x0 + win.size[0]].astype(int)
    assert np.median(np.abs(got - want)) <= 2
    # pixel for pixel on a sharp image too: the window samples the pixel centres the
    # letterbox's cv2.resize samples (they were half an input pixel apart: 1 image pixel)
    sharp = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    full = letterbox_image(sharp, lb)[y0 : y0 + win.size[1], x0 : x0 + win.size[0]]
    assert np.abs(cut_window(sharp, win).astype(int) - full.astype(int)).max() <= 1
    # image pixels <-> window input pixels
    crop = win.crop((640, 480))
    np.testing.assert_allclose(
        crop.to_image(crop.to_input(np.array([[300.0, 250.0]]))), [[300, 250]]
    )


def cv2_blur(img):
    import cv2  # only for this test's smooth image

    return cv2.GaussianBlur(img, (9, 9), 3)


def test_tall_people_get_a_smaller_window_scale():
    boxes = [np.array([100.0, 100, 300, 1000])]
    (same,) = plan_windows(boxes, (1088, 1920), 1 / 3, (384, 640), 32)
    (capped,) = plan_windows(
        boxes, (1088, 1920), 1 / 3, (384, 640), 32, heights=[900.0], max_height=150
    )
    assert same.scale == pytest.approx(1 / 3)
    assert capped.scale == pytest.approx(150 / 900)
    assert capped.size[0] * capped.size[1] < same.size[0] * same.size[1]


def test_at_inner_edge_ignores_the_edges_at_the_image_border():
    win = Window(x0=0, y0=100, size=(128, 128), scale=1.0, members=(0,))
    assert at_inner_edge(np.array([10.0, 150, 127, 200]), win, (640, 480))  # right edge
    assert at_inner_edge(np.array([10.0, 101, 50, 200]), win, (640, 480))  # top edge
    assert not at_inner_edge(np.array([0.0, 150, 50, 200]), win, (640, 480))  # image border
    assert not at_inner_edge(np.array([10.0, 150, 100, 200]), win, (640, 480))


# ---- the stream in windows mode, with a stand-in model -----------------------------------
class _Model:
    def __init__(self, size):
        self.size = size


class FakeBase:
    """Knows the people of each image (by its value): a full pass finds all of them, a
    window the ones whose box centre lies in its region (their whole box, as a model
    would see a person cut by the window's edge only in part)."""

    name = "fake-onnx"

    def __init__(self, truth):
        self.truth = truth  # {image value: [(box, score)]}
        self.full_calls = 0
        self.window_sizes: list[tuple[int, int]] = []

    def _people(self, image):
        return [_person(b, s) for b, s in self.truth[int(image[0, 0, 0])]]

    def detect_batch(self, images, flip=False):
        self.full_calls += len(images)
        return [self._people(img) for img in images]

    def model_for(self, size):
        return _Model(input_size_for(size, 640))

    def model_at(self, size):
        return _Model(size)

    def infer(self, model, batch, maps, flip=False):
        out = []
        for crop in maps:
            self.window_sizes.append(crop.dst_size)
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
    cfg = {"every": 10, "windows": True, "window_step": 32, **cfg}
    return base, StreamDetector(base, StreamConfig(**cfg))


def _step(base, det, frame, value):
    img = np.full((960, 1280, 3), value, np.uint8)
    base.current = base._people(img)
    return det.detect_stream(frame, [0], [img])[0]


A = ([300, 300, 400, 700], 0.9)
B = ([380, 310, 480, 700], 0.9)  # in contact with A
C = ([1000, 300, 1100, 700], 0.9)  # apart


def test_full_pass_every_n_frames_and_one_window_for_people_in_contact():
    base, det = _stream({1: [A, B]}, every=4)
    for f in range(9):
        assert len(_step(base, det, f, 1)) == 2
    assert base.full_calls == 3  # frames 0, 4, 8
    assert det.counts.windows == 6 and det.counts.lost == 0  # one window per frame
    w, h = base.window_sizes[0]
    assert w * h < 0.35 * 640 * 480  # of the full pass's input pixels


def test_people_apart_get_a_window_each():
    base, det = _stream({1: [A, C]})
    _step(base, det, 0, 1)
    assert len(_step(base, det, 1, 1)) == 2
    assert det.counts.windows == 2 and base.full_calls == 1


def test_a_person_lost_or_fading_or_leaving_the_window_gets_a_full_pass_at_once():
    base, det = _stream({1: [A, C], 2: [A]})
    _step(base, det, 0, 1)
    assert len(_step(base, det, 1, 2)) == 1  # C left: full pass in the same frame
    assert base.full_calls == 2 and det.counts.why == {"missing": 1}

    faded = ([300, 300, 400, 700], 0.4)  # 0.4 < 0.6 x 0.9
    base, det = _stream({1: [A], 2: [faded]})
    _step(base, det, 0, 1)
    _step(base, det, 1, 2)
    assert base.full_calls == 2 and det.counts.why == {"score": 1}

    jumped = ([310, 300, 480, 700], 0.9)  # much wider at once: reaches the window's edge
    base, det = _stream({1: [A], 2: [jumped]})
    _step(base, det, 0, 1)
    _step(base, det, 1, 2)
    assert base.full_calls == 2 and det.counts.why == {"edge": 1}


def test_a_new_person_inside_a_window_is_kept():
    base, det = _stream({1: [A], 2: [A, ([360, 400, 420, 650], 0.8)]})
    _step(base, det, 0, 1)
    assert len(_step(base, det, 1, 2)) == 2
    assert base.full_calls == 1


def test_a_moving_person_is_followed_by_its_window():
    truth = {v: [([300 + 20 * v, 300, 400 + 20 * v, 700], 0.9)] for v in range(15)}
    base, det = _stream(truth, every=100)
    for f in range(15):
        (p,) = _step(base, det, f, f)
        assert box_iou(p.box, np.array([truth[f][0][0]], float))[0] > 0.99
    assert base.full_calls == 1


def test_a_view_with_nobody_waits_for_its_next_full_pass():
    base, det = _stream({0: [], 1: [A]}, every=3)
    assert _step(base, det, 0, 0) == []
    assert _step(base, det, 1, 1) == []  # nobody to follow: no window, no full pass
    assert _step(base, det, 2, 1) == []
    assert len(_step(base, det, 3, 1)) == 1  # found by the next full pass
    assert base.full_calls == 2 and det.counts.windows == 0


def test_windows_config_is_checked():
    with pytest.raises(ValueError, match="two modes"):
        StreamConfig(crops=True, windows=True)
    with pytest.raises(ValueError, match="multiple of 32"):
        StreamConfig(windows=True, window_step=48)
    assert StreamConfig(every=10, windows=True).mode == "windows"
    assert not StreamConfig(windows=True).plain


# ---- the command line ----------------------------------------------------------------------
def _args(**given):
    import argparse

    from closecap.commands.detect import add_stream_options

    p = argparse.ArgumentParser()
    add_stream_options(p)
    return p.parse_args([f"--{k.replace('_', '-')}={v}" for k, v in given.items()])


def test_detect_mode_picks_what_runs_between_full_passes():
    from closecap.commands.detect import stream_options

    assert stream_options(_args(detect_mode="windows")) == StreamConfig(every=20, windows=True)
    assert stream_options(_args(detect_mode="crops")) == StreamConfig(every=10, crops=True)
    assert stream_options(_args(detect_mode="crops", detect_every=5)) == StreamConfig(
        every=5, crops=True
    )
    got = stream_options(_args(detect_mode="windows", window_height=224))
    assert got.windows and got.window_height == 224
    assert stream_options(_args(detect_mode="full")).plain
    # from a windows config (a TOML's), --detect-mode full goes back to the full pass
    assert stream_options(_args(detect_mode="full"), StreamConfig(every=5, windows=True)).plain


def test_detect_mode_refusals_are_one_line_errors(tmp_path, capsys):
    from closecap.cli import main

    (tmp_path / "v").mkdir()
    base = ["detect", "--images", str(tmp_path / "v"), "--out", str(tmp_path / "o")]
    assert main([*base, "--detect-mode", "full", "--detect-every", "5"]) == 2
    assert "crop pass or windows" in capsys.readouterr().err
    assert main([*base, "--detect-mode", "windows", "--detector-crops"]) == 2
    err = capsys.readouterr().err
    assert "disagree" in err and "Traceback" not in err


def test_run_config_takes_the_windows_keys(tmp_path):
    import argparse

    from closecap.commands import run as run_cmd
    from closecap.commands.run import build_config

    toml = tmp_path / "job.toml"
    toml.write_text(
        "[detect]\nevery = 20\nwindows = true\nwindow_height = 256\nwindow_margin = 0.05\n"
    )
    parser = argparse.ArgumentParser()
    run_cmd.register(parser.add_subparsers())
    argv = ["run", "--videos", "v", "--calib", "c.toml", "--out", "o", "--config", str(toml)]
    cfg = build_config(parser.parse_args(argv))
    assert cfg.detect.stream() == StreamConfig(
        every=20, windows=True, window_height=256, window_margin=0.05
    )
    cfg = build_config(parser.parse_args([*argv, "--detect-mode", "full"]))
    assert cfg.detect.stream().plain


def test_runner_records_the_windows_and_why(tmp_path):
    import json

    import cv2

    from closecap.detect.runner import detect_views

    d = tmp_path / "imgs" / "cam01"
    d.mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(d / f"{i:06d}.png"), np.full((960, 1280, 3), 1, np.uint8))
    base, det = _stream({1: [A, C]})
    base.current = base._people(np.full((2, 2, 3), 1, np.uint8))
    detect_views([d], det, tmp_path / "out", progress=False)
    passes = json.loads((tmp_path / "out" / "detect_info.json").read_text())["passes"]
    assert passes["full"] == 1 and passes["windows"] == 4 and passes["why"] == {}
    assert passes["window_pixels"] > 0


# ---- the real model ----------------------------------------------------------------------
@pytest.mark.slow
def test_real_windows_find_the_people_of_the_full_pass():
    from pathlib import Path

    from closecap.detect import create_detector
    from closecap.detect.crops import COCO17_FLIP, pick_person
    from closecap.detect.weights import find_weights
    from closecap.errors import InputError
    from closecap.io.frames import open_views

    try:
        weights = find_weights()
    except InputError:
        pytest.skip("YOLO11n-pose weights not in the cache (closecap detect export)")
    demo = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "pose2sim"
    videos = sorted((demo / "Demo_MultiPerson" / "videos").glob("*.mp4"))
    if not videos:
        pytest.skip("demo videos not found")
    with open_views(videos) as r:
        frames = [r[i] for i in range(3)]
    plain = create_detector("onnx", weights)
    det = create_detector("onnx", weights, stream=StreamConfig(every=20, windows=True))
    worst = 0.0
    for i, images in enumerate(frames):
        ref = plain.detect_batch(images)
        got = det.detect_stream(i, range(4), images)
        assert [len(p) for p in got] == [len(p) for p in ref] == [3, 3, 2, 2]
        for r, g in zip(ref, got, strict=True):
            for p in g:
                q = pick_person(r, p.box, min_iou=0.5)
                assert q is not None
                # the same skeleton, up to a whole-body left/right swap (the man in cam02,
                # seen from the front or from behind: the full pass hesitates on these frames)
                d = min(
                    np.median(np.linalg.norm(q.keypoints[:17, :2] - kp[:17, :2], axis=1))
                    for kp in (p.keypoints, p.keypoints[list(COCO17_FLIP)])
                )
                worst = max(worst, d)
    assert worst < 20  # pixels of a 1920-px image: the same pixels, other context
    counts = det.counts
    assert counts.full + counts.windows >= 12 and counts.lost == 0


def test_windows_refuse_an_onnx_with_one_fixed_input():
    from closecap.errors import InputError

    base = FakeBase({})
    base.fixed_input = (384, 640)
    base.weights = "model.onnx"
    with pytest.raises(InputError, match="fixed input"):
        StreamDetector(base, StreamConfig(every=10, windows=True))
    StreamDetector(base, StreamConfig(every=10, crops=True))  # crops run at its size
