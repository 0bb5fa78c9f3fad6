import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from closecap.errors import InputError
from closecap.io import keypoints as kp_mod
from closecap.io import read_keypoints_dir
from closecap.io.naming import match_names, natural_sorted
from closecap.io.openpose import openpose_name, write_openpose_frame
from closecap.types import FrameDetections, Person2D

FIXTURES = Path(__file__).resolve().parent / "data" / "io"


def _person(view, frame, i):
    """Person whose nose x encodes (view, frame, person) so tests can check the order."""
    k = np.zeros((23, 3))
    k[:, 2] = 0.8
    k[:, 0] = 1000 * view + 10 * frame + i
    k[:, 1] = np.arange(23)
    return Person2D(keypoints=k, score=0.9)


def _make_dir(root, folders, num_frames, people=2, layout="body25"):
    for v, name in enumerate(folders):
        n = num_frames[v] if isinstance(num_frames, list) else num_frames
        for f in range(n):
            write_openpose_frame(
                root / name / openpose_name(name, f),
                [_person(v, f, i) for i in range(people)],
                layout,
            )
    return root


def test_natural_sort():
    names = ["f_10.json", "f_2.json", "f_1.json", "F_3.json"]
    assert natural_sorted(names) == ["f_1.json", "f_2.json", "F_3.json", "f_10.json"]


def test_match_names_tolerant():
    m = match_names(["cam01", "cam02", "cam03"], ["cam02", "3", "Cam01_json"], "root")
    assert m == {"cam01": "Cam01_json", "cam02": "cam02", "cam03": "3"}
    m = match_names(["00_03", "00_12"], ["00_12_keypoints", "00_03_keypoints"], "root")
    assert m == {"00_03": "00_03_keypoints", "00_12": "00_12_keypoints"}


def test_match_names_errors_list_both_sets():
    with pytest.raises(InputError) as err:
        match_names(["cam01", "cam02"], ["cam01", "cam07"], "root")
    msg = str(err.value)
    assert "no folder for camera(s) cam02" in msg and "cam07 match no camera" in msg
    assert "cameras: cam01, cam02" in msg and "folders: cam01, cam07" in msg


def test_source_order_matching_and_values(tmp_path):
    root = _make_dir(tmp_path, ["cam02_json", "1", "cam03"], 3)
    src = read_keypoints_dir(root, ["cam01", "cam02", "cam03"])
    assert src.view_names == ("cam01", "cam02", "cam03")
    assert [v.path.name for v in src.views] == ["1", "cam02_json", "cam03"]
    assert src.num_frames == len(src) == 3
    fd = src[2]
    assert isinstance(fd, FrameDetections) and fd.frame == 2 and len(fd.views) == 3
    # folder "1" was written as view index 1, cam02_json as 0, cam03 as 2
    assert [fd.views[v][1].keypoints[0, 0] for v in range(3)] == [1021.0, 21.0, 2021.0]
    frames = list(src)
    assert [f.frame for f in frames] == [0, 1, 2]
    assert [f.frame for f in src.frames(1, 10)] == [1, 2]
    assert src.layouts_found == ({"body25"},) * 3
    assert src[-1].frame == 2
    with pytest.raises(IndexError):
        src[3]


def test_natural_frame_order(tmp_path):
    for f in (1, 2, 10):
        write_openpose_frame(tmp_path / "cam01" / f"img{f}_keypoints.json", [_person(0, f, 0)])
    src = read_keypoints_dir(tmp_path, ["cam01"])
    assert [fd.views[0][0].keypoints[0, 0] for fd in src] == [10.0, 20.0, 100.0]


def test_other_json_beside_openpose_files_is_ignored(tmp_path):
    root = _make_dir(tmp_path, ["cam01"], 2)
    (root / "cam01" / "settings.json").write_text('{"model": "x"}')
    assert read_keypoints_dir(root).num_frames == 2


