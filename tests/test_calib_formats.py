"""Calibration readers/writers: round trips, format detection, bad input."""

import json
import logging
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap.calib import (
    detect_format,
    format_for_output,
    read_calibration,
    write_calibration,
)
from closecap.cameras import Camera, Rig
from closecap.errors import CalibrationError, CloseCapError, InputError

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
QCA = DATA / "pose2sim" / "Demo_MultiPerson" / "calibration" / "Calib.qca.txt"
SHELF = DATA / "shelf_campus_samples" / "shelf_voxelpose_calibration" / "calibration_shelf.json"


def need(path):
    if not path.exists():
        pytest.skip(f"{path} not available")
    return path


def rig(fisheye=False):
    rng = np.random.default_rng(4)
    cams = []
    for i in range(4):
        a = 2 * np.pi * i / 4 + 0.3
        c = np.array([3 * np.cos(a), 3 * np.sin(a), 1.5])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        K = [[1400 + 10 * i, 0.5 * i, 960.2], [0, 1401 + 10 * i, 540.7], [0, 0, 1]]
        if fisheye:
            dist, model = rng.uniform(-0.02, 0.02, 4), "fisheye"
        else:
            dists = [(-0.2, 0.1, 1e-3, -2e-3, 0.01), (), (0.1, 0, 0, 0), [0.01] * 8]
            dist, model = dists[i], "pinhole"
        cams.append(Camera(f"cam_{i}", K, dist, R, -R @ c, 1920, 1080, model))
    return cams


def assert_same_cameras(a, b, tol=1e-10):
    assert [c.name for c in a] == [c.name for c in b]
    for ca, cb in zip(a, b, strict=True):
        assert (ca.width, ca.height, ca.model) == (cb.width, cb.height, cb.model)
        assert np.allclose(ca.K, cb.K, atol=tol) and np.allclose(ca.R, cb.R, atol=tol)
        assert np.allclose(ca.t, cb.t, atol=tol)
        n = max(ca.dist.size, cb.dist.size)
        pad = [np.pad(c.dist, (0, n - c.dist.size)) for c in (ca, cb)]
        assert np.allclose(*pad, atol=tol)


def test_pose2sim_round_trip(tmp_path):
    cams = rig()
    (out,) = write_calibration(cams, tmp_path / "Calib.toml")
    assert detect_format(out) == "pose2sim"
    text = out.read_text()
    assert "[cam_0]" in text and "fisheye = false" in text and "[metadata]" in text
    assert_same_cameras(read_calibration(out), cams)


def test_pose2sim_fisheye_round_trip(tmp_path):
    cams = rig(fisheye=True)
    write_calibration(cams, tmp_path / "c.toml", "pose2sim")
    back = read_calibration(tmp_path / "c.toml")
    assert all(c.model == "fisheye" for c in back)
    assert_same_cameras(back, cams)


def test_easymocap_round_trip_any_entry_path(tmp_path):
    cams = rig()
    files = write_calibration(cams, tmp_path / "calib")
    assert [f.name for f in files] == ["intri.yml", "extri.yml"]
    for entry in (tmp_path / "calib", files[0], files[1]):
        assert detect_format(entry) == "easymocap"
        assert_same_cameras(read_calibration(entry), cams)
    text = files[1].read_text()
    assert "Rot_cam_0" in text and "T_cam_3" in text and "R_cam_1" in text


