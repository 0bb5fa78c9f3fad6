"""INT8 graphs (closecap.detect.quantize), the batched views path and the precision options.

CI covers the code paths with the tiny synthetic pose model of test_detect_graph (no
weights); the checks with the real YOLO11n-pose run when its weights are in the cache.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxruntime.quantization")

from test_detect_graph import tiny_model  # noqa: E402

from closecap.cli import main  # noqa: E402
from closecap.detect import DetectConfig, create_detector  # noqa: E402
from closecap.detect.quantize import (  # noqa: E402
    DEFAULT_RECIPE,
    Int8Recipe,
    attention_nodes,
    calibrate_ranges,
    calibration_images,
    conv_depths,
    float_nodes,
    merge_ranges,
    name_nodes,
    quantize_pose_onnx,
    stem_nodes,
)
from closecap.detect.yolo_graph import build_pose_onnx  # noqa: E402
from closecap.detect.yolo_onnx import YoloOnnxDetector  # noqa: E402
from closecap.errors import InputError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "demo" / "videos"
RNG = np.random.default_rng(11)
H, W = 64, 96


@pytest.fixture(scope="module")
def tiny_float() -> bytes:
    return build_pose_onnx(tiny_model(), H, W)


def _session(model: bytes):
    return ort.InferenceSession(model, providers=["CPUExecutionProvider"])


def _smooth_images(n: int) -> np.ndarray:
    """Calibration-like inputs: smooth random colour fields (not white noise)."""
    import cv2

    small = RNG.integers(0, 256, (n, H // 8, W // 8, 3), dtype=np.uint8)
    return np.stack([cv2.resize(s, (W, H), interpolation=cv2.INTER_CUBIC) for s in small])


def test_conv_depths_find_the_decoding_tail(tiny_float):
    import onnx

    model = onnx.load_from_string(tiny_float)
    name_nodes(model)
    assert all(n.name for n in model.graph.node)
    depth = conv_depths(model)
    ops = {n.name: n.op_type for n in model.graph.node}
    tail = [n for n, d in depth.items() if d == 0]
    assert "output0" in tail and not any(ops[n] == "Conv" for n in tail)
    assert {"Softmax", "Sigmoid", "ReduceSum"} <= {ops[n] for n in tail}  # DFL and scores
    last = [n for n, d in depth.items() if d == 1 and ops[n] == "Conv"]
    assert len(last) == 3 * 2  # box, score and keypoint prediction convs of 2 levels
    assert set(float_nodes(model, "decode")) == set(tail)
    assert set(float_nodes(model, "head")) >= set(tail) | set(last)
    assert float_nodes(model, "none") == []


def test_quantize_tiny_graph_runs_batched_and_keeps_the_head_float(tiny_float):
    import onnx

    images = _smooth_images(12)
    q = quantize_pose_onnx(tiny_float, images, keep_float="head", stem=0, attention=False)
    model = onnx.load_from_string(q)
    ops = [n.op_type for n in model.graph.node]
    assert ops.count("QuantizeLinear") > 5 and "DequantizeLinear" in ops
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["precision"] == "int8" and meta["int8_keep_float"] == "head"
    assert meta["int8_recipe"] == "head=head,w=int8,minmax,stem=0"
    # Weights int8 per output channel (a scale per channel on the conv weights).
    scales = [
        onnx.numpy_helper.to_array(t)
        for t in model.graph.initializer
        if t.name.endswith("_scale") and len(t.dims) == 1 and t.dims[0] > 1
    ]
    assert scales
    # The last convolutions stay float: their weights feed Conv without a DequantizeLinear.
    produced_by = {o: n for n in model.graph.node for o in n.output}
    float_convs = [
        n
        for n in model.graph.node
        if n.op_type == "Conv"
        and (n.input[1] not in produced_by or produced_by[n.input[1]].op_type != "DequantizeLinear")
    ]
    assert len(float_convs) == 6
    x = images[:3]
    want = _session(tiny_float).run(None, {"images_bgr": x})[0]
    got = _session(q).run(None, {"images_bgr": x})[0]  # dynamic batch survives quantization
    assert got.shape == want.shape == (3, 56, (H // 8) * (W // 8) + (H // 16) * (W // 16))
    scores = slice(4, 5)
    err = np.abs(got[:, scores] - want[:, scores])
    assert float(np.median(err)) < 0.05 * max(float(np.ptp(want[:, scores])), 1e-3)
    corr = np.corrcoef(got[:, 5:].ravel(), want[:, 5:].ravel())[0, 1]
    assert corr > 0.95  # keypoint decoding of a quantized backbone, same picture


def _float_convs(model) -> list[str]:
    produced_by = {o: n for n in model.graph.node for o in n.output}
    return [
        n.name
        for n in model.graph.node
        if n.op_type == "Conv"
        and (n.input[1] not in produced_by or produced_by[n.input[1]].op_type != "DequantizeLinear")
    ]


def test_ranges_of_one_size_quantize_another(tiny_float):
    """The builder names tensors alike at every input size: ranges calibrated on one
    size's graph make the int8 graph of another size (a window's), no calibration."""
    import onnx

    images = _smooth_images(8)
    ranges = calibrate_ranges(tiny_float, images)
    assert ranges and all(lo <= hi for lo, hi in ranges.values())
    both = merge_ranges(ranges, {k: (lo - 1, hi) for k, (lo, hi) in ranges.items()})
    assert all(both[k] == (lo - 1, hi) for k, (lo, hi) in ranges.items())
    same = quantize_pose_onnx(tiny_float, ranges)
    x = images[:3]
    a = _session(tiny_float).run(None, {"images_bgr": x})[0]
    b = _session(same).run(None, {"images_bgr": x})[0]
    assert np.corrcoef(a[:, 5:].ravel(), b[:, 5:].ravel())[0, 1] > 0.95
    other = build_pose_onnx(tiny_model(), 32, 64)  # (h, w) of a window
    q = onnx.load_from_string(quantize_pose_onnx(other, ranges))

    # Every activation gets the uint8 step and zero point it gets at the calibrated size.
    def steps(model) -> dict:
        inits = {t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer}
        return {
            n.input[0]: (float(inits[n.input[1]]), int(inits[n.input[2]]))
            for n in model.graph.node
            if n.op_type == "QuantizeLinear" and n.input[0] in ranges
        }

    mine, ref = steps(q), steps(onnx.load_from_string(same))
    assert len(mine) > 20 and mine == {k: ref[k] for k in mine}
    named = onnx.load_from_string(other)
    name_nodes(named)
    # The default recipe: head branches, the stem and the attention block float.
    want = set(float_nodes(named, DEFAULT_RECIPE)) & set(_float_convs(named))
    assert set(_float_convs(q)) == want
    attn = [n for n in attention_nodes(named) if n in want]
    assert len(attn) == 5 and stem_nodes(named, 1)[2] in want
    y = np.ascontiguousarray(x[:, :32, :64])
    assert _session(q.SerializeToString()).run(None, {"images_bgr": y})[0].shape == (3, 56, 40)
    # A range missing for a tensor leaves its nodes float rather than guessed.
    some = dict(list(ranges.items())[: len(ranges) // 2])
    assert len(_float_convs(onnx.load_from_string(quantize_pose_onnx(other, some)))) > len(want)


def test_bad_keep_float_and_method(tiny_float):
    with pytest.raises(ValueError, match="keep_float"):
        quantize_pose_onnx(tiny_float, _smooth_images(2), keep_float="all")
    with pytest.raises(ValueError, match="method"):
        quantize_pose_onnx(tiny_float, _smooth_images(2), method="entropy-ish")
    with pytest.raises(ValueError, match="weights"):
        Int8Recipe(weights="int4")


def test_calibration_images_from_videos_and_folders(tmp_path):
    import cv2

    got = calibration_images([DEMO / "cam01.mp4", DEMO / "cam02.mp4"], (W, H), limit=4)
    assert got.shape == (4, H, W, 3) and got.dtype == np.uint8
    # Portrait frames letterboxed into a landscape input: grey bars left and right.
    assert (got[:, :, :10] == 114).all() and got[:, :, W // 2].std() > 5
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((30, 40, 3), 60 * i, np.uint8))
    assert calibration_images([folder], (W, H), limit=8).shape == (3, H, W, 3)
    with pytest.raises(InputError, match="not found"):
        calibration_images([tmp_path / "missing"], (W, H))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no calibration frame"):
        calibration_images([tmp_path / "empty"], (W, H))


def _frame_images(frame: int = 30) -> list[np.ndarray]:
    from closecap.io.frames import open_views

    with open_views(sorted(DEMO.glob("*.mp4"))) as reader:
        return reader[frame]


def _same_people(a, b, tol=1e-3):
    assert len(a) == len(b)
    for pa, pb in zip(a, b, strict=True):
        assert len(pa) == len(pb)
        for p, q in zip(pa, pb, strict=True):
            np.testing.assert_allclose(p.keypoints, q.keypoints, atol=tol)
            np.testing.assert_allclose(p.box, q.box, atol=tol)
            assert abs(p.score - q.score) < 1e-4


@pytest.mark.parametrize("sessions", [1, 2])
def test_batched_equals_per_image_tiny_graph(tmp_path, tiny_float, sessions):
    path = tmp_path / "tiny.onnx"
    path.write_bytes(tiny_float)
    det = YoloOnnxDetector(path, DetectConfig(conf=0.3), threads=2, sessions=sessions)
    assert len(det._fixed.sessions) == sessions and det._fixed.dynamic_batch
    frames = _frame_images()
    images = [f[::8, ::8].copy() for f in frames] + [np.ascontiguousarray(frames[0][:96, :160])]
    batched = det.detect_batch(images)  # two image sizes: two calls
    single = [det.detect(img) for img in images]
    assert sum(len(p) for p in single) > 0
    _same_people(batched, single)
    # A single image runs on a session with all the threads (made on first use).
    assert (det._fixed._single is not None) == (sessions > 1)
    assert len(det.timings) == 2 * len(images)


def _clips(folder: Path, frames: int = 3) -> list[Path]:
    """The demo's 4 views, first ``frames`` frames, at 136x240 (MJPG): a short real input."""
    import cv2

    from closecap.io.frames import open_views

    folder.mkdir()
    paths = [folder / f"cam0{k + 1}.avi" for k in range(4)]
    writers = [
        cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 25, (136, 240)) for p in paths
    ]
    with open_views(sorted(DEMO.glob("*.mp4"))) as reader:
        for i in range(frames):
            for w, img in zip(writers, reader[i], strict=True):
                w.write(cv2.resize(img, (136, 240), interpolation=cv2.INTER_AREA))
    for w in writers:
        w.release()
    return paths


