import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from closecap import cli
from closecap.io import read_keypoints_dir

FIXTURES = Path(__file__).resolve().parent / "data" / "io"
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
QCA = DATA / "pose2sim" / "Demo_MultiPerson" / "calibration" / "Calib.qca.txt"


@pytest.fixture
def alphapose_dir(tmp_path):
    for cam in ("cam01", "cam02_json"):
        (tmp_path / "ap" / cam).mkdir(parents=True)
        shutil.copy(FIXTURES / "alphapose-results.json", tmp_path / "ap" / cam)
    return tmp_path / "ap"


def test_show_summary(alphapose_dir, capsys):
    assert cli.main(["keypoints", "show", str(alphapose_dir), "--cameras", "cam02", "cam01"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("2 views, 2 frames")
    assert out[1].split()[:3] == ["view", "source", "format"]
    row = out[2].split()
    assert row[:5] == ["cam02", "alphapose-results.json", "alphapose", "2", "halpe26"]
    assert row[5] == "1/1.50/2" and row[6] == "0"


def test_convert_alphapose_to_openpose_and_back(alphapose_dir, tmp_path, capsys):
    op = tmp_path / "op"
    assert cli.main(["keypoints", "convert", str(alphapose_dir), str(op), "--to", "openpose"]) == 0
    files = sorted(p.relative_to(op).as_posix() for p in op.rglob("*.json"))
    assert files == [
        f"{c}/{c}_{f:012d}_keypoints.json" for c in ("cam01", "cam02_json") for f in (0, 1)
    ]
    doc = json.loads((op / "cam01" / "cam01_000000000000_keypoints.json").read_text())
    assert len(doc["people"]) == 2 and len(doc["people"][0]["pose_keypoints_2d"]) == 75
    a = read_keypoints_dir(alphapose_dir)[1].views[0][0]
    b = read_keypoints_dir(op)[1].views[0][0]
    np.testing.assert_allclose(b.keypoints, a.keypoints)  # Halpe-26 -> BODY_25 keeps all 23
    np.testing.assert_allclose(b.box, a.box)
    assert b.score == a.score

    coco = tmp_path / "coco"
    assert cli.main(["keypoints", "convert", str(op), str(coco), "--to", "coco"]) == 0
    # (hidden files: the output lock and job record of closecap.pipeline.outdir)
    assert sorted(p.name for p in coco.iterdir() if not p.name.startswith(".")) == [
        "cam01.json",
        "cam02_json.json",
    ]
    c = read_keypoints_dir(coco)[1].views[0][0]
    np.testing.assert_allclose(c.keypoints[:17], a.keypoints[:17])
    assert (c.keypoints[17:] == 0).all()


def test_convert_single_results_file(tmp_path):
    out = tmp_path / "op"
    assert (
        cli.main(
            [
                "keypoints",
                "convert",
                str(FIXTURES / "coco_results.json"),
                str(out),
                "--layout",
                "coco17",
            ]
        )
        == 0
    )
    doc = json.loads(
        (out / "coco_results" / "coco_results_000000000001_keypoints.json").read_text()
    )
    assert len(doc["people"][0]["pose_keypoints_2d"]) == 51


def test_errors_are_one_line(tmp_path, capsys):
    assert cli.main(["keypoints", "show", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "missing" in err and "check the path" in err
    (tmp_path / "cam01").mkdir()
    (tmp_path / "cam01" / "a_keypoints.json").write_text('{"people": [{"pose_keypoints_2d": [1]}]}')
    assert cli.main(["keypoints", "show", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "matches no keypoint layout" in err and "a_keypoints.json" in err


@pytest.mark.needs_data
def test_show_with_calibration_orders_views(tmp_path, capsys):
    if not QCA.is_file():
        pytest.skip("Pose2Sim demo calibration not available")
    for cam in ("4", "3", "cam02_json", "cam01"):
        (tmp_path / cam).mkdir()
        shutil.copy(
            FIXTURES / "openpose_body25_keypoints.json",
            tmp_path / cam / "f_000000000000_keypoints.json",
        )
    assert cli.main(["keypoints", "show", str(tmp_path), "--calib", str(QCA)]) == 0
    rows = capsys.readouterr().out.splitlines()[2:]
    assert [r.split()[:2] for r in rows] == [
        ["cam01", "cam01"],
        ["cam02", "cam02_json"],
        ["cam03", "3"],
        ["cam04", "4"],
    ]
