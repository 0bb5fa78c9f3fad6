import json
import logging
from pathlib import Path

import numpy as np
import pytest

from closecap.errors import InputError
from closecap.io.openpose import openpose_name, read_openpose_frame, write_openpose_frame
from closecap.io.results import ResultsFile, read_results_json, write_results_json
from closecap.types import Person2D

FIXTURES = Path(__file__).resolve().parent / "data" / "io"

# COCO23 keypoints of the first person in every fixture file (see tests/data/io/README.md).
PERSON_XY = np.array(
    [
        [500, 200],
        [510, 190],
        [490, 190],
        [525, 195],
        [475, 195],
        [550, 260],
        [450, 260],
        [570, 340],
        [430, 340],
        [580, 420],
        [420, 420],
        [535, 430],
        [465, 430],
        [540, 560],
        [460, 560],
        [545, 690],
        [455, 690],
        [560, 705],
        [570, 700],
        [540, 700],
        [440, 705],
        [430, 700],
        [460, 700],
    ],
    float,
)
PERSON_C = np.round(np.linspace(0.95, 0.55, 23), 3)


def test_read_body25_fixture():
    people = read_openpose_frame(FIXTURES / "openpose_body25_keypoints.json")
    assert len(people) == 2
    p = people[0]
    assert p.keypoints.shape == (23, 3)
    np.testing.assert_allclose(p.keypoints[:, :2], PERSON_XY)
    np.testing.assert_allclose(p.keypoints[:, 2], PERSON_C)
    assert p.box is None
    assert p.score == pytest.approx(PERSON_C.mean())  # no score in OpenPose: mean confidence


def test_read_coco18_fixture_has_no_feet():
    (p,) = read_openpose_frame(FIXTURES / "openpose_coco18_keypoints.json")
    np.testing.assert_allclose(p.keypoints[:17, :2], PERSON_XY[:17])
    assert (p.keypoints[17:] == 0).all()


def test_read_alphapose_results_natural_order_and_box():
    frames = read_results_json(FIXTURES / "alphapose-results.json")
    assert [f[0] for f in frames] == ["frame_2.jpg", "frame_10.jpg"]
    assert [len(f[1]) for f in frames] == [2, 1]
    p = frames[1][1][0]
    np.testing.assert_allclose(p.keypoints[:, :2], PERSON_XY)
    x0, y0 = PERSON_XY.min(0) - 10
    x1, y1 = PERSON_XY.max(0) + 10
    np.testing.assert_allclose(p.box, [x0, y0, x1, y1])  # x, y, w, h -> corners
    assert p.score == 2.5
    assert ResultsFile(FIXTURES / "alphapose-results.json").style == "alphapose"


def test_read_coco_results_int_ids_and_category_filter():
    res = ResultsFile(FIXTURES / "coco_results.json")
    assert res.style == "coco" and res.image_ids == [3, 7]
    (p,) = res.frame(0)  # the category-2 entry is skipped
    np.testing.assert_allclose(p.keypoints[:17, :2], PERSON_XY[:17])
    assert (p.keypoints[17:, 2] == 0).all() and p.score == 0.88
    assert res.layouts_found == {"coco17"}


def _person(seed=0, box=True):
    rng = np.random.default_rng(seed)
    k = np.concatenate([rng.uniform(0, 1000, (23, 2)), rng.uniform(0.1, 1, (23, 1))], 1)
    return Person2D(
        keypoints=k, box=np.array([1.0, 2.0, 300.0, 400.0]) if box else None, score=0.75
    )


@pytest.mark.parametrize("layout", ["body25", "coco17", "coco18", "halpe26"])
def test_openpose_write_read_round_trip(tmp_path, layout):
    people = [_person(0), _person(1, box=False)]
    path = write_openpose_frame(tmp_path / "v" / openpose_name("cam01", 12), people, layout)
    assert path.name == "cam01_000000000012_keypoints.json"
    doc = json.loads(path.read_text())
    n = {"body25": 75, "coco17": 51, "coco18": 54, "halpe26": 78}[layout]
    assert len(doc["people"][0]["pose_keypoints_2d"]) == n
    back = read_openpose_frame(path)
    keep = slice(0, 23) if layout in ("body25", "halpe26") else slice(0, 17)
    for a, b in zip(people, back, strict=True):
        np.testing.assert_allclose(b.keypoints[keep], a.keypoints[keep])
        assert b.score == 0.75
    np.testing.assert_array_equal(back[0].box, people[0].box)
    assert back[1].box is None