def test_runner_batched_writes_the_same_files_as_view_by_view(tmp_path, tiny_float):
    from closecap.detect.runner import detect_sequence, detect_views
    from closecap.io.keypoints import read_keypoints_dir

    path = tmp_path / "tiny.onnx"
    path.write_bytes(tiny_float)
    det = create_detector("onnx", path, DetectConfig(conf=0.3), threads=2)
    calls = []
    inner = det.detect_batch
    det.detect_batch = lambda imgs: calls.append(len(imgs)) or inner(imgs)
    videos = _clips(tmp_path / "clips")
    a = detect_views(videos, det, tmp_path / "a", progress=False, batch=True)
    assert calls == [4, 4, 4]  # one call per frame, the 4 views together
    b = detect_views(videos, det, tmp_path / "b", progress=False, batch=False)
    assert a.written == b.written == 12 and calls == [4, 4, 4]
    ra, rb = read_keypoints_dir(tmp_path / "a"), read_keypoints_dir(tmp_path / "b")
    assert sum(len(v) for f in ra for v in f.views) > 0
    assert [len(v) for f in ra for v in f.views] == [len(v) for f in rb for v in f.views]
    for fa, fb in zip(ra, rb, strict=True):
        for va, vb in zip(fa.views, fb.views, strict=True):
            for p, q in zip(va, vb, strict=True):
                np.testing.assert_allclose(p.keypoints, q.keypoints, atol=0.011)
    # A rerun with one view's frame 1 deleted redoes only that image.
    next((tmp_path / "a" / "cam02").glob("*000001_keypoints.json")).unlink()
    calls.clear()
    again = detect_views(videos, det, tmp_path / "a", progress=False)
    assert calls == [1] and again.written == 1
    # detect_sequence batches too.
    calls.clear()
    seq = list(detect_sequence(videos[:2], det))
    assert len(seq) == 3 and all(len(f.views) == 2 for f in seq) and calls == [2, 2, 2]


