"""The detect runner and CLI on small synthetic videos with a stand-in detector (no model)."""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np
import pytest

from closecap.cli import main
from closecap.detect import create_detector
from closecap.detect.runner import detect_sequence, detect_views, frame_path
from closecap.errors import InputError, MissingExtraError
from closecap.io.openpose import read_openpose_frame
from closecap.keypoints import NUM_KEYPOINTS
from closecap.types import Person2D


def _video(path, n, size=(64, 48)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, size)
    assert w.isOpened()
    for i in range(n):
        img = np.full((size[1], size[0], 3), 40, np.uint8)
        cv2.putText(img, str(i), (5, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (255, 255, 255), 2)
        img[:, :, 2] = i * 20  # frame index in the red channel, kept by MJPG roughly
        w.write(img)
    w.release()
    return path


class FakeDetector:
    """One person on even frames (by the red level), nobody on odd ones."""

    name = "fake"

    def __init__(self):
        self.calls = 0

    def detect(self, image):
        self.calls += 1
        frame = int(round(float(image[..., 2].mean()) / 20))
        if frame % 2:
            return []
        kp = np.zeros((NUM_KEYPOINTS, 3))
        kp[:17, 0] = np.arange(17) + frame
        kp[:17, 1] = 10.0
        kp[:17, 2] = 0.9
        return [Person2D(keypoints=kp, box=np.array([1.0, 2, 30, 40]), score=0.8)]


@pytest.fixture
def views(tmp_path):
    d = tmp_path / "videos"
    d.mkdir()
    return [_video(d / "cam01.avi", 6), _video(d / "cam02.avi", 6)]


def test_writes_one_openpose_file_per_view_and_frame(tmp_path, views):
    out = tmp_path / "out"
    det = FakeDetector()
    summary = detect_views(views, det, out, progress=False)
    assert summary.written == 12 and det.calls == 12
    for view in ("cam01", "cam02"):
        for f in range(6):
            path = frame_path(out, view, f)
            assert path.is_file()
            doc = json.loads(path.read_text())
            people = read_openpose_frame(path)
            if f % 2:
                assert doc["people"] == [] and people == ()
            else:
                (entry,) = doc["people"]
                assert len(entry["pose_keypoints_2d"]) == 51  # COCO-17
                assert entry["closecap_box"] == [1.0, 2.0, 30.0, 40.0]
                assert entry["closecap_score"] == pytest.approx(0.8)
                (p,) = people
                np.testing.assert_allclose(p.keypoints[:17, 0], np.arange(17) + f)
                np.testing.assert_allclose(p.keypoints[:17, 2], 0.9)
    info = json.loads((out / "detect_info.json").read_text())
    assert info["views"] == ["cam01", "cam02"] and info["num_frames"] == 6
    assert "| cam01 | 6 | 6 |" in summary.table()


def test_rerun_skips_written_frames_and_resumes(tmp_path, views):
    out = tmp_path / "out"
    detect_views(views, FakeDetector(), out, progress=False)
    marker = frame_path(out, "cam01", 2)
    marker.write_text('{"version": 1.3, "people": []}')  # a user edit must survive a rerun
    det = FakeDetector()
    summary = detect_views(views, det, out, progress=False)
    assert det.calls == 0 and summary.written == 0
    assert summary.views[0].skipped == 6
    assert json.loads(marker.read_text())["people"] == []
    # Delete two frames: only those are redone.
    frame_path(out, "cam02", 3).unlink()
    frame_path(out, "cam02", 5).unlink()
    det = FakeDetector()
    detect_views(views, det, out, progress=False)
    assert det.calls == 2


def test_killed_run_leaves_only_complete_files(tmp_path, views, monkeypatch):
    out = tmp_path / "out"

    class Dies(FakeDetector):
        def detect(self, image):
            if self.calls == 3:
                raise KeyboardInterrupt
            return super().detect(image)

    with pytest.raises(KeyboardInterrupt):
        detect_views(views, Dies(), out, progress=False)
    files = sorted((out / "cam01").glob("*.json"))
    assert len(files) == 3
    for f in files:
        json.loads(f.read_text())  # complete JSON
    (out / "cam01" / ".tmp-leftover.json.123").write_text("{half")
    det = FakeDetector()
    detect_views(views, det, out, progress=False)
    assert det.calls == 12 - 3
    assert not list((out / "cam01").glob(".tmp-*"))  # stale temporaries cleaned


def test_different_frame_counts(tmp_path):
    d = tmp_path / "v"
    d.mkdir()
    a, b = _video(d / "cam01.avi", 6), _video(d / "cam02.avi", 4)
    with pytest.raises(InputError, match="different frame counts"):
        detect_views([a, b], FakeDetector(), tmp_path / "out", progress=False)
    summary = detect_views(
        [a, b], FakeDetector(), tmp_path / "out", allow_truncate=True, progress=False
    )
    assert [v.written for v in summary.views] == [4, 4]


def test_unreadable_and_truncated_videos(tmp_path, views):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00" * 1000)
    with pytest.raises(InputError):
        detect_views([junk], FakeDetector(), tmp_path / "out", progress=False)
    cut = tmp_path / "cut.avi"
    data = views[0].read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    with pytest.raises(InputError):
        detect_views([cut], FakeDetector(), tmp_path / "out2", progress=False)
    assert not (tmp_path / "out2").exists() or not list((tmp_path / "out2").rglob("*.json"))


def test_detect_sequence_yields_frame_detections(views):
    frames = list(detect_sequence(views, FakeDetector()))
    assert [f.frame for f in frames] == list(range(6))
    assert all(len(f.views) == 2 for f in frames)
    assert [len(f.views[0]) for f in frames] == [1, 0, 1, 0, 1, 0]


def test_cli_errors_are_one_line_exit_2(tmp_path, capsys):
    assert main(["detect", "--videos", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("closecap: error:") and len(err.strip().splitlines()) == 1
    assert main(["detect", "--out", str(tmp_path / "o")]) == 2
    assert "--videos" in capsys.readouterr().err


def test_missing_extra_names_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails
    with pytest.raises(MissingExtraError, match=r"pip install 'closecap\[detect\]'"):
        create_detector("onnx")
    monkeypatch.setitem(sys.modules, "ultralytics", None)
    with pytest.raises(MissingExtraError, match=r"closecap\[detect-torch\]"):
        create_detector("torch")


def test_missing_weights_names_export(tmp_path, monkeypatch):
    from closecap.detect import weights

    monkeypatch.setenv("CLOSECAP_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("CLOSECAP_YOLO_WEIGHTS", raising=False)
    monkeypatch.setattr(weights, "_installed_package_weights", lambda: None)
    with pytest.raises(InputError, match="closecap detect export"):
        weights.find_weights()
    with pytest.raises(InputError, match="not found"):
        weights.find_weights(tmp_path / "nope.pt")
    monkeypatch.setenv("CLOSECAP_YOLO_WEIGHTS", str(tmp_path / "gone.pt"))
    with pytest.raises(InputError, match="CLOSECAP_YOLO_WEIGHTS"):
        weights.find_weights()


def test_image_folders_and_an_undecodable_image(tmp_path):
    root = tmp_path / "images"
    for view in ("cam01", "cam02"):
        (root / view).mkdir(parents=True)
        for i in range(3):
            img = np.full((48, 64, 3), 40, np.uint8)
            img[:, :, 2] = i * 20
            cv2.imwrite(str(root / view / f"img{i + 1}.png"), img)  # natural order: img1..img3
    (root / "cam02" / "img2.png").write_bytes(b"broken")
    out = tmp_path / "out"
    assert (
        main(
            [
                "detect",
                "--images",
                str(root),
                "--out",
                str(out),
                "--no-progress",
                "--backend",
                "onnx",
                "--detector",
                str(tmp_path / "none.onnx"),
            ]
        )
        == 2
    )
    summary = detect_views([root / "cam01", root / "cam02"], FakeDetector(), out, progress=False)
    assert [v.written for v in summary.views] == [3, 2]
    assert summary.views[1].failed == 1
    assert not frame_path(out, "cam02", 1).exists()  # retried by the next run, not faked empty
    assert len(read_openpose_frame(frame_path(out, "cam02", 2))) == 1


def test_rerun_with_other_settings_warns(tmp_path, views, caplog):
    out = tmp_path / "out"
    detect_views(views, FakeDetector(), out, progress=False, info={"conf": 0.25})
    caplog.clear()
    detect_views(views, FakeDetector(), out, progress=False, info={"conf": 0.5})
    assert "conf: 0.25 -> 0.5" in caplog.text
    caplog.clear()
    detect_views(views, FakeDetector(), out, progress=False, info={"conf": 0.5})
    assert "other settings" not in caplog.text


def test_frame_subset(tmp_path, views):
    out = tmp_path / "out"
    det = FakeDetector()
    summary = detect_views(views, det, out, progress=False, frames=range(2, 4))
    assert det.calls == 4 and [v.frames for v in summary.views] == [2, 2]
    assert sorted(p.name for p in (out / "cam01").glob("*.json")) == [
        "cam01_000000000002_keypoints.json",
        "cam01_000000000003_keypoints.json",
    ]
    summary = detect_views(views, FakeDetector(), out, progress=False, frames=[5, 99])
    assert summary.written == 2  # frame 99 is past the end


def test_cli_frame_range_is_checked(tmp_path, views, capsys):
    assert (
        main(["detect", "--videos", str(views[0]), "--out", str(tmp_path / "o"), "--frames", "5:2"])
        == 2
    )
    assert "START:STOP" in capsys.readouterr().err


def test_write_errors_surface(tmp_path, views, monkeypatch):
    from closecap.detect import runner

    calls = []

    def failing(path, people, layout):
        calls.append(path)
        if len(calls) == 2:
            raise InputError("disk full", path=path, fix="free space")

    monkeypatch.setattr(runner, "write_openpose_frame", failing)
    with pytest.raises(InputError, match="disk full"):
        detect_views(views, FakeDetector(), tmp_path / "out", progress=False)
    assert len(calls) < 12  # stopped early, not after every frame of every view
