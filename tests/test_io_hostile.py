"""The one-line promise (issue #20): hostile keypoint, results, EasyMocap and config files.

Every case named in the issue either loads (a damaged value dropped with a warning, the rule of
docs/formats.md "Bad input") or stops with one line, exit 2, naming the file and the fix.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from closecap import cli
from closecap.errors import CloseCapError, InputError, one_line
from closecap.io import (
    read_keypoints3d_frame,
    read_keypoints_dir,
    read_openpose_frame,
    read_results_json,
    read_smpl_frame,
)
from closecap.io.jsonfile import load_json
from closecap.pipeline.config import DetectOptions, apply_section, read_toml

FIXTURES = Path(__file__).resolve().parent / "data" / "io"
BODY25 = [100.0, 200.0, 0.9] * 25
COCO17 = [100.0, 200.0, 0.9] * 17


def _refused(fn, path, match: str) -> str:
    """Call ``fn(path)``; it must raise a one-line InputError naming ``path``; the message."""
    with pytest.raises(InputError, match=match) as err:
        fn(path)
    text = str(err.value)
    assert "\n" not in text and "\r" not in text and str(path) in text
    return text


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _openpose(tmp_path, **entry) -> Path:
    return _write(tmp_path / "f_keypoints.json", json.dumps({"people": [entry]}))


def _results(tmp_path, *entries) -> Path:
    return _write(tmp_path / "results.json", json.dumps(list(entries)))


def _cli(argv, capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    return code, capsys.readouterr().err


# --- JSON numbers and nesting ---------------------------------------------------------------


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e309", "-1e309"])
def test_non_finite_numbers_refused_outside_keypoint_files(tmp_path, literal):
    p = _write(
        tmp_path / "000000.json",
        f'[{{"id": 0, "Rh": [{literal}, 0, 0], "Th": [0, 0, 0], "poses": [0, 0, 0], '
        '"shapes": [0]}]',
    )
    _refused(read_smpl_frame, p, "not valid JSON|beyond float range")


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "1e309"])
def test_non_finite_keypoints_are_not_detected(tmp_path, literal, caplog):
    vals = json.dumps(BODY25).replace("100.0", literal, 1)  # the nose's x
    p = _write(tmp_path / "f_keypoints.json", f'{{"people": [{{"pose_keypoints_2d": {vals}}}]}}')
    with caplog.at_level(logging.WARNING):
        (person,) = read_openpose_frame(p)
    assert (person.keypoints[0] == 0).all() and person.keypoints[1, 2] == pytest.approx(0.9)
    assert str(p) in caplog.text


def test_huge_integer_refused(tmp_path):
    vals = json.dumps(BODY25).replace("100.0", "9" * 400, 1)
    p = _write(tmp_path / "f_keypoints.json", f'{{"people": [{{"pose_keypoints_2d": {vals}}}]}}')
    _refused(read_openpose_frame, p, "400 digits is beyond float range")
    p = _write(tmp_path / "g_keypoints.json", '{"people": [], "x": ' + "9" * 5000 + "}")
    _refused(read_openpose_frame, p, "beyond float range")  # past int()'s 4300-digit limit


def test_box_and_score_infinite_or_nan_are_dropped(tmp_path, caplog):
    p = _write(
        tmp_path / "f_keypoints.json",
        '{"people": [{"pose_keypoints_2d": ' + json.dumps(BODY25) + ", "
        '"closecap_box": [0, 0, Infinity, 5], "closecap_score": NaN}]}',
    )
    with caplog.at_level(logging.WARNING):
        (person,) = read_openpose_frame(p)
    assert person.box is None and person.score == 0.0
    assert "closecap_box" in caplog.text and "closecap_score" in caplog.text


@pytest.mark.parametrize("opener", ["[", '{"a":'])
def test_json_nested_thousands_deep(tmp_path, opener):
    closer = "]" if opener == "[" else "}"
    p = _write(tmp_path / "f_keypoints.json", opener * 20000 + "1" + closer * 20000)
    _refused(read_openpose_frame, p, "nested too deeply")


def test_size_cap_and_not_utf8_and_folder(tmp_path):
    p = _write(tmp_path / "f_keypoints.json", json.dumps({"people": []}) + " " * 200)
    _refused(lambda q: load_json(q, max_bytes=100), p, "larger than")
    q = tmp_path / "g_keypoints.json"
    q.write_bytes(b'{"people": ["\xff\xfe"]}')
    _refused(read_openpose_frame, q, "not UTF-8")
    d = tmp_path / "h_keypoints.json"
    d.mkdir()
    _refused(read_openpose_frame, d, "is a folder")


def test_utf8_bom_is_accepted(tmp_path):
    p = tmp_path / "f_keypoints.json"
    p.write_bytes(
        b"\xef\xbb\xbf" + json.dumps({"people": [{"pose_keypoints_2d": BODY25}]}).encode()
    )
    assert len(read_openpose_frame(p)) == 1


# --- OpenPose ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (75, "is a number, not a list"),
        ("75", "is a string, not a list"),
        (None, "is null, not a list"),
        ([[100.0, 200.0, 0.9]] * 25, r"\[0\] is a list, not a number"),
        ([True] * 75, r"\[0\] is a boolean, not a number"),
        ([1.0] * 74 + ["x"], r"\[74\] is a string, not a number"),
        ([1.0] * 60, "60 numbers, which matches no keypoint layout"),
    ],
)
def test_pose_keypoints_2d_of_the_wrong_type(tmp_path, value, match):
    p = _openpose(tmp_path, pose_keypoints_2d=value)
    text = _refused(read_openpose_frame, p, match)
    assert "people[0].pose_keypoints_2d" in text


def test_negative_confidences_and_coordinates(tmp_path):
    vals = list(BODY25)
    vals[2] = -1.0  # Panoptic-style "missing" confidence
    vals[3] = -50.0  # a neck slightly left of the image: a real detection
    (person,) = read_openpose_frame(_openpose(tmp_path, pose_keypoints_2d=vals))
    assert person.keypoints[0, 2] == 0.0 and (person.keypoints[:, 2] >= 0).all()


@pytest.mark.parametrize(
    ("entry", "match"),
    [
        ({"closecap_box": "abcd"}, "closecap_box is a string"),
        ({"closecap_box": [1, 2, 3]}, "closecap_box has 3 numbers, not 4"),
        ({"closecap_score": [1]}, "closecap_score is a list, not a number"),
        ({"closecap_score": "0.9"}, "closecap_score is a string, not a number"),
    ],
)
def test_openpose_box_and_score_of_the_wrong_type(tmp_path, entry, match):
    _refused(read_openpose_frame, _openpose(tmp_path, pose_keypoints_2d=BODY25, **entry), match)


# --- AlphaPose / COCO results ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("image_id", "match"),
    [([3], "image_id is a list"), (3.0, "image_id is a number"), ({"a": 1}, "is an object")],
)
def test_coco_image_id_list_or_float(tmp_path, image_id, match):
    p = _results(tmp_path, {"image_id": image_id, "category_id": 1, "keypoints": COCO17})
    _refused(read_results_json, p, match)


@pytest.mark.parametrize("idx", ["x", {}, None, [[1]], 1e300])
def test_alphapose_idx_of_odd_types_is_ignored(tmp_path, idx):
    p = _results(tmp_path, {"image_id": "1.jpg", "keypoints": COCO17, "score": 2.5, "idx": idx})
    ((image_id, (person,)),) = read_results_json(p)
    assert image_id == "1.jpg" and person.score == 2.5


@pytest.mark.parametrize(
    ("entry", "match"),
    [
        ({"score": "high"}, "score is a string"),
        ({"score": [0.9]}, "score is a list"),
        ({"score": True}, "score is a boolean"),
        ({"box": 5}, "box is a number"),
        ({"category_id": "1"}, "category_id is a string"),
    ],
)
def test_alphapose_fields_of_odd_types(tmp_path, entry, match):
    p = _results(tmp_path, {"image_id": "1.jpg", "keypoints": COCO17, **entry})
    _refused(read_results_json, p, match)


def test_results_box_of_negative_size_dropped(tmp_path, caplog):
    p = _results(tmp_path, {"image_id": 1, "keypoints": COCO17, "bbox": [10, 10, -5, 20]})
    with caplog.at_level(logging.WARNING):
        ((_, (person,)),) = read_results_json(p)
    assert person.box is None and "negative size" in caplog.text


def test_image_id_of_thousands_of_digits(tmp_path):
    root = tmp_path / "kp"
    root.mkdir()
    for cam, n in (("cam01", 1), ("cam02", 2)):
        entries = [{"image_id": "9" * 3000 + f"{k}.jpg", "keypoints": COCO17} for k in range(n)]
        _write(root / f"{cam}.json", json.dumps(entries))
    src = read_keypoints_dir(root, allow_uneven=True)  # too long to be a frame number
    assert src.num_frames == 2 and src[1].views[0] == ()


# --- EasyMocap results ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("person", "match"),
    [
        ({"id": [0]}, "id is \\[0\\], not an integer"),
        ({"id": "a"}, "id is 'a', not an integer"),
        ({"id": -1}, "not an integer in 0"),
        ({"id": 1.5}, "not an integer"),
        ({"Rh": "abc"}, '"Rh" is a string'),
        ({"poses": [0, 0]}, "poses has 2 numbers, not 3 per joint"),
        ({"shapes": [[0], [1]]}, r'"shapes"\[0\] is a list'),
    ],
)
def test_smpl_fields_of_odd_types(tmp_path, person, match):
    entry = {"id": 0, "Rh": [[0, 0, 0]], "Th": [[0, 0, 0]], "poses": [[0] * 72], "shapes": [[0]]}
    p = _write(tmp_path / "000003.json", json.dumps([{**entry, **person}]))
    _refused(read_smpl_frame, p, match)


@pytest.mark.parametrize(
    ("people", "match"),
    [
        ([{"id": 0, "keypoints3d": 5}], "not a list of rows"),
        ([{"id": 0, "keypoints3d": [[1, 2, 3], [1, 2, 3, 4]]}], r"found rows of \[3, 4\]"),
        ([{"id": 0, "keypoints3d": [["a", 2, 3]]}], "is a string"),
        ([{"id": 0, "keypoints3d": [[1, 2, 3]]}] * 2, "person id 0 appears twice"),
    ],
)
def test_keypoints3d_of_odd_shapes(tmp_path, people, match):
    p = _write(tmp_path / "000003.json", json.dumps(people))
    _refused(read_keypoints3d_frame, p, match)


# --- run config TOML ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[fit]\nsigma_px = nan\n", r"\[fit\] sigma_px must be a finite number"),
        ("[fit]\nsigma_px = 1e400\n", r"\[fit\] sigma_px must be a finite number"),
        ("[fit]\nsigma_px = " + "9" * 400 + "\n", r"\[fit\] sigma_px must be a finite number"),
        ("[track]\nmin_views = " + "9" * 30 + "\n", r"\[track\] min_views = 9+\.\.\. is out of"),
        ("[track]\nmin_views = 2.5\n", r"\[track\] min_views must be an integer"),
        ("[track]\nmode = 3\n", r"\[track\] mode must be a string"),
        ("[track]\nfix_left_right = 1\n", r"\[track\] fix_left_right must be true or false"),
        ("[track]\nvolume = [1, 2, 3]\n", r"\[track\] volume must be a list of 6 numbers"),
        ("[track]\nvolume = [1, 2, 3, 4, 5, inf]\n", r"volume\[5\] must be a finite number"),
        ("[track]\nno_such_key = 1\n", r"unknown key\(s\) no_such_key in \[track\]"),
        ("[detect]\nconf = 1.5\n", r"\[detect\] conf must be in \[0, 1\]"),
        ("[detect]\nlong_side = 0\n", r"\[detect\] long_side must be 32"),
        ("[export]\noverlay_scale = -1.0\n", r"\[export\] overlay_scale must be in"),
        ("[fit]\nstages = [1]\n", r"\[fit\] stages cannot be set from a config file"),
        ("[fit]\nmode = 3\n", r"\[fit\] unknown fitting mode 3"),
        ("track = 3\n", "'track' at the top level is not a section"),
        ("[input]\nvideos = 5\n", r"\[input\] videos must be a path"),
        ("[input]\nframes = [-5, 3]\n", r"\[input\] frames must be .*frames start at 0"),
        ("[input]\nallow_truncate = 1\n", r"\[input\] allow_truncate must be true or false"),
        ("a = " + "[" * 5000 + "1" + "]" * 5000 + "\n", "nested too deeply"),
        ("a = " + "9" * 5000 + "\n", "malformed TOML"),
    ],
)
def test_run_config_values(tmp_path, capsys, text, match):
    p = _write(tmp_path / "run.toml", text)
    code, err = _cli(["run", "--config", p], capsys)
    assert code == 2 and err.count("\n") == 1 and str(p) in err, err
    assert re.search(match, err), err


def test_config_not_utf8(tmp_path):
    p = tmp_path / "run.toml"
    p.write_bytes(b"[fit]\nsigma_px = 1.0 # \xff\n")
    _refused(read_toml, p, "not UTF-8")


def test_apply_section_of_a_non_table():
    with pytest.raises(InputError, match=r"\[detect\] is not a section"):
        apply_section(DetectOptions(), 3, "x.toml", "detect")


# --- the CLI's one line -----------------------------------------------------------------------


def test_one_line_escapes_newlines():
    assert one_line("cannot open video\n") == "cannot open video"  # OpenCV's trailing newline
    assert one_line("camera 'cam\n01'\r\x00") == "camera 'cam\\n01'\\r\\x00"
    assert one_line("a\r\nb\x1b") == "a\\r\\nb\\x1b"
    err = CloseCapError("bad camera 'cam\n01'", path="a\nb.json", fix="rename\nit")
    assert str(err) == "a\\nb.json: bad camera 'cam\\n01' (rename\\nit)"


def test_camera_name_with_a_newline(tmp_path, capsys):
    root = tmp_path / "kp"
    (root / "cam01").mkdir(parents=True)
    shutil.copy(FIXTURES / "openpose_body25_keypoints.json", root / "cam01" / "c_keypoints.json")
    code, err = _cli(["keypoints", "show", root, "--cameras", "cam\n01", "cam\n02"], capsys)
    assert code == 2 and err.count("\n") == 1 and "cam\\n02" in err, err


def test_opencv_message_ending_in_a_newline(monkeypatch, capsys):
    import closecap.commands.keypoints as kp_cmd

    def boom(args):
        raise InputError("cannot decode frame (OpenCV: error: (-215:Assertion failed)\n)", path="v")

    monkeypatch.setattr(kp_cmd, "run_show", boom)
    code, err = _cli(["keypoints", "show", "x"], capsys)
    assert code == 2 and err.count("\n") == 1, err


@pytest.mark.parametrize(
    ("exc", "match"),
    [
        (PermissionError(13, "Permission denied", "/data/kp/cam01"), "/data/kp/cam01: Permission"),
        (IsADirectoryError(21, "Is a directory", "/data/c.toml"), "/data/c.toml: Is a directory"),
        (NotADirectoryError(20, "Not a directory", "/out/x"), "/out/x: Not a directory"),
        (OSError(28, "No space left on device"), "No space left on device"),
        (UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte"), "not UTF-8 text"),
        (MemoryError(), "out of memory"),
    ],
)
def test_os_errors_on_user_paths_are_one_line_exit_2(monkeypatch, capsys, exc, match):
    import closecap.commands.keypoints as kp_cmd

    def boom(args):
        raise exc

    monkeypatch.setattr(kp_cmd, "run_show", boom)
    code, err = _cli(["keypoints", "show", "x"], capsys)
    assert code == 2 and err.count("\n") == 1 and match in err, err
    assert "internal error" not in err


def test_genuine_bug_stays_internal_error_and_debug_raises(monkeypatch, capsys):
    import closecap.commands.keypoints as kp_cmd

    def boom(args):
        raise KeyError("a\nb")

    monkeypatch.setattr(kp_cmd, "run_show", boom)
    code, err = _cli(["keypoints", "show", "x"], capsys)
    assert code == 1 and "internal error: KeyError" in err and err.count("\n") == 1
    with pytest.raises(KeyError):
        cli.main(["--debug", "keypoints", "show", "x"])


def test_unwritable_output_is_one_line(tmp_path, capsys):
    (tmp_path / "out").write_text("a file where the output folder belongs")
    code, err = _cli(
        ["keypoints", "convert", FIXTURES / "coco_results.json", tmp_path / "out", "--to", "coco"],
        capsys,
    )
    assert code == 2 and err.count("\n") == 1 and "internal error" not in err, err


# --- argparse ---------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [["--frames", "-5:3"], ["--frames=-5:3"]])
def test_negative_frames_one_line(capsys, argv):
    code, err = _cli(["run", *argv, "--calib", "c", "--out", "o", "--keypoints", "k"], capsys)
    assert code == 2 and err.count("\n") == 1 and "START must be >= 0" in err, err


def test_usage_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["keypoints", "show", "x", "--frames", "-5"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "frames start at 0" in err, err
    with pytest.raises(SystemExit) as exit_:
        cli.main(["run", "--no-such-option"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "unrecognized" in err, err


def test_keypoint_show_on_hostile_files(tmp_path, capsys):
    root = tmp_path / "kp"
    (root / "cam01").mkdir(parents=True)
    f = root / "cam01" / "cam01_000000000000_keypoints.json"
    for text in ('{"people": [{"pose_keypoints_2d": 5}]}', "[" * 30000, '{"people": [1e400x'):
        f.write_text(text)
        code, err = _cli(["keypoints", "show", root], capsys)
        assert code == 2 and err.count("\n") == 1 and str(f) in err, err
    f.write_text(json.dumps({"people": [{"pose_keypoints_2d": BODY25}]}).replace("100.0", "NaN"))
    code, _ = _cli(["keypoints", "show", root], capsys)
    assert code == 0
    np.testing.assert_array_equal(read_keypoints_dir(root)[0].views[0][0].keypoints[0], 0)