def _real_weights():
    from closecap.detect.weights import find_weights

    try:
        return find_weights()
    except InputError:
        pytest.skip("YOLO11n-pose weights not in the cache (closecap detect export)")


def test_real_weights_batched_equals_per_image():
    det = create_detector("onnx", _real_weights(), threads=2)
    frames = _frame_images(50)
    batched = det.detect_batch(frames)
    assert [len(p) for p in batched] == [3, 3, 2, 2]  # the 2 people, the bystander in cam01/02
    _same_people(batched, [det.detect(img) for img in frames])


@pytest.mark.slow
def test_real_weights_int8_export_and_detector(tmp_path):
    from closecap.detect.export import export_onnx
    from closecap.detect.weights import onnx_path

    weights = _real_weights()
    size = (128, 224)  # (w, h): a 224 px long side keeps the test short
    (path,) = export_onnx(
        weights, [size], cache=tmp_path, precision="int8", calib=[DEMO], calib_frames=4
    )
    assert path == onnx_path(weights, size, tmp_path, "int8") and "_int8v" in path.name
    assert onnx_path(weights, size, tmp_path).is_file()  # the float source too
    cfg = DetectConfig(long_side=224)
    int8 = create_detector("onnx", weights, cfg, cache=tmp_path, precision="int8")
    fp32 = create_detector("onnx", weights, cfg, cache=tmp_path)
    frames = _frame_images(50)
    a, b = fp32.detect_batch(frames), int8.detect_batch(frames)
    assert int8._models[size].precision == "int8" and fp32._models[size].precision == "fp32"
    assert sum(map(len, a)) >= 8 and abs(sum(map(len, a)) - sum(map(len, b))) <= 1
    # The int8 .onnx given directly is accepted as int8 and refused as fp32.
    assert create_detector("onnx", path, cfg, precision="int8").detect(frames[0])
    with pytest.raises(InputError, match="int8 graph, not fp32"):
        create_detector("onnx", path, cfg)