def test_streams_one_frame_at_a_time(tmp_path, monkeypatch):
    root = _make_dir(tmp_path, ["a", "b"], 20)
    src = read_keypoints_dir(root)
    calls = []
    real = kp_mod.load_json
    monkeypatch.setattr(
        kp_mod, "load_json", lambda p, **kw: calls.append(Path(p).name) or real(p, **kw)
    )
    it = iter(src)
    next(it)
    assert calls == ["a_000000000000_keypoints.json", "b_000000000000_keypoints.json"]
    src[17]
    assert len(calls) == 4 and calls[-1] == "b_000000000017_keypoints.json"


def test_uneven_frame_counts(tmp_path):
    root = _make_dir(tmp_path, ["cam01", "cam02"], [5, 3])
    with pytest.raises(InputError, match=r"different frame counts \(cam01: 5, cam02: 3\)") as err:
        read_keypoints_dir(root, ["cam01", "cam02"])
    assert str(root) in str(err.value) and "allow" in err.value.fix
    src = read_keypoints_dir(root, ["cam01", "cam02"], allow_uneven=True)
    assert src.num_frames == 5 and src.frame_counts == (5, 3)
    assert len(src[4].views[0]) == 2 and src[4].views[1] == ()


def test_uneven_views_align_by_frame_number(tmp_path):
    root = _make_dir(tmp_path, ["cam01", "cam02"], 4)
    (root / "cam02" / openpose_name("cam02", 1)).unlink()  # e.g. a frame that failed to decode
    src = read_keypoints_dir(root, allow_uneven=True)
    assert src.num_frames == 4 and src.frame_numbers == (0, 1, 2, 3)
    assert [len(src[f].views[1]) for f in range(4)] == [2, 0, 2, 2]
    assert src[2].views[1][0].keypoints[0, 0] == 1020.0  # view 1, frame 2: not shifted


def test_uneven_views_without_numbers_pad_at_end(tmp_path):
    for v, names in enumerate([["a", "b", "c"], ["x", "y"]]):
        for f, n in enumerate(names):
            write_openpose_frame(tmp_path / f"v{v}" / f"{n}.json", [_person(v, f, 0)])
    src = read_keypoints_dir(tmp_path, allow_uneven=True)
    assert src.num_frames == 3 and src.frame_numbers is None
    assert [len(fd.views[1]) for fd in src] == [1, 1, 0]


def test_camera_without_folder_and_folder_without_camera(tmp_path):
    root = _make_dir(tmp_path, ["cam01", "cam02"], 1)
    with pytest.raises(InputError, match="no view folder for camera"):
        read_keypoints_dir(root, ["cam01", "cam02", "cam03"])
    with pytest.raises(InputError, match="cam02 match no camera"):
        read_keypoints_dir(root, ["cam01"])


def test_empty_folder(tmp_path):
    with pytest.raises(InputError, match="no keypoint files found") as err:
        read_keypoints_dir(tmp_path)
    assert str(tmp_path) in str(err.value)
    (tmp_path / "cam01").mkdir()
    with pytest.raises(InputError, match="no keypoint files found"):
        read_keypoints_dir(tmp_path, ["cam01"])
    with pytest.raises(InputError, match="not found"):
        read_keypoints_dir(tmp_path / "nope")


def test_malformed_file_inside_source_names_it(tmp_path):
    root = _make_dir(tmp_path, ["cam01"], 3)
    bad = root / "cam01" / openpose_name("cam01", 1)
    bad.write_text("{not json")
    src = read_keypoints_dir(root)
    src[0]
    with pytest.raises(InputError, match="malformed JSON") as err:
        src[1]
    assert str(bad) in str(err.value)


def test_alphapose_and_coco_results_views(tmp_path):
    (tmp_path / "cam01").mkdir()
    shutil.copy(FIXTURES / "alphapose-results.json", tmp_path / "cam01")
    (tmp_path / "cam02_alphapose").mkdir()
    data = json.loads((FIXTURES / "alphapose-results.json").read_text())
    for e in data:  # second view: same people shifted by 5 px
        e["keypoints"] = [v + 5 if i % 3 == 0 else v for i, v in enumerate(e["keypoints"])]
    (tmp_path / "cam02_alphapose" / "alphapose-results.json").write_text(json.dumps(data))
    src = read_keypoints_dir(tmp_path, ["cam01", "cam02"])
    assert [v.format for v in src.views] == ["alphapose", "alphapose"]
    assert src.num_frames == 2
    fd = src[0]  # frame_2.jpg: two people
    assert [len(v) for v in fd.views] == [2, 2]
    np.testing.assert_allclose(fd.views[1][0].keypoints[:, 0] - fd.views[0][0].keypoints[:, 0], 5)
    assert src.layouts_found[0] == {"halpe26"}


