"""The real YOLO11n-pose on real frames (skipped without onnx/onnxruntime, the weights or data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

from closecap.detect.geometry import input_size_for, letterbox_geometry, letterbox_image  # noqa: E402
from closecap.detect.weights import GRAPH_VERSION  # noqa: E402
from closecap.errors import InputError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data"
VIDEOS = DATA / "pose2sim" / "Demo_MultiPerson" / "videos"
FIXTURES = Path(__file__).resolve().parent / "data" / "detect"

pytestmark = [pytest.mark.slow, pytest.mark.needs_data]


@pytest.fixture(scope="module")
def weights():
    from closecap.detect.weights import find_weights

    try:
        return find_weights()
    except InputError:
        pytest.skip("YOLO11n-pose weights not installed (closecap detect export)")


@pytest.fixture(scope="module")
def model(weights):
    from closecap.detect.torchzip import load_torch_zip
    from closecap.detect.yolo_graph import pose_model_from_checkpoint

    return pose_model_from_checkpoint(load_torch_zip(weights))


def _frame(cam: str, index: int) -> np.ndarray:
    if not VIDEOS.is_dir():
        pytest.skip("../shared/data is absent")
    from closecap.io.frames import open_views

    with open_views([VIDEOS / f"{cam}.mp4"]) as reader:
        return reader[index][0]


def test_checkpoint_tree(model):
    from closecap.detect.yolo_graph import model_info

    info = model_info(model)
    assert info.strides == (8.0, 16.0, 32.0)
    assert info.kpt_shape == (17, 3) and info.num_classes == 1
    layers = [m.type_name for _, m in model.child("model").children()]
    assert layers[9:11] == ["SPPF", "C2PSA"] and layers[-1] == "Pose"


def test_graph_matches_ultralytics_export(model):
    """Our torch-free ONNX graph equals ultralytics' own export on a real frame."""
    import onnxruntime as ort

    from closecap.detect.yolo_graph import build_pose_onnx

    ref = np.load(FIXTURES / "ultralytics_cam01_f30_640x384.npz")
    img = _frame("cam01", int(ref["frame"]))
    box = letterbox_geometry((img.shape[1], img.shape[0]), (384, 640))
    x = letterbox_image(img, box)
    sess = ort.InferenceSession(
        build_pose_onnx(model, 640, 384), providers=["CPUExecutionProvider"]
    )
    out = sess.run(None, {"images_bgr": x[None]})[0][0]
    assert out.shape == (56, 5040)
    got = out[:, ref["anchors"]]
    want = ref["values"]
    np.testing.assert_allclose(got[:4], want[:4], atol=5e-3)  # box, input pixels
    np.testing.assert_allclose(got[4], want[4], atol=1e-4)  # person score
    kp = (got[5:] - want[5:]).reshape(17, 3, -1)
    assert np.abs(kp[:, :2]).max() < 5e-3  # keypoint pixels
    assert np.abs(kp[:, 2]).max() < 1e-4  # visibility
    assert (want[4] > 0.25).sum() >= 10  # the fixture has people


def test_detects_both_participants_and_matches_fixture(weights, tmp_path):
    from closecap.detect import create_detector
    from closecap.io.openpose import read_openpose_frame

    det = create_detector("onnx", weights, cache=tmp_path)
    for cam, expected in (("cam03", 2), ("cam01", 3)):
        img = _frame(cam, 0)
        people = det.detect(img)
        assert len(people) == expected
        ref = read_openpose_frame(
            FIXTURES / "Demo_MultiPerson" / cam / f"{cam}_000000000000_keypoints.json"
        )
        assert len(ref) == expected
        for p, r in zip(people, ref, strict=True):
            assert p.keypoints.shape == (23, 3)
            assert p.score > 0.5
            ok = r.keypoints[:17, 2] > 0.5
            np.testing.assert_allclose(p.keypoints[:17][ok, :2], r.keypoints[:17][ok, :2], atol=0.5)
            x0, y0, x1, y1 = p.box
            assert 0 <= x0 < x1 <= img.shape[1] and 0 <= y0 < y1 <= img.shape[0]
            assert y1 - y0 > 300  # a whole standing person, not a fragment
    assert input_size_for((img.shape[1], img.shape[0])) in det._models  # portrait session
    # An empty grey image holds nobody.
    assert det.detect(np.full((1080, 1920, 3), 114, np.uint8)) == []


def test_export_writes_cached_onnx_for_each_size(weights, tmp_path):
    import onnx

    from closecap.detect.export import export_onnx

    (path,) = export_onnx(weights, [(384, 640)], cache=tmp_path)
    assert path.parent == tmp_path / "onnx" and path.name.endswith(
        f"_640x384_g{GRAPH_VERSION}.onnx"
    )
    model = onnx.load(str(path))
    dims = [d.dim_param or d.dim_value for d in model.graph.input[0].type.tensor_type.shape.dim]
    assert dims == ["batch", 640, 384, 3]  # dynamic batch: the views of one frame in one call
    mtime = path.stat().st_mtime_ns
    assert export_onnx(weights, [(384, 640)], cache=tmp_path) == [path]  # kept, not redone
    assert path.stat().st_mtime_ns == mtime


def test_torch_backend_agrees_with_onnx(weights, tmp_path):
    pytest.importorskip("ultralytics")
    from closecap.detect import create_detector

    img = _frame("cam04", 40)
    a = create_detector("torch", weights, device="cpu").detect(img)
    b = create_detector("onnx", weights, cache=tmp_path).detect(img)
    assert len(a) == len(b) == 2
    for p, q in zip(a, b, strict=True):
        assert abs(p.score - q.score) < 1e-3
        np.testing.assert_allclose(p.keypoints[:17, :2], q.keypoints[:17, :2], atol=2.0)
        np.testing.assert_allclose(p.box, q.box, atol=2.0)