@pytest.mark.slow
def test_int8_graphs_of_window_sizes_share_one_calibration(tmp_path, monkeypatch):
    """Ranges are calibrated once (at the default sizes) and kept in the cache; the int8
    graph of any other size (a window's) is made from them without calibrating again;
    new calibration frames drop the int8 graphs made with the old ranges."""
    import json

    import closecap.detect.export as export
    from closecap.detect.weights import int8_graphs, int8_ranges_path, onnx_path

    weights = _real_weights()
    calls = []
    real = export.calibrate_ranges
    monkeypatch.setattr(
        export, "calibrate_ranges", lambda *a, **k: calls.append(a[1].shape) or real(*a, **k)
    )
    sizes = [(128, 224), (192, 128)]  # (w, h) of two windows
    paths = export.export_onnx(
        weights, sizes, cache=tmp_path, precision="int8", calib=[DEMO], calib_frames=2
    )
    assert [p.name for p in paths] == [onnx_path(weights, s, tmp_path, "int8").name for s in sizes]
    assert calls == [(4, 640, 384, 3), (4, 384, 640, 3)]  # a frame per view, 2 sizes, once
    doc = json.loads(int8_ranges_path(weights, tmp_path).read_text())
    assert doc["calibration"]["frames"] == 2 and len(doc["ranges"]) > 300
    # A detector asking for another window size makes its graph from the cached ranges.
    det = create_detector("onnx", weights, cache=tmp_path, precision="int8")
    model = det.model_at((64, 96))
    assert model.precision == "int8" and len(calls) == 2
    assert len(int8_graphs(weights, tmp_path)) == 3
    # Calibration frames without --force: the cached ranges stay.
    export.export_onnx(weights, [(96, 64)], cache=tmp_path, precision="int8", calib=[DEMO])
    assert len(calls) == 2 and len(int8_graphs(weights, tmp_path)) == 4
    # Recalibrating (--force) drops the graphs made with the old ranges.
    export.export_onnx(
        weights, sizes[:1], tmp_path, force=True, precision="int8", calib=[DEMO], calib_frames=1
    )
    assert len(calls) == 4 and [p.name for p in int8_graphs(weights, tmp_path)] == [paths[0].name]


