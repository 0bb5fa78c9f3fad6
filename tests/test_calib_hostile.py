"""Hostile and broken calibrations (issue #20): each is refused with a one-line error
naming the file (CLI: exit 2), never an internal error, a crash or a file outside --out."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap import cli
from closecap.calib import (
    load_calibration,
    opencv_yaml,
    read_calibration,
    write_calibration,
)
from closecap.calib._util import MAX_FILE_BYTES
from closecap.calib.plot import _nice_step, draw_rig
from closecap.cameras import Camera
from closecap.errors import CalibrationError, CloseCapError, InputError
from closecap.io import tomlfile
from closecap.io.naming import path_component, unsafe_name_reason

SEEDS = Path(__file__).resolve().parent / "data" / "calib" / "seeds"
QCA = Path(__file__).resolve().parents[1] / "examples" / "demo" / "calibration" / "Calib.qca.txt"

BAD_NAMES = ["../../x/cam01", "/abs/cam04", "a\\b", "cam\x0001", "cam\n01", ".hidden", "..", ""]


def one_line(err, path) -> str:
    msg = str(err.value)
    assert "\n" not in msg and "\r" not in msg, msg
    assert str(path) in msg, msg
    return msg


def cam(name="cam01", center=(3.0, 0.0, 1.5), dist=()):
    c = np.asarray(center, float)
    z = -c / np.linalg.norm(c)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    K = [[1400.0, 0, 960.0], [0, 1400.0, 540.0], [0, 0, 1]]
    return Camera(name, K, dist, R, -R @ c, 1920, 1080)


# ---------------------------------------------------------------- writers of every format


def toml_text(name="cam01", size="[ 1920.0, 1080.0]", matrix=None, extra=""):
    matrix = matrix or "[ [ 1400.0, 0.0, 960.0], [ 0.0, 1400.0, 540.0], [ 0.0, 0.0, 1.0]]"
    return (
        f"[cam_01]\nname = {json.dumps(name)}\nsize = {size}\nmatrix = {matrix}\n"
        "distortions = [ 0.0, 0.0, 0.0, 0.0]\nrotation = [ 1.2, -1.2, 1.2]\n"
        f"translation = [ 0.0, 0.5, 3.0]\nfisheye = false\n{extra}"
    )


def write_toml(tmp_path, **kw) -> Path:
    path = tmp_path / "Calib.toml"
    path.write_text(toml_text(**kw))
    return path


def write_yaml(
    tmp_path, name="cam01", intri_extra="", K="[ 1400., 0., 960., 0., 1400., 540., 0., 0., 1. ]"
):
    q = json.dumps(name)
    (tmp_path / "intri.yml").write_text(
        f"%YAML:1.0\n---\nnames:\n   - {q}\nK_{name}: !!opencv-matrix\n   rows: 3\n"
        f"   cols: 3\n   dt: d\n   data: {K}\n{intri_extra}"
    )
    (tmp_path / "extri.yml").write_text(
        f"%YAML:1.0\n---\nnames:\n   - {q}\nRot_{name}: !!opencv-matrix\n   rows: 3\n"
        "   cols: 3\n   dt: d\n   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n"
        f"T_{name}: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ 0., 0., 3. ]\n"
    )
    return tmp_path / "intri.yml"


def fourda_doc(name="cam01", size=(1920, 1080), K=None):
    K = K if K is not None else [1400.0, 0, 960.0, 0, 1400.0, 540.0, 0, 0, 1]
    return {name: {"K": K, "RT": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 3], "imgSize": list(size)}}


def voxelpose_doc(name="0", fx=1400.0):
    return {
        name: {
            "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
            "T": [[0], [0], [-3000]],
            "fx": fx,
            "fy": 1400.0,
            "cx": 516.0,
            "cy": 388.0,
        }
    }


def panoptic_doc(name="00_00", resolution=(1920, 1080)):
    return {
        "cameras": [
            {
                "name": name,
                "type": "hd",
                "resolution": list(resolution),
                "K": [[1400.0, 0, 960.0], [0, 1400.0, 540.0], [0, 0, 1]],
                "distCoef": [0, 0, 0, 0, 0],
                "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                "t": [[0], [0], [300]],
            }
        ]
    }


def write_json(tmp_path, doc, raw: str | None = None) -> Path:
    path = tmp_path / "calibration.json"
    path.write_text(raw if raw is not None else json.dumps(doc))
    return path


def qca_text(serial="cam01", right="1087", k1="-0.05"):
    return (
        '<?xml version="1.0"?>\n<calibration><cameras>'
        f'<camera serial="{serial}" model="Miqus Video">'
        f'<fov_video left="0" top="0" right="{right}" bottom="1919"/>'
        '<transform x="3000" y="0" z="1500" r11="0" r12="1" r13="0" r21="0" r22="0" r23="1" '
        'r31="1" r32="0" r33="0"/>'
        '<intrinsic focalLengthU="107000" focalLengthV="107000" centerPointU="34800" '
        f'centerPointV="61400" radialDistortion1="{k1}" radialDistortion2="0.1" '
        'radialDistortion3="0" tangentalDistortion1="0" tangentalDistortion2="0"/>'
        "</camera></cameras></calibration>\n"
    )


def write_qca(tmp_path, raw: str | None = None, **kw) -> Path:
    path = tmp_path / "Calib.qca.txt"
    path.write_text(raw if raw is not None else qca_text(**kw))
    return path


def writers_by_name(name):
    """(format, writer(tmp_path) -> path) of a one-camera calibration called ``name``."""
    xml_name = name.replace("\x00", "&#0;").replace("\n", "&#10;").replace("\\", "\\")
    return [
        ("pose2sim", lambda d: write_toml(d, name=name)),
        ("easymocap", lambda d: write_yaml(d, name=name)),
        ("fourda", lambda d: write_json(d, fourda_doc(name))),
        ("voxelpose", lambda d: write_json(d, voxelpose_doc(name))),
        ("panoptic", lambda d: write_json(d, panoptic_doc(name))),
        ("qualisys", lambda d: write_qca(d, serial=xml_name)),
    ]


def test_the_writers_above_make_valid_files(tmp_path):
    for i, (fmt, write) in enumerate(writers_by_name("cam01")):
        folder = tmp_path / str(i)
        folder.mkdir()
        got_fmt, cams = load_calibration(write(folder))
        assert got_fmt == fmt and len(cams) == 1


# ------------------------------------------------------------------------- camera names


@pytest.mark.parametrize("name", BAD_NAMES)
def test_bad_camera_names_are_refused_in_every_format(tmp_path, name):
    for i, (fmt, write) in enumerate(writers_by_name(name)):
        if fmt == "qualisys" and name in ("", "cam\x0001"):
            continue  # an empty serial is named cam01; XML 1.0 cannot hold NUL
        folder = tmp_path / str(i)
        folder.mkdir()
        path = write(folder)
        with pytest.raises(CloseCapError) as err:
            read_calibration(path)
        msg = one_line(err, path)
        if name and fmt != "easymocap" or name not in ("", ".."):
            assert "not allowed" in msg or "cannot" in msg or "names" in msg, (fmt, msg)


@pytest.mark.parametrize("name", ["../../x/cam01", "/abs/cam04", "cam\n01"])
def test_bad_name_is_an_input_error_naming_the_rule(tmp_path, name):
    path = write_toml(tmp_path, name=name)
    with pytest.raises(InputError) as err:
        read_calibration(path)
    msg = one_line(err, path)
    assert repr(name) in msg and "letters, digits" in msg


def test_good_names_are_kept(tmp_path):
    for name in ("cam01", "00_03", "cam.01", "caméra", "Cam-2", "1"):
        assert unsafe_name_reason(name) is None
        assert read_calibration(write_toml(tmp_path, name=name))[0].name == name


def test_names_must_be_unique_also_ignoring_case(tmp_path):
    for names in (("cam01", "cam01"), ("cam01", "CAM01")):
        path = tmp_path / "Calib.toml"
        path.write_text(toml_text(name=names[0]) + toml_text(name=names[1]).replace("cam_01", "b"))
        with pytest.raises(InputError) as err:
            read_calibration(path)
        assert "cam01" in one_line(err, path)


def test_path_component_at_the_writing_edge():
    assert path_component("cam 01") == "cam 01"
    for name in ("../x", "/abs/cam04", "a\\b", "a\x00", "x\ny", ".", ".."):
        with pytest.raises(InputError) as err:
            path_component(name)
        assert "\n" not in str(err.value)


def test_cli_with_bad_names_writes_nothing_outside_out(tmp_path, capsys):
    (tmp_path / "kp").mkdir()
    out = tmp_path / "a" / "b" / "out"
    for name in ("../../x/cam01", "/abs/cam04"):
        calib = write_toml(tmp_path, name=name)
        argv = ["keypoints", "convert", str(tmp_path / "kp"), str(out), "--calib", str(calib)]
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "not allowed" in err
        argv = ["synth", "--rig", str(calib), "--views", "1", "--frames", "2", "--out", str(out)]
        assert cli.main(argv) == 2
        assert capsys.readouterr().err.count("\n") == 1
        cfg = ["run", "--keypoints", str(tmp_path / "kp"), "--calib", str(calib), "--out", str(out)]
        assert cli.main(cfg) == 2
        assert capsys.readouterr().err.count("\n") == 1
    assert not (tmp_path / "a" / "x").exists() and not Path("/abs").exists()


# ------------------------------------------------------------------- EasyMocap / YAML


def test_matrix_without_cols_or_with_wrong_count(tmp_path):
    path = write_yaml(tmp_path)
    good = path.read_text()
    for broken, words in (
        (good.replace("   cols: 3\n", "", 1), "without cols"),
        (good.replace("   rows: 3\n", "   rows: 4\n", 1), "4x3 with 9"),
        (good.replace("   rows: 3\n", "   rows: 1000000\n", 1), "rows"),
        (good.replace("960., 0., 1400.", "960., 1400.", 1), "3x3 with 8"),
        (good.replace("   dt: d\n", "   dt: 3d\n", 1), "dt"),
    ):
        path.write_text(broken)
        with pytest.raises(CalibrationError) as err:
            read_calibration(tmp_path)
        assert words in one_line(err, path)


def test_yaml_is_not_parsed_by_opencv(tmp_path, monkeypatch):
    path = write_yaml(tmp_path)

    def refuse(*args, **kwargs):
        raise AssertionError("cv2.FileStorage used")

    monkeypatch.setattr(cv2, "FileStorage", refuse)
    assert read_calibration(path)[0].name == "cam01"


def test_truncated_intri_is_one_line_exit_2(tmp_path, capsys):
    write_calibration([cam("cam01"), cam("cam02", (0, 3, 1.5))], tmp_path)
    intri = tmp_path / "intri.yml"
    text = intri.read_text()
    for cut in (len(text) // 3, len(text) // 2, text.index("data") + 10):
        intri.write_text(text[:cut])
        for argv in (["calib", "show", str(tmp_path), "--no-png"],):
            assert cli.main(argv) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and "intri.yml" in err and "internal" not in err


def test_easymocap_top_level_list_one_number_K_and_bad_utf8(tmp_path):
    path = write_yaml(tmp_path)
    path.write_text("%YAML:1.0\n---\n- 1\n- 2\n")
    with pytest.raises(CalibrationError) as err:
        read_calibration(tmp_path)
    assert "top level" in one_line(err, path)
    write_yaml(tmp_path)
    text = path.read_text()
    path.write_text(text[: text.index("K_cam01")] + "K_cam01: 5\n")
    with pytest.raises(CalibrationError) as err:
        read_calibration(tmp_path)
    assert "1 values, expected 9" in one_line(err, path)
    write_yaml(tmp_path)
    path.write_bytes(path.read_bytes().replace(b'- "cam01"', b'- "cam\xff01"'))
    with pytest.raises(InputError) as err:
        read_calibration(tmp_path)
    assert "not UTF-8" in one_line(err, path)


@pytest.mark.parametrize("value", [".Inf", ".NaN", "1e309", "9" * 400, "0", "-5", "1e300"])
def test_easymocap_bad_image_size(tmp_path, value):
    path = write_yaml(tmp_path, intri_extra=f"H_cam01: {value}\nW_cam01: 1920\n")
    with pytest.raises(CalibrationError) as err:
        read_calibration(tmp_path)
    assert "image height" in one_line(err, path)


def test_yaml_nested_thousands_deep(tmp_path):
    path = write_yaml(tmp_path)
    for deep in (
        "x: " + "[" * 5000 + "]" * 5000 + "\n",
        "x:\n" + "".join(" " * (i + 1) + f"k{i}:\n" for i in range(2000)),
    ):
        path.write_text(path.read_text().split("x:")[0] + deep)
        with pytest.raises(CalibrationError) as err:
            read_calibration(tmp_path)
        assert "nested deeper" in one_line(err, path)


@pytest.mark.parametrize("name", ["cam.01", "caméra"])
def test_easymocap_write_any_allowed_name_round_trips(tmp_path, name):
    cams = [cam(name, dist=(0.1, -0.05, 0.001, 0.002, 0.01)), cam("b", (0, 3, 1.5))]
    write_calibration(cams, tmp_path)
    back = read_calibration(tmp_path)
    assert back == [
        Camera(c.name, c.K, c.dist, back[i].R, c.t, c.width, c.height) for i, c in enumerate(cams)
    ]
    assert np.allclose(back[0].R, cams[0].R, atol=1e-15)
    fs = cv2.FileStorage(str(tmp_path / "intri.yml"), cv2.FILE_STORAGE_READ)  # EasyMocap too
    assert fs.getNode("names").at(0).string() == name
    assert np.allclose(fs.getNode(f"K_{name}").mat(), cams[0].K)
    fs.release()


def test_easymocap_failed_write_leaves_no_truncated_file(tmp_path, monkeypatch):
    cams = [cam("cam01"), cam("cam02", (0, 3, 1.5))]
    write_calibration(cams, tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    calls = []
    real = opencv_yaml.dump

    def fail_second(entries):
        calls.append(1)
        if len(calls) == 2:
            raise OSError("disk full")
        return real(entries)

    monkeypatch.setattr(opencv_yaml, "dump", fail_second)
    with pytest.raises(OSError):
        write_calibration([cam("new01")], tmp_path)
    monkeypatch.undo()
    with pytest.raises(InputError):
        write_calibration(
            [
                cam("x"),
                Camera(
                    "../y",
                    *[getattr(cams[0], k) for k in ("K", "dist", "R", "t", "width", "height")],
                ),
            ],
            tmp_path,
        )
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


# ------------------------------------------------------------ numbers in every format

HOSTILE = ["Infinity", "NaN", "1e309", "-1e309", "9" * 400, "9" * 5000]


@pytest.mark.parametrize("value", HOSTILE)
def test_json_numbers_beyond_float(tmp_path, value):
    cases = [
        fourda_doc(size=("@", 1080)),  # imgSize
        fourda_doc(K=["@", 0, 960.0, 0, 1400.0, 540.0, 0, 0, 1]),
        voxelpose_doc(fx="@"),  # VoxelPose intrinsics
        panoptic_doc(resolution=("@", 1080)),
    ]
    for doc in cases:
        raw = json.dumps(doc).replace('"@"', value)
        path = write_json(tmp_path, None, raw)
        with pytest.raises(CloseCapError) as err:
            read_calibration(path)
        one_line(err, path)


@pytest.mark.parametrize("value", ["inf", "nan", "-inf", "1e309", "9" * 400, "9" * 5000])
def test_toml_numbers_beyond_float(tmp_path, value):
    for kw in (
        {"size": f"[ {value}, 1080.0]"},
        {"matrix": f"[ [ {value}, 0.0, 960.0], [ 0.0, 1400.0, 540.0], [ 0.0, 0.0, 1.0]]"},
    ):
        path = write_toml(tmp_path, **kw)
        with pytest.raises(CalibrationError) as err:
            read_calibration(path)
        one_line(err, path)


@pytest.mark.parametrize("value", ["inf", "nan", "Infinity", "1e309", "9" * 400, "9" * 5000])
def test_qualisys_fov_and_distortion_beyond_float(tmp_path, value):
    for kw in ({"right": value}, {"k1": value}):
        path = write_qca(tmp_path, **kw)
        with pytest.raises(CalibrationError) as err:
            read_calibration(path)
        assert "finite" in one_line(err, path) or "pixels" in str(err.value)


def test_json_and_toml_nested_5000_deep(tmp_path):
    path = write_json(tmp_path, None, '{"a": ' + "[" * 5000 + "]" * 5000 + "}")
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    one_line(err, path)
    path = write_json(tmp_path, fourda_doc())
    doc = fourda_doc()
    doc["cam01"]["K"] = "[" * 5000 + "]" * 5000  # nested inside a string matrix
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    one_line(err, path)
    path = write_toml(tmp_path, extra="x = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(CalibrationError) as err:
        read_calibration(path)
    assert "nested too deeply" in one_line(err, path)


def test_bad_utf8_name_in_json(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_bytes(json.dumps(fourda_doc("cam@")).encode().replace(b"@", b"\xff"))
    with pytest.raises(InputError) as err:
        read_calibration(path)
    assert "not UTF-8" in one_line(err, path)


def test_camera_validation_bounds():
    c = cam()
    for width in (0, 100_001, float("inf"), 10**400, 2.5):
        with pytest.raises(CalibrationError):
            Camera("a", c.K, c.dist, c.R, c.t, width, 1080)
    with pytest.raises(CalibrationError) as err:
        Camera("a\nb", c.K, c.dist, c.R * 2, c.t, 1920, 1080)
    assert "\n" not in str(err.value)


# --------------------------------------------------------- far cameras and calib show


@pytest.mark.parametrize("distance", [1e7, 1e308])
def test_calib_show_far_camera_is_refused(tmp_path, capsys, distance):
    path = tmp_path / "Calib.toml"
    path.write_text(
        toml_text().replace(
            "translation = [ 0.0, 0.5, 3.0]", f"translation = [ 0.0, 0.5, {distance!r}]"
        )
        + toml_text(name="cam02").replace("cam_01", "cam_02")
    )
    assert cli.main(["calib", "show", str(path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "from the world origin" in err and "Calib.toml" in err


def test_rig_drawing_grid_follows_the_span():
    for span in (0.5, 3.0, 13.0, 9e3, 2.5e6, 1e300):
        step = _nice_step(span)
        assert span / step <= 12 and step >= 0.1
    img = draw_rig([cam("a", (9e3, 0, 1.5)), cam("b", (-9e3, 5, 1.5))], size=300)
    assert img.shape == (300, 300, 3)
    with pytest.raises(CalibrationError):
        draw_rig([cam("a", (1e7, 0, 1.5))], size=300)


# ------------------------------------------------------------------- size and parsing


def test_big_pose2sim_toml_is_parsed_once(tmp_path, monkeypatch, capsys):
    path = write_toml(tmp_path, extra="# " + "x" * (8 * 2**20 - 1000) + "\n")
    assert path.stat().st_size > 8e6
    calls = []
    real = tomlfile.tomllib.loads

    def counting(text):
        calls.append(len(text))
        return real(text)

    monkeypatch.setattr(tomlfile.tomllib, "loads", counting)
    assert len(read_calibration(path)) == 1 and len(calls) == 1
    calls.clear()
    assert cli.main(["calib", "show", str(path), "--no-png"]) == 0
    assert len(calls) == 1
    capsys.readouterr()


def test_files_over_the_size_cap_are_refused_unparsed(tmp_path, monkeypatch):
    path = write_toml(tmp_path)
    with path.open("r+b") as f:
        f.truncate(MAX_FILE_BYTES + 1)  # sparse: no 16 MB written
    monkeypatch.setattr(tomlfile.tomllib, "loads", None)
    with pytest.raises(InputError) as err:
        read_calibration(path)
    assert "too large" in one_line(err, path)


def test_seed_files_load():
    assert len(read_calibration(SEEDS / "easymocap")) == 3
    assert len(read_calibration(SEEDS / "easymocap_crlf")) == 3
    assert len(read_calibration(QCA)) == 4


def test_opencv_yaml_subset():
    text = (
        "%YAML:1.0\n---\n# comment\nnames:\n- a  # item\n- 'b c'\n- 7\nempty:\n"
        "m: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: f\n   data: [ 1., -2.5e-3,\n"
        "       .Inf, 4 ]\nnest:\n   k: [ [1, 2], [3] ]\n"
    )
    doc = opencv_yaml.load(text, Path("x.yml"))
    assert doc["names"] == ["a", "b c", 7.0] and doc["empty"] is None
    assert doc["m"].shape == (2, 2) and doc["m"][1, 0] == np.inf
    assert doc["nest"] == {"k": [[1.0, 2.0], [3.0]]}
    with pytest.raises(CalibrationError, match="line 4: unexpected indentation"):
        opencv_yaml.load("a: 1\nb:\n  - 1\n - 2\n", Path("x.yml"))