def test_results_write_read_round_trip(tmp_path):
    frames = [(f"img_{i}.jpg", [_person(i)]) for i in (1, 2, 10)]
    path = write_results_json(tmp_path / "r.json", frames, layout="halpe26", style="alphapose")
    back = read_results_json(path)
    assert [b[0] for b in back] == ["img_1.jpg", "img_2.jpg", "img_10.jpg"]
    for (_, a), (_, b) in zip(frames, back, strict=True):
        np.testing.assert_allclose(b[0].keypoints, a[0].keypoints)
        np.testing.assert_allclose(b[0].box, a[0].box)


# ---- bad input: one-line errors naming the file and the fix ----


def _check_error(err, path):
    msg = str(err.value)
    assert str(path) in msg and "\n" not in msg and err.value.fix


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found") as err:
        read_openpose_frame(tmp_path / "nope_keypoints.json")
    _check_error(err, tmp_path / "nope_keypoints.json")


def test_malformed_json(tmp_path):
    p = tmp_path / "a_keypoints.json"
    p.write_text('{"people": [ {"pose_keypoints_2d": [1, 2')
    with pytest.raises(InputError, match="malformed JSON at line 1") as err:
        read_openpose_frame(p)
    _check_error(err, p)


def test_binary_file_is_unreadable(tmp_path):
    p = tmp_path / "b_keypoints.json"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(InputError) as err:
        read_openpose_frame(p)
    _check_error(err, p)


def test_length_matching_no_layout(tmp_path):
    p = tmp_path / "c_keypoints.json"
    p.write_text(json.dumps({"people": [{"pose_keypoints_2d": [1.0] * 60}]}))
    with pytest.raises(InputError, match="60 numbers, which matches no keypoint layout") as err:
        read_openpose_frame(p)
    _check_error(err, p)
    assert "75 (body25)" in str(err.value)


def test_layout_override(tmp_path):
    p = tmp_path / "d_keypoints.json"
    p.write_text(json.dumps({"people": [{"pose_keypoints_2d": [1.0] * 51}]}))
    assert len(read_openpose_frame(p, layout="coco")) == 1
    with pytest.raises(InputError, match="needs 75"):
        read_openpose_frame(p, layout="body25")


def test_not_an_openpose_file(tmp_path):
    p = tmp_path / "e_keypoints.json"
    p.write_text(json.dumps({"cameras": []}))
    with pytest.raises(InputError, match='no "people" list'):
        read_openpose_frame(p)


def test_nan_keypoints_become_confidence_zero(tmp_path, caplog):
    vals = [100.0, 200.0, 0.9] * 25
    vals[5 * 3] = float("nan")  # LShoulder x
    vals[2 * 3 + 2] = float("inf")  # RShoulder confidence
    p = tmp_path / "f_keypoints.json"
    p.write_text(json.dumps({"people": [{"pose_keypoints_2d": vals}]}))  # json writes NaN
    with caplog.at_level(logging.WARNING):
        (person,) = read_openpose_frame(p)
    assert "NaN" in caplog.text and str(p) in caplog.text
    np.testing.assert_array_equal(person.keypoints[5], [0, 0, 0])  # left shoulder
    np.testing.assert_array_equal(person.keypoints[6], [0, 0, 0])  # right shoulder
    assert np.isfinite(person.keypoints).all() and person.keypoints[0, 2] == 0.9


def test_absurd_values_are_not_detections(tmp_path, caplog):
    vals = [100.0, 200.0, 0.9] * 25
    vals[0:3] = [1e9, 5.0, 0.8]  # Nose far outside any image
    vals[3 * 2 + 2] = 87.0  # RShoulder confidence on a 0-100 scale
    p = tmp_path / "h_keypoints.json"
    p.write_text(json.dumps({"people": [{"pose_keypoints_2d": vals}]}))
    with caplog.at_level(logging.WARNING):
        (person,) = read_openpose_frame(p)
    np.testing.assert_array_equal(person.keypoints[0], [0, 0, 0])
    assert person.keypoints[6, 2] == 1.0 and person.keypoints[:, 2].max() == 1.0
    assert "100000 px" in caplog.text and "clipped to 1" in caplog.text


def test_empty_people_and_empty_pose_lists(tmp_path):
    p = tmp_path / "g_keypoints.json"
    p.write_text(json.dumps({"version": 1.3, "people": [{"pose_keypoints_2d": []}]}))
    assert read_openpose_frame(p) == ()


def test_results_entry_without_keypoints(tmp_path):
    p = tmp_path / "r.json"
    p.write_text(json.dumps([{"image_id": 1, "keypoints": [0] * 51}, {"image_id": 2}]))
    with pytest.raises(InputError, match="entry 1"):
        ResultsFile(p)
