import json
import re
from pathlib import Path

import numpy as np
import pytest

from closecap.io import layouts as L
from closecap.keypoints import COCO23_NAMES

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _canonical(name: str) -> str:
    """'LBigToe' / 'lShoulder' -> 'left_big_toe' / 'left_shoulder'."""
    m = re.match(r"^([LlRr])(?=[A-Z])(.*)$", name)
    side = ""
    if m:
        side = "left_" if m.group(1) in "Ll" else "right_"
        name = m.group(2)
    snake = re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()
    return side + snake


def _derived_table(names):
    idx = {_canonical(n): i for i, n in enumerate(names)}
    return np.array([idx.get(n, -1) for n in COCO23_NAMES])


@pytest.mark.parametrize("layout", ["body25", "coco18", "coco17", "halpe26", "panoptic19"])
def test_explicit_tables_agree_with_joint_names(layout):
    names = L.LAYOUTS[layout].names
    assert len(names) == L.LAYOUTS[layout].num_keypoints
    np.testing.assert_array_equal(L.to_coco23_table(layout), _derived_table(names))


@pytest.mark.parametrize("layout", ["body25", "coco18", "coco17", "halpe26", "panoptic19"])
def test_from_coco23_tables_agree_with_names(layout):
    names = [_canonical(n) for n in L.LAYOUTS[layout].names]
    kps = np.random.default_rng(0).random((23, 3)) + 0.1
    out = L.from_coco23(kps, layout)
    for k, n in enumerate(names):
        if n in COCO23_NAMES:
            np.testing.assert_array_equal(out[k], kps[COCO23_NAMES.index(n)])
        elif n in ("neck",):
            np.testing.assert_allclose(out[k, :2], kps[[5, 6], :2].mean(0))
        elif n in ("mid_hip", "hip", "body_center"):
            np.testing.assert_allclose(out[k, :2], kps[[11, 12], :2].mean(0))
        else:
            assert n == "head" and (out[k] == 0).all()


def test_known_body25_rows():
    body = np.arange(75, dtype=float).reshape(25, 3)
    body[:, 2] = 0.5
    c = L.to_coco23(body, "body25")
    assert c.shape == (23, 3)
    np.testing.assert_array_equal(c[5], body[5])  # left shoulder
    np.testing.assert_array_equal(c[6], body[2])  # right shoulder
    np.testing.assert_array_equal(c[11], body[12])  # left hip
    np.testing.assert_array_equal(c[1], body[16])  # left eye
    np.testing.assert_array_equal(c[22], body[24])  # right heel


def test_missing_joints_are_zero_and_negative_conf_clamped():
    kps = np.ones((19, 4))
    kps[3, 3] = -1.0  # Panoptic's "missing" marker, on lShoulder
    c = L.to_coco23(kps, "panoptic19")
    assert (c[17:] == 0).all()
    assert c[5, 3] == 0.0 and c[6, 3] == 1.0


def test_coco23_to_body25_neck_midhip_min_confidence():
    kps = np.zeros((23, 3))
    kps[5] = [10, 20, 0.9]
    kps[6] = [30, 40, 0.4]
    kps[11] = [0, 100, 0.7]
    kps[12] = [20, 100, 0.8]
    kps[17:] = np.arange(18).reshape(6, 3) + 1
    b = L.coco23_to_body25(kps)
    np.testing.assert_allclose(b[1], [20, 30, 0.4])
    np.testing.assert_allclose(b[8], [10, 100, 0.7])
    np.testing.assert_array_equal(b[19:25], kps[17:23])


@pytest.mark.parametrize("layout", ["body25", "coco18", "coco17", "halpe26", "panoptic19"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_round_trip_batched(layout, dtype):
    rng = np.random.default_rng(1)
    coco = rng.random((4, 2, 23, 4)).astype(dtype)  # (F, P, 23, xyz+c)
    lay = L.to_coco23(L.from_coco23(coco, layout), layout)
    have = L.to_coco23_table(layout) >= 0
    np.testing.assert_allclose(lay[..., have, :], coco[..., have, :], rtol=1e-6)
    assert (lay[..., ~have, :] == 0).all()


def test_detect_layout_by_length():
    assert L.detect_layout(75) == "body25"
    assert L.detect_layout(54) == "coco18"
    assert L.detect_layout(51) == "coco17"
    assert L.detect_layout(78) == "halpe26"
    assert L.detect_layout(69) == "coco23"
    assert L.detect_layout(408) == "halpe136"
    assert L.detect_layout(60) is None and L.detect_layout(74) is None
    assert L.get_layout("BODY_25").name == "body25"
    assert L.get_layout("AlphaPose").name == "halpe26"
    with pytest.raises(ValueError, match="unknown"):
        L.get_layout("mpii")


def test_wrong_shape_raises():
    with pytest.raises(ValueError, match="25 keypoints"):
        L.to_coco23(np.zeros((17, 3)), "body25")


def test_convert_body25_to_coco18_keeps_neck():
    body = np.random.default_rng(2).random((25, 3))
    c18 = L.convert(body, "body25", "coco18")
    np.testing.assert_array_equal(c18[2], body[2])  # RShoulder same index in both
    np.testing.assert_array_equal(c18[8], body[9])  # RHip
    np.testing.assert_allclose(c18[1, :2], body[[2, 5], :2].mean(0))


@pytest.mark.needs_data
def test_panoptic_joints19_left_right_on_real_skeletons():
    """Nose lies in front of the shoulders: forward = (left - right shoulder) x up."""
    folder = DATA / "panoptic" / "160906_band1" / "hdPose3d_stage1_coco19"
    files = sorted(folder.glob("body3DScene_*.json")) if folder.is_dir() else []
    if not files:
        pytest.skip("Panoptic band1 skeletons not available")
    checked = 0
    for f in files[:5]:
        for body in json.loads(f.read_text())["bodies"]:
            j = np.asarray(body["joints19"], float).reshape(19, 4)
            c = L.to_coco23(j, "panoptic19")
            up = np.array([0.0, -1.0, 0.0])  # Panoptic's y axis points down
            forward = np.cross(c[5, :3] - c[6, :3], up)
            neck = 0.5 * (c[5, :3] + c[6, :3])
            assert np.dot(c[0, :3] - neck, forward) > 0
            assert c[0, 1] < c[15, 1] and c[0, 1] < c[16, 1]  # nose above ankles
            checked += 1
    assert checked >= 5