def test_easymocap_without_size_or_rot(tmp_path, caplog):
    cams = rig()[:2]
    write_calibration(cams, tmp_path)
    intri = (tmp_path / "intri.yml").read_text()
    # drop H_/W_ (EasyMocap often has none) and Rot_ (R_ Rodrigues vectors remain)
    intri = "\n".join(ln for ln in intri.splitlines() if not ln.startswith(("H_", "W_")))
    (tmp_path / "intri.yml").write_text(intri + "\n")
    fs = cv2.FileStorage(str(tmp_path / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for c in cams:
        fs.write("", c.name)
    fs.endWriteStruct()
    for c in cams:
        fs.write(f"R_{c.name}", cv2.Rodrigues(np.array(c.R))[0])
        fs.write(f"T_{c.name}", np.array(c.t).reshape(3, 1))
    fs.release()
    assert "Rot_" not in (tmp_path / "extri.yml").read_text()
    with caplog.at_level(logging.WARNING):
        back = read_calibration(tmp_path)
    assert "no image size" in caplog.text and caplog.text.count("no image size") == 1
    assert (back[0].width, back[0].height) == (1920, 1081)  # 2 x principal point
    assert np.allclose(back[1].R, cams[1].R, atol=1e-12)
    sized = read_calibration(tmp_path, image_size=(1920, 1080))
    assert_same_cameras(sized, cams)


def test_easymocap_refuses_fisheye(tmp_path):
    with pytest.raises(CalibrationError, match="fisheye"):
        write_calibration(rig(fisheye=True), tmp_path, "easymocap")


def test_output_format_from_name(tmp_path):
    assert format_for_output("x/Calib.toml") == "pose2sim"
    assert format_for_output("x/intri.yml") == "easymocap"
    assert format_for_output("x/extri.yml") == "easymocap"
    assert format_for_output(tmp_path) == "easymocap"
    with pytest.raises(CalibrationError, match="output format"):
        format_for_output("x/calib.json")


def test_qualisys_through_both_writers(tmp_path):
    cams = read_calibration(need(QCA))
    pts = np.random.default_rng(0).uniform([-1, -1, 0], [1, 1, 2], (50, 3))
    ref = Rig(cams).project(pts)
    write_calibration(cams, tmp_path / "a.toml")
    write_calibration(read_calibration(tmp_path / "a.toml"), tmp_path / "em")
    back = read_calibration(tmp_path / "em")
    assert_same_cameras(back, cams, tol=1e-9)
    assert np.abs(Rig(back).project(pts) - ref).max() < 1e-6


def fourda_doc(cams):
    return {
        c.name: {
            "K": c.K.reshape(-1).tolist(),
            "RT": np.hstack([c.R, c.t[:, None]]).reshape(-1).tolist(),
            "imgSize": [c.width, c.height],
        }
        for c in cams
    }


def test_shelf_in_two_layouts_projects_the_same(tmp_path):
    vp = read_calibration(need(SHELF), image_size=(1032, 776))
    assert detect_format(SHELF) == "voxelpose"
    # the 4D-Association layout of the same rig: K 3x3, RT = [R | t] in metres, imgSize;
    # written from the raw VoxelPose numbers, not from our reader, with nested lists
    raw = json.loads(SHELF.read_text())
    doc = {}
    for name, e in raw.items():
        R = np.array(e["R"])
        C = np.array(e["T"]).reshape(3) / 1000.0
        K = [[e["fx"], 0, e["cx"]], [0, e["fy"], e["cy"]], [0, 0, 1]]
        doc[name] = {
            "K": K,
            "RT": np.hstack([R, (-R @ C)[:, None]]).tolist(),
            "imgSize": [1032, 776],
        }
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(doc))
    assert detect_format(path) == "fourda"
    fa = read_calibration(path)
    pts = np.random.default_rng(1).uniform([-1.5, -1.5, 0], [1.5, 1.5, 1.9], (200, 3))
    a, b = Rig(vp).project(pts), Rig(fa).project(pts)
    ok = np.isfinite(a).all(-1)
    assert ok.mean() > 0.9
    assert np.abs(a[ok] - b[ok]).max() < 1.0


def test_fourda_flat_lists_and_distortion(tmp_path):
    cams = rig()[:2]
    doc = fourda_doc(cams)
    doc["cam_0"]["distCoeff"] = cams[0].dist.tolist()
    (tmp_path / "calibration.json").write_text(json.dumps(doc))
    back = read_calibration(tmp_path / "calibration.json")
    assert np.allclose(back[0].dist, cams[0].dist)
    assert np.allclose(back[1].P, cams[1].P)


def test_select_cameras_keeps_order(tmp_path):
    write_calibration(rig(), tmp_path / "c.toml")
    got = read_calibration(tmp_path / "c.toml", cameras=["cam_2", "cam_0"])
    assert [c.name for c in got] == ["cam_2", "cam_0"]
    assert read_calibration(tmp_path / "c.toml", cameras="cam_1")[0].name == "cam_1"


# ---------------------------------------------------------------------------- bad input


def one_line(err, path):
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and err.value.fix
    assert isinstance(err.value, CloseCapError)
    return msg


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(InputError) as err:
        read_calibration(path)
    assert "not found" in one_line(err, path)


def test_unknown_format(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("just some text\n")
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    assert "unknown calibration format" in one_line(err, path)
    path = tmp_path / "other.json"
    path.write_text('{"a": 1}')
    with pytest.raises(CalibrationError):
        read_calibration(path)


def test_malformed_json(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_text('{"0": {"K": [1, 2,')
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    assert "malformed JSON" in one_line(err, path)


def test_nan_in_calibration(tmp_path):
    cams = rig()[:2]
    path = tmp_path / "c.toml"
    write_calibration(cams, path)
    old = f"translation = [ {float(cams[1].t[0])!r}"
    text = path.read_text().replace(old, "translation = [ nan", 1)
    path.write_text(text)
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    msg = one_line(err, path)
    assert "NaN" in msg and "cam_1" in msg


def test_non_orthonormal_rotation(tmp_path):
    cams = rig()[:2]
    doc = fourda_doc(cams)
    RT = np.array(doc["cam_1"]["RT"]).reshape(3, 4)
    RT[:, :3] *= 1.05
    doc["cam_1"]["RT"] = RT.reshape(-1).tolist()
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    msg = one_line(err, path)
    assert "not a rotation" in msg and "cam_1" in msg


def test_absent_camera_name(tmp_path):
    path = tmp_path / "c.toml"
    write_calibration(rig(), path)
    with pytest.raises(CalibrationError) as err:
        read_calibration(path, cameras=["cam_0", "cam_9"])
    msg = one_line(err, path)
    assert "cam_9" in msg and "cam_0, cam_1, cam_2, cam_3" in msg


def test_malformed_toml(tmp_path):
    path = tmp_path / "Calib.toml"
    path.write_text('[cam_01]\nname = "cam01"\nmatrix = [ [ 1.0, 0.0\n')
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    assert "malformed TOML" in one_line(err, path)


def test_malformed_yaml(tmp_path):
    write_calibration(rig()[:1], tmp_path)
    (tmp_path / "intri.yml").write_text('%YAML:1.0\n---\nnames: [ "a"\nK_a: {{{\n')
    with pytest.raises(CalibrationError) as err:
        read_calibration(tmp_path)
    one_line(err, tmp_path / "intri.yml")


def test_easymocap_camera_missing_extrinsics(tmp_path):
    cams = rig()[:2]
    write_calibration(cams, tmp_path)
    write_calibration([cams[0]], tmp_path / "other")
    (tmp_path / "other" / "intri.yml").unlink()
    (tmp_path / "extri.yml").write_text((tmp_path / "other" / "extri.yml").read_text())
    with pytest.raises(CalibrationError) as err:
        read_calibration(tmp_path)
    assert "cam_1" in one_line(err, tmp_path / "extri.yml")


def test_camera_errors_survive_replace():
    cam = rig()[0]
    with pytest.raises(CalibrationError, match="cam_0"):
        replace(cam, R=cam.R * 2)