def test_results_files_at_root(tmp_path):
    shutil.copy(FIXTURES / "coco_results.json", tmp_path / "cam01.json")
    shutil.copy(FIXTURES / "coco_results.json", tmp_path / "cam02.json")
    src = read_keypoints_dir(tmp_path, ["cam02", "cam01"])
    assert src.view_names == ("cam02", "cam01") and src.num_frames == 2
    assert [v.format for v in src.views] == ["coco", "coco"]
    assert src[1].views[0][0].score == 0.91


def test_single_view_files_in_root(tmp_path):
    for f in range(2):
        write_openpose_frame(tmp_path / openpose_name("v", f), [_person(0, f, 0)])
    src = read_keypoints_dir(tmp_path)
    assert src.view_names == (tmp_path.name,) and src.num_frames == 2


def test_forced_layout(tmp_path):
    root = _make_dir(tmp_path, ["cam01"], 1, layout="coco17")
    assert read_keypoints_dir(root, layout="coco17")[0].views[0][0].keypoints.shape == (23, 3)
    with pytest.raises(InputError, match="needs 75"):
        read_keypoints_dir(root, layout="body25")[0]


@pytest.mark.needs_data
def test_real_panoptic_skeletons_through_openpose_files(tmp_path):
    """Project real Panoptic 3D skeletons into 3 HD cameras, write BODY_25 OpenPose folders
    with loosely named views, read them back by camera name and triangulate: the 3D joints
    come back to well under a millimetre (layouts, matching and frame order are all right)."""
    data = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "panoptic"
    calib = data / "160906_band1" / "calibration_160906_band1.json"
    files = sorted((data / "160906_band1" / "hdPose3d_stage1_coco19").glob("*.json"))[:3]
    if not calib.is_file() or not files:
        pytest.skip("Panoptic band1 not available")
    from closecap.calib import read_calibration
    from closecap.cameras import Rig, project
    from closecap.io.layouts import convert, to_coco23

    names = ["00_00", "00_03", "00_12"]
    cams = read_calibration(calib, names)
    folders = ["hd_00_00", "00_03_json", "00_12"]
    truth = []
    for f, path in enumerate(files):
        bodies = json.loads(path.read_text())["bodies"]
        joints = np.stack([np.asarray(b["joints19"], float).reshape(19, 4) for b in bodies])
        joints[..., :3] /= 100.0  # cm -> m
        truth.append(to_coco23(joints, "panoptic19"))
        for cam, folder in zip(cams, folders, strict=True):
            px = project(cam, joints[..., :3])
            kps2d = np.concatenate([px, joints[..., 3:]], -1)  # (P, 19, 3)
            body25 = convert(kps2d, "panoptic19", "body25")
            people = [Person2D(keypoints=to_coco23(k, "body25")) for k in body25]
            write_openpose_frame(
                tmp_path / folder / f"{folder}_{168 + f}_keypoints.json", people, "body25"
            )
    src = read_keypoints_dir(tmp_path, names)
    assert src.num_frames == 3 and [v.path.name for v in src.views] == folders
    rig = Rig(cams)
    for fd, gt in zip(src, truth, strict=True):
        for p in range(gt.shape[0]):
            pts = np.stack([fd.views[v][p].keypoints for v in range(3)])  # (V, 23, 3)
            X = rig.triangulate(pts)[0]
            ok = gt[p, :, 3] > 0.1
            assert ok.sum() >= 10
            np.testing.assert_allclose(X[ok, :3], gt[p, ok, :3], atol=1e-4)
