import json

import numpy as np
import pytest

from closecap.errors import InputError
from closecap.io.easymocap import (
    frame_file,
    read_keypoints3d_frame,
    read_smpl_dir,
    read_smpl_frame,
    write_keypoints3d_frame,
    write_smpl_frame,
)
from closecap.io.layouts import to_coco23
from closecap.types import BodyParams, FrameBodies


def _bodies(frame, n=2, seed=0, dtype=np.float64):
    rng = np.random.default_rng(seed)
    people = tuple(
        BodyParams(
            id=i + 3,
            poses=np.concatenate([[0, 0, 0], rng.normal(0, 0.3, 69)]).astype(dtype),
            shapes=rng.normal(0, 1, 10).astype(dtype),
            Rh=rng.normal(0, 1, 3).astype(dtype),
            Th=(rng.normal(0, 1, 3) * 1e3).astype(dtype),  # far from the origin: km scale
        )
        for i in range(n)
    )
    return FrameBodies(frame=frame, people=people)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_smpl_round_trip_exact(tmp_path, dtype):
    fb = _bodies(12, dtype=dtype)
    path = write_smpl_frame(tmp_path, fb)
    assert path == tmp_path / "smpl" / "000012.json"
    doc = json.loads(path.read_text())
    assert [d["id"] for d in doc] == [3, 4]
    assert len(doc[0]["Rh"]) == 1 and len(doc[0]["Rh"][0]) == 3  # [[x, y, z]]
    assert len(doc[0]["poses"][0]) == 72 and len(doc[0]["shapes"][0]) == 10
    back = read_smpl_frame(path)
    assert back.frame == 12 and len(back.people) == 2
    for a, b in zip(fb.people, back.people, strict=True):
        assert a.id == b.id
        for key in ("poses", "shapes", "Rh", "Th"):
            np.testing.assert_array_equal(getattr(b, key), getattr(a, key).astype(float))


def test_reads_easymocap_flat_lists_and_extra_keys(tmp_path):
    p = tmp_path / "000005.json"
    p.write_text(
        json.dumps(
            [
                {
                    "id": 1,
                    "Rh": [0.1, 0.2, 0.3],
                    "Th": [[1, 2, 3]],
                    "poses": [[0.0] * 72],
                    "shapes": [[0.0] * 10],
                    "expression": [[0.0] * 10],
                }
            ]
        )
    )
    fb = read_smpl_frame(p)
    assert fb.frame == 5 and fb.people[0].id == 1
    np.testing.assert_array_equal(fb.people[0].Rh, [0.1, 0.2, 0.3])
    assert "expression" in fb.people[0].extra


def test_refuses_nan_parameters(tmp_path):
    fb = _bodies(0)
    bad = FrameBodies(
        0,
        (
            BodyParams(
                0,
                fb.people[0].poses,
                fb.people[0].shapes,
                np.array([np.nan, 0, 0]),
                fb.people[0].Th,
            ),
        ),
    )
    with pytest.raises(ValueError, match="NaN"):
        write_smpl_frame(tmp_path, bad)
    assert not frame_file(tmp_path, "smpl", 0).exists()


def test_keypoints3d_from_coco23_is_body25(tmp_path):
    rng = np.random.default_rng(3)
    coco = np.concatenate([rng.normal(0, 1, (23, 3)), rng.uniform(0.2, 1, (23, 1))], 1)
    coco[0, 3] = np.nan  # an uncomputable nose becomes confidence 0, not NaN in the file
    path = write_keypoints3d_frame(tmp_path, 7, {1: coco, 0: coco * 2})
    assert path == tmp_path / "keypoints3d" / "000007.json"
    doc = json.loads(path.read_text())
    assert [d["id"] for d in doc] == [0, 1] and len(doc[1]["keypoints3d"]) == 25
    back = read_keypoints3d_frame(path)
    b = back[1]
    assert b.shape == (25, 4)
    np.testing.assert_array_equal(b[0], [0, 0, 0, 0])
    np.testing.assert_allclose(b[1, :3], coco[[5, 6], :3].mean(0))  # Neck
    np.testing.assert_allclose(b[8, :3], coco[[11, 12], :3].mean(0))  # MidHip
    np.testing.assert_allclose(b[1, 3], coco[[5, 6], 3].min())
    back_coco = to_coco23(b, "body25")
    np.testing.assert_array_equal(back_coco[1:], coco[1:])


def test_read_smpl_dir_in_frame_order(tmp_path):
    for f in (10, 2, 1):
        write_smpl_frame(tmp_path, _bodies(f, n=1, seed=f))
    assert [fb.frame for fb in read_smpl_dir(tmp_path)] == [1, 2, 10]
    with pytest.raises(InputError, match="no smpl/ folder"):
        list(read_smpl_dir(tmp_path / "smpl"))


def test_bad_files(tmp_path):
    p = tmp_path / "000001.json"
    p.write_text(json.dumps({"id": 0}))
    with pytest.raises(InputError, match="expected a list"):
        read_smpl_frame(p)
    p.write_text(
        json.dumps([{"id": 0, "Rh": [[0, 0]], "Th": [[0, 0, 0]], "poses": [[0]], "shapes": [[0]]}])
    )
    with pytest.raises(InputError, match="Rh and Th need 3"):
        read_smpl_frame(p)
    p.write_text(json.dumps([{"id": 0, "Rh": [[0, 0, 0]]}]))
    with pytest.raises(InputError, match='no "Th"') as err:
        read_smpl_frame(p)
    assert str(p) in str(err.value)
    p.write_text(json.dumps([{"id": 0, "keypoints3d": [[0, 0]] * 25}]))
    with pytest.raises(InputError, match="rows of x, y, z"):
        read_keypoints3d_frame(p)
