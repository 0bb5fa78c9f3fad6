"""``closecap calib show|convert``."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap import cli
from closecap.calib import read_calibration, write_calibration
from closecap.calib.plot import draw_rig, rig_up_axis
from closecap.cameras import Camera

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
QCA = DATA / "pose2sim" / "Demo_MultiPerson" / "calibration" / "Calib.qca.txt"


def ring(up_axis="z"):
    cams = []
    for i in range(3):
        a = 2 * np.pi * i / 3
        c = np.array([2 * np.cos(a), 2 * np.sin(a), 1.2])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        if up_axis == "-y":  # Panoptic-like world: y points down
            W = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # z-up world -> y-down world
            R, c = R @ W.T, W @ c
        cams.append(
            Camera(f"c{i}", [[1000, 0, 640], [0, 1000, 360], [0, 0, 1]], [], R, -R @ c, 1280, 720)
        )
    return cams


def test_up_axis_and_drawing():
    up, label = rig_up_axis(ring("z"))
    assert label == "+z" and np.allclose(up, [0, 0, 1])
    assert rig_up_axis(ring("-y"))[1] == "-y"
    img = draw_rig(ring(), title="t", size=600)
    assert img.shape == (600, 600, 3)
    blue = (img[..., 0] > 150) & (img[..., 2] < 100)  # camera marks
    assert blue.sum() > 100


def test_show_prints_table_and_writes_png(tmp_path, capsys):
    path = tmp_path / "Calib.toml"
    write_calibration(ring(), path)
    assert cli.main(["calib", "show", str(path), "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "pose2sim, 3 cameras" in out and "c2" in out and "1280x720" in out
    assert "2.000" in out  # camera distance from the axis appears in the positions
    png = cv2.imread(str(tmp_path / "o" / "Calib_rig.png"))
    assert png is not None and png.shape[0] > 300


def test_convert_both_ways(tmp_path, capsys):
    src = tmp_path / "in.toml"
    write_calibration(ring(), src)
    assert cli.main(["calib", "convert", str(src), str(tmp_path / "em")]) == 0
    assert (tmp_path / "em" / "intri.yml").exists()
    assert (
        cli.main(
            [
                "calib",
                "convert",
                str(tmp_path / "em" / "extri.yml"),
                str(tmp_path / "back.toml"),
                "--cameras",
                "c2,c0",
            ]
        )
        == 0
    )
    back = read_calibration(tmp_path / "back.toml")
    assert [c.name for c in back] == ["c2", "c0"]
    assert np.allclose(back[0].P, ring()[2].P)


def test_convert_real_qualisys(tmp_path):
    if not QCA.exists():
        pytest.skip("demo data not available")
    assert cli.main(["calib", "convert", str(QCA), str(tmp_path / "Calib.toml")]) == 0
    a, b = read_calibration(QCA), read_calibration(tmp_path / "Calib.toml")
    assert all(np.allclose(x.P, y.P) for x, y in zip(a, b, strict=True))


def test_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["calib", "show", str(tmp_path / "missing.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "missing.toml" in err and "not found" in err
    src = tmp_path / "in.toml"
    write_calibration(ring(), src)
    assert cli.main(["calib", "convert", str(src), str(tmp_path / "x.json")]) == 2
    assert "output format" in capsys.readouterr().err
    assert cli.main(["calib", "show", str(src), "--cameras", "c0,zz", "--no-png"]) == 2
    assert "zz" in capsys.readouterr().err
