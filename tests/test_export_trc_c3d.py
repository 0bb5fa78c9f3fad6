"""TRC and C3D exports: Pose2Sim's header and marker names, Y up, round trips within 1e-6."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from closecap.eval.groundtruth import read_trc, read_trc_gt
from closecap.export.c3d import write_c3d
from closecap.export.trc import ZUP_TO_YUP, trc_markers, trc_rotation, write_trc
from closecap.io.joint_maps import POSE2SIM_BODY25, POSE2SIM_HALPE26

BODY25_MARKERS = [
    "CHip",
    "RHip",
    "RKnee",
    "RAnkle",
    "RBigToe",
    "RSmallToe",
    "RHeel",
    "LHip",
    "LKnee",
    "LAnkle",
    "LBigToe",
    "LSmallToe",
    "LHeel",
    "Neck",
    "Nose",
    "RShoulder",
    "RElbow",
    "RWrist",
    "LShoulder",
    "LElbow",
    "LWrist",
]  # fmt: skip  (Pose2Sim skeletons.py BODY_25, RenderTree order)


def _keypoints(T: int = 10, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    k = rng.normal(0.0, 0.4, (T, 23, 3)) + np.array([1.0, -2.0, 1.0])
    k[2, 5] = np.nan  # one joint missing
    k[4] = np.nan  # person absent in one frame
    return k


def test_trc_header_is_pose2sims(tmp_path):
    path = write_trc(tmp_path / "person_3.trc", np.arange(7, 17), _keypoints(), 25.0)
    lines = path.read_text().split("\n")
    assert lines[0] == "PathFileType\t4\t(X/Y/Z)\tperson_3.trc"
    assert lines[1] == (
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
        "OrigDataStartFrame\tOrigNumFrames"
    )
    assert lines[2].split("\t") == ["25", "25", "10", "21", "m", "25", "7", "10"]
    assert lines[3] == "Frame#\tTime\t" + "\t\t\t".join(BODY25_MARKERS) + "\t\t\t"
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"]
    row = lines[5].split("\t")
    assert row[0] == "7" and float(row[1]) == pytest.approx(7 / 25.0)
    assert len(row) == 2 + 3 * 21
    absent = lines[5 + 4].split("\t")
    assert absent[0] == "11" and all(v == "" for v in absent[2:])  # missing = empty fields


def test_trc_round_trip_values_rate_names(tmp_path):
    k = _keypoints()
    frames = np.arange(100, 110)
    R = trc_rotation(np.array([0.0, 0.0, 1.0]))
    path = write_trc(tmp_path / "p.trc", frames, k, 60.0, R)
    back = read_trc(path)
    assert list(back.names) == BODY25_MARKERS
    assert back.rate == 60.0
    np.testing.assert_array_equal(back.frames, frames)
    np.testing.assert_allclose(back.times, frames / 60.0, atol=1e-6)
    names, markers = trc_markers(k)
    expect = markers @ R.T
    np.testing.assert_array_equal(np.isnan(back.markers), np.isnan(expect))
    np.testing.assert_allclose(back.markers, expect, atol=1e-6, equal_nan=True)
    # Read back as ground truth: undoing Pose2Sim's zup2yup gives the world COCO23 joints.
    gt = read_trc_gt(path)
    assert gt.space == "coco23" and gt.fps == 60.0
    kp = gt.keypoints[:, 0]
    have = [i for i in range(23) if i not in (1, 2, 3, 4)]  # Pose2Sim has no eyes / ears
    np.testing.assert_allclose(kp[:, have], k[:, have], atol=1e-6, equal_nan=True)
    assert np.isnan(kp[:, 1:5]).all()


def test_trc_axes_y_up():
    # Pose2Sim's zup2yup: TRC (X, Y, Z) = world (y, z, x); up (+Z world) becomes +Y.
    np.testing.assert_allclose(trc_rotation([0, 0, 1]), ZUP_TO_YUP, atol=1e-12)
    np.testing.assert_allclose(ZUP_TO_YUP @ [0.1, 0.2, 0.3], [0.2, 0.3, 0.1])
    for up in ([0, -1, 0], [1, 0, 0], [0, 0, -1], [0.1, 0.2, 0.97]):
        up = np.asarray(up, float) / np.linalg.norm(up)
        R = trc_rotation(up)
        np.testing.assert_allclose(R @ up, [0, 1, 0], atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_trc_derived_markers_and_halpe(tmp_path):
    k = _keypoints()
    names, m = trc_markers(k)
    np.testing.assert_allclose(m[:, 0], k[:, [11, 12]].mean(1))  # CHip = mid hips
    np.testing.assert_allclose(m[:, 13], k[:, [5, 6]].mean(1), equal_nan=True)  # Neck
    assert np.isnan(m[2, 13]).all()  # a shoulder is missing in frame 2: so is the neck
    names, m = trc_markers(k, "halpe26")
    assert names == [n for n, _ in POSE2SIM_HALPE26] and names[0] == "Hip"
    assert np.isnan(m[:, names.index("Head")]).all()  # COCO23 has no head top
    path = write_trc(tmp_path / "h.trc", np.arange(10), k, 30.0, layout="halpe26")
    assert list(read_trc(path).names) == names


def test_trc_reader_units_and_blank_lines(tmp_path):
    text = (
        "PathFileType\t4\t(X/Y/Z)\tx.trc\n"
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
        "\tOrigNumFrames\n100\t100\t2\t2\tmm\t100\t1\t2\n"
        "Frame#\tTime\tNose\t\t\tLWrist\t\t\t\n\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n\n"
        "1\t0.01\t1000\t2000\t3000\t4\t5\t6\n2\t0.02\t\t\t\t7\t8\t9\n"
    )
    (tmp_path / "x.trc").write_text(text)
    d = read_trc(tmp_path / "x.trc")
    assert d.names == ("Nose", "LWrist") and d.rate == 100.0
    np.testing.assert_allclose(d.markers[0], [[1, 2, 3], [0.004, 0.005, 0.006]])
    assert np.isnan(d.markers[1, 0]).all()


def test_c3d_round_trip(tmp_path):
    c3d = pytest.importorskip("c3d")
    k = _keypoints()
    frames = np.arange(40, 50)
    R = trc_rotation(np.array([0.0, -1.0, 0.0]))
    path = write_c3d(tmp_path / "person_0.c3d", frames, k, 50.0, R)
    names, markers = trc_markers(k)
    expect = markers @ R.T
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found in file."
        with open(path, "rb") as fh:
            reader = c3d.Reader(fh)
            labels = [s.strip() for s in reader.point_labels]
            assert labels == BODY25_MARKERS
            assert reader.point_rate == 50.0
            assert reader.get("POINT:UNITS").string_value.strip() == "mm"
            got = list(reader.read_frames())
    assert [f for f, _, _ in got] == list(frames)
    pts = np.stack([p for _, p, _ in got])  # (T, M, 5): x, y, z mm, residual, cameras
    missing = pts[..., 3] < 0
    np.testing.assert_array_equal(missing, np.isnan(expect).any(-1))
    np.testing.assert_allclose(pts[..., :3][~missing] / 1000.0, expect[~missing], atol=1e-6)


def test_c3d_refuses_gaps_in_frames(tmp_path):
    pytest.importorskip("c3d")
    with pytest.raises(ValueError, match="consecutive"):
        write_c3d(tmp_path / "x.c3d", np.array([0, 1, 3]), _keypoints()[:3], 30.0)


def test_marker_tables_match_layout_names():
    from closecap.io.layouts import BODY25_NAMES, HALPE26_NAMES

    for name, i in POSE2SIM_BODY25:
        assert BODY25_NAMES[i] == ("MidHip" if name == "CHip" else name)
    for name, i in POSE2SIM_HALPE26:
        assert HALPE26_NAMES[i] == name
    assert [n for n, _ in POSE2SIM_BODY25] == BODY25_MARKERS


def _people(frames):
    from types import SimpleNamespace

    k = _keypoints(len(frames))
    present = np.isfinite(k).any((-1, -2))
    return [SimpleNamespace(id=5, frames=np.asarray(frames), present=present)], {5: k}


def test_export_stage_writes_trc_and_c3d_beside_bvh(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from closecap.pipeline import export

    people, kps = _people(range(10))
    opts = SimpleNamespace(trc=True, c3d=True)
    result = SimpleNamespace(outputs={})
    notes = export._write_markers(tmp_path, people, kps, 30.0, np.array([0, 0, 1.0]), opts, result)
    assert (tmp_path / "trc" / "person_5.trc").is_file()
    assert (tmp_path / "c3d" / "person_5.c3d").is_file() == export.c3d_available()
    assert notes == [] or not export.c3d_available()
    # without the c3d package: a one-line note, TRC still written
    monkeypatch.setattr(export, "c3d_available", lambda: False)
    out = tmp_path / "no_c3d"
    notes = export._write_markers(out, people, kps, 30.0, np.array([0, 0, 1.0]), opts, result)
    assert (out / "trc" / "person_5.trc").is_file() and not (out / "c3d").exists()
    assert len(notes) == 1 and "export-c3d" in notes[0] and "\n" not in notes[0]


def test_export_stage_skips_c3d_for_snapshots(tmp_path):
    pytest.importorskip("c3d")
    from types import SimpleNamespace

    from closecap.pipeline import export

    people, kps = _people([0, 5, 10, 15, 20, 25, 30, 35, 40, 45])
    opts = SimpleNamespace(trc=True, c3d=True)
    result = SimpleNamespace(outputs={})
    notes = export._write_markers(tmp_path, people, kps, 30.0, np.array([0, 0, 1.0]), opts, result)
    assert not (tmp_path / "c3d").exists() and "not consecutive" in notes[0]
    back = read_trc(tmp_path / "trc" / "person_5.trc")
    assert list(back.frames) == [0, 5, 10, 15, 20, 25, 30, 35, 40, 45]