def test_precision_option_reaches_the_detector(tmp_path, monkeypatch):
    import closecap.detect as detect_pkg

    seen = {}

    class Stop(Exception):
        pass

    def fake(*args, **kwargs):
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(detect_pkg, "create_detector", fake)
    with pytest.raises(Stop):
        main(["--debug", "detect", "--videos", str(DEMO), "--out", str(tmp_path / "kp"),
              "--detector-precision", "int8"])  # fmt: skip
    assert seen["precision"] == "int8"
    seen.clear()
    with pytest.raises(Stop):
        main(["--debug", "detect", "--videos", str(DEMO), "--out", str(tmp_path / "kp")])
    assert seen["precision"] == "fp32"  # the default (int8 misses the keypoint target)
    # closecap run: the option and the TOML key, down to the detect stage.
    from closecap.commands.run import build_config
    from closecap.pipeline.run import stage_detect

    calib = ROOT / "examples" / "demo" / "calibration" / "Calib.qca.txt"
    toml = tmp_path / "run.toml"
    toml.write_text('[detect]\nprecision = "int8"\n')
    parser = __import__("closecap.cli", fromlist=["build_parser"]).build_parser()
    base = ["run", "--videos", str(DEMO), "--calib", str(calib), "--out", str(tmp_path / "o")]
    for extra in (["--detector-precision", "int8"], ["--config", str(toml)]):
        cfg = build_config(parser.parse_args(base + extra))
        assert cfg.detect.precision == "int8"
        cams = [type("Cam", (), {"name": p.stem})() for p in sorted(DEMO.glob("*.mp4"))]
        seen.clear()
        with pytest.raises(Stop):
            stage_detect(cfg, cams, tmp_path / "o", progress=False)
        assert seen["precision"] == "int8"


@pytest.mark.parametrize(
    "argv",
    [
        ["detect", "--videos", "{demo}", "--out", "{tmp}/kp", "--detector-precision", "int4"],
        ["detect", "export", "--precision", "int4"],
        [
            "run",
            "--videos",
            "{demo}",
            "--calib",
            "{demo}",
            "--out",
            "{tmp}/o",
            "--detector-precision",
            "int4",
        ],  # fmt: skip
    ],
)
def test_bad_precision_is_one_line_exit_2(tmp_path, capsys, argv):
    argv = [a.format(demo=DEMO, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "int4" in err and "fp32, int8" in err


def test_int8_needs_the_onnx_backend():
    with pytest.raises(InputError, match="onnx back-end"):
        create_detector("torch", precision="int8")
    with pytest.raises(InputError, match="unknown detector precision"):
        create_detector("onnx", precision="fp16")
