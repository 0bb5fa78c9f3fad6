import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap.errors import InputError
from closecap.io.frames import find_view_paths, open_views

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DEMO = DATA / "pose2sim" / "Demo_MultiPerson" / "videos"
PANOPTIC = DATA / "panoptic" / "demo"


def _level(i):
    return 8 * i + 4


def _video(path, n=20, fps=25.0, size=(64, 48)):
    """MJPG AVI whose frame i is flat: blue 8 (i % 30) + 4, green 8 (i // 30) + 4.

    Flat colours survive JPEG, so :func:`_index` recovers i from a decoded frame.
    """
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert w.isOpened()
    for i in range(n):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[..., 0], img[..., 1] = _level(i % 30), _level(i // 30)
        w.write(img)
    w.release()
    return path


def _index(img):
    b, g = (int(round((float(img[..., c].mean()) - 4) / 8)) for c in (0, 1))
    return b + 30 * g


def test_videos_iterate_in_order(tmp_path):
    paths = [_video(tmp_path / f"cam0{i}.avi") for i in (1, 2)]
    with open_views(paths) as r:
        assert r.names == ("cam01", "cam02") and r.num_frames == len(r) == 20
        assert r.fps == 25.0 and r.sizes == ((64, 48), (64, 48)) and r.kinds == ("video",) * 2
        seen = []
        for i, imgs in r:
            assert len(imgs) == 2 and imgs[0].shape == (48, 64, 3) and imgs[0].dtype == np.uint8
            seen.append((i, _index(imgs[0]), _index(imgs[1])))
        assert seen == [(i, i, i) for i in range(20)]


def test_random_access_and_stepping(tmp_path):
    r = open_views([_video(tmp_path / "a.avi", n=100)])
    for i in (50, 3, 99, 4, 0, 90):  # backwards (seek), short forward gaps (grab), long jumps
        assert _index(r[i][0]) == i
    assert [(i, _index(im[0])) for i, im in r.frames(10, 40, 7)] == [
        (i, i) for i in range(10, 40, 7)
    ]
    assert _index(r[-1][0]) == 99
    with pytest.raises(IndexError):
        r[100]


def test_frame_count_mismatch(tmp_path):
    a, b = _video(tmp_path / "a.avi", n=20), _video(tmp_path / "b.avi", n=15)
    with pytest.raises(InputError, match=r"different frame counts \(a: 20, b: 15\)") as err:
        open_views([a, b])
    assert "allow_truncate" in err.value.fix
    r = open_views([a, b], allow_truncate=True)
    assert r.num_frames == 15 and r.frame_counts == (20, 15)


def test_fps_mismatch(tmp_path):
    a, b = _video(tmp_path / "a.avi", fps=25), _video(tmp_path / "b.avi", fps=30)
    with pytest.raises(InputError, match=r"different frame rates \(a: 25, b: 30\)"):
        open_views([a, b])
    assert open_views([a, b], allow_fps_mismatch=True).num_frames == 20


def test_unreadable_video(tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"\x00" * 1000)
    with pytest.raises(InputError, match="cannot open video") as err:
        open_views([bad])
    assert str(bad) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(InputError, match="not found"):
        open_views([tmp_path / "missing.mp4"])


def _truncated(tmp_path, n=30):
    p = _video(tmp_path / "full.avi", n=n)
    data = p.read_bytes()
    t = tmp_path / "cut.avi"
    t.write_bytes(data[: _jpeg_starts(data)[n // 2]])  # n // 2 frames left; the header says n
    return t


def _jpeg_starts(data):
    return [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xD8]


def test_truncated_video_raises_while_reading(tmp_path):
    t = _truncated(tmp_path)
    r = open_views([t])
    assert r.num_frames == 30
    with pytest.raises(InputError, match="video ends after") as err:
        for _ in r:
            pass
    assert str(t) in str(err.value)


def test_truncated_video_checked_at_open(tmp_path):
    t = _truncated(tmp_path)
    with pytest.raises(InputError, match="truncated or damaged"):
        open_views([t], check_end=True)
    r = open_views([t], check_end=True, allow_truncate=True)
    assert r.num_frames == 15
    assert [_index(im[0]) for _, im in r] == list(range(15))


def test_truncated_video_allowed_gives_none(tmp_path, caplog):
    r = open_views([_truncated(tmp_path)], allow_truncate=True)
    with caplog.at_level(logging.WARNING):
        imgs = [im[0] for _, im in r]
    assert [_index(im) for im in imgs[:15]] == list(range(15))
    assert imgs[15:] == [None] * 15
    assert "no frames decode" in caplog.text


def test_corrupted_frame_yields_none_and_continues(tmp_path, caplog):
    p = _video(tmp_path / "c.avi", n=20)
    data = bytearray(p.read_bytes())
    soi = _jpeg_starts(data)
    data[soi[10] : soi[11] - 8] = b"\x00" * (soi[11] - 8 - soi[10])  # wipe frame 10's JPEG
    p.write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING):
        out = [(i, None if im[0] is None else _index(im[0])) for i, im in open_views([p])]
    assert out == [(i, None if i == 10 else i) for i in range(20)]
    assert "frame 10 could not be decoded" in caplog.text


def _images(folder, idx, size=(40, 30)):
    folder.mkdir(parents=True)
    for i in idx:
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[..., :2] = _level(i % 30), _level(i // 30)
        cv2.imwrite(str(folder / f"img_{i}.png"), img)
    return folder


def test_image_folders_natural_order_and_corrupt_image(tmp_path, caplog):
    a = _images(tmp_path / "cam01", [1, 2, 10, 3])
    b = _images(tmp_path / "cam02", [5, 6, 7, 8])
    (b / "img_7.png").write_bytes(b"not a png")
    r = open_views([a, b], fps=30)
    assert r.kinds == ("images", "images") and r.fps == 30.0 and r.sizes == ((40, 30),) * 2
    with caplog.at_level(logging.WARNING):
        got = [(_index(im[0]), None if im[1] is None else _index(im[1])) for _, im in r]
    assert got == [(1, 5), (2, 6), (3, None), (10, 8)]
    assert "img_7.png" in caplog.text


def test_empty_image_folder(tmp_path):
    (tmp_path / "cam01").mkdir()
    with pytest.raises(InputError, match="holds no images"):
        open_views([tmp_path / "cam01"])
    with pytest.raises(InputError, match="no input views"):
        open_views([])


def test_find_view_paths(tmp_path):
    _video(tmp_path / "cam02.avi", n=3)
    _video(tmp_path / "cam01.avi", n=3)
    _images(tmp_path / "cam03_images", [0])
    (tmp_path / "notes.txt").write_text("x")
    names, paths = find_view_paths(tmp_path, ["cam01", "cam02", "cam03"])
    assert names == ["cam01", "cam02", "cam03"]
    assert [p.name for p in paths] == ["cam01.avi", "cam02.avi", "cam03_images"]
    with pytest.raises(InputError, match="no video or image folder for camera"):
        find_view_paths(tmp_path, ["cam01", "cam02", "cam03", "cam04"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no videos or image folders found"):
        find_view_paths(tmp_path / "empty")


@pytest.mark.needs_data
def test_pose2sim_demo_videos_are_portrait():
    paths = sorted(DEMO.glob("*.mp4")) if DEMO.is_dir() else []
    if len(paths) != 4:
        pytest.skip("Pose2Sim demo videos not available")
    with open_views(paths) as r:
        assert r.names == ("cam01", "cam02", "cam03", "cam04")
        assert r.num_frames == 100 and r.fps == 60.0
        assert r.sizes == ((1088, 1920),) * 4  # width 1088, height 1920: portrait
        i, imgs = next(iter(r))
        assert i == 0 and all(im.shape == (1920, 1088, 3) for im in imgs)
        first = imgs[0].copy()
        _, second = next(r.frames(1, 2))
        assert not np.array_equal(first, second[0])
        assert np.array_equal(r[0][0], first)  # seeking back gives the same frame


@pytest.mark.needs_data
def test_panoptic_demo_image_folders():
    if not (PANOPTIC / "camera_parameters.json").is_file():
        pytest.skip("Panoptic demo not available")
    cams = [
        c["name"] for c in json.loads((PANOPTIC / "camera_parameters.json").read_text())["cameras"]
    ]
    names, paths = find_view_paths(PANOPTIC)
    assert names == ["00_03", "00_06", "00_12", "00_13", "00_23"]
    assert set(names) <= set(cams)
    with open_views(paths, names) as r:
        assert r.num_frames == 5 and r.fps is None and r.sizes == ((1920, 1080),) * 5
        assert [p.name for p in r._views[0].files][:2] == [
            "00_03_00004500.jpg",
            "00_03_00005514.jpg",
        ]
        imgs = r[4]
        assert all(im is not None and im.shape == (1080, 1920, 3) for im in imgs)
