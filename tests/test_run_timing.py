"""Where a run's wall time goes (issue #22): its timing table has a row for every part of
the run (``setup`` from the process's start, the stages, ``quality``, ``report``, ``other``),
the detector is made while the views are probed, and the command line imports only the
command given."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from closecap import cli
from closecap.commands.run import build_config
from closecap.eval import rigs, synth
from closecap.eval.toybody import toy_body_model, write_toy_model
from closecap.io.openpose import read_openpose_frame
from closecap.pipeline.run import run_pipeline
from closecap.pipeline.timing import process_age, process_start

FRAMES = 6
ROWS = ["setup", "detect", "refine", "track", "fit", "export", "pictures", "quality", "report"]


class ReplayDetector:
    """Returns the scene's detections of the frame an image encodes in its first pixels;
    records the image sizes its sessions were loaded for (``model_for``)."""

    name = "replay"
    warmed: list[tuple[int, int]] = []

    def __init__(self, scene: Path, views: list[str]):
        self.scene, self.views = scene, views

    def model_for(self, size):
        ReplayDetector.warmed.append(tuple(size))

    def detect(self, image):
        v, f = int(image[0, 0, 0]), int(image[0, 1, 0])
        folder = self.scene / "keypoints" / self.views[v]
        return list(read_openpose_frame(sorted(folder.glob("*.json"))[f]))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("timing")
    model = toy_body_model()
    cams = rigs.select_views(rigs.ring_rig(8, size=(320, 240)), 4)
    sc = synth.procedural_scene(model, cams, frames=FRAMES, seed=3)
    synth.write_scene(sc, synth.render_detections(sc, seed=3), root / "scene")
    for v, cam in enumerate(cams):
        (root / "images" / cam.name).mkdir(parents=True)
        for f in range(FRAMES):
            img = np.full((cam.height, cam.width, 3), 90, np.uint8)
            img[0, 0], img[0, 1] = v, f
            cv2.imwrite(str(root / "images" / cam.name / f"{f:04d}.png"), img)
    write_toy_model(root / "toy.npz")
    return root, [c.name for c in cams]


@pytest.fixture
def replay(monkeypatch, scene):
    import closecap.detect as det

    root, names = scene
    ReplayDetector.warmed = []
    monkeypatch.setattr(
        det, "create_detector", lambda *a, **k: ReplayDetector(root / "scene", names)
    )


def _args(root: Path, out: Path, *extra: str) -> list[str]:
    return [
        "run", "--no-progress", "--images", str(root / "images"),
        "--calib", str(root / "scene" / "calib"), "--out", str(out),
        "--model", str(root / "toy.npz"), "--overlays", "thumbs", *extra,
    ]  # fmt: skip


def test_process_age_counts_from_the_start_of_the_process():
    age = process_age()
    assert age is not None and 0.0 <= age < 24 * 3600  # Linux: read from /proc
    assert process_start() <= time.perf_counter() - age + 0.05


def test_the_table_has_a_row_for_every_part_of_the_run(scene, replay, tmp_path):
    root, _ = scene
    parser = cli.build_parser()
    cfg = build_config(parser.parse_args(_args(root, tmp_path / "out")))
    earlier = time.perf_counter() - 1000.0  # a run that began 1000 s ago (its process's start)
    result = run_pipeline(cfg, progress=False, started=earlier)
    stages = [t.stage for t in result.timings]
    assert stages == [*ROWS, "other"]
    rows = {t.stage: t for t in result.timings}
    assert rows["setup"].seconds >= 1000.0  # from the start given, not from the call
    assert rows["other"].seconds >= 0.0
    # the table is what timings.json holds; the report's has every row but its own and "other"
    written = json.loads((tmp_path / "out" / "timings.json").read_text())
    assert [r["stage"] for r in written] == stages
    html = (tmp_path / "out" / "report.html").read_text()
    table = html[html.index("Time per stage") :]
    assert "<td>setup</td>" in table and "<td>quality</td>" in table
    assert "<td>other</td>" not in table


def test_the_detector_is_made_for_the_views_size_before_the_detect_stage(
    scene, replay, tmp_path, monkeypatch
):
    import closecap.pipeline.run as run_mod

    root, _ = scene
    opened = []
    real = run_mod.open_views
    monkeypatch.setattr(run_mod, "open_views", lambda *a, **k: opened.append(1) or real(*a, **k))
    assert cli.main(_args(root, tmp_path / "out", "--until", "detect")) == 0
    assert ReplayDetector.warmed == [(320, 240)]
    assert len(opened) == 1  # the views are probed once (the detect stage probed them again)


def test_a_rerun_with_nothing_to_do_keeps_the_whole_table(scene, replay, tmp_path, capsys):
    root, _ = scene
    out = tmp_path / "out"
    assert cli.main(_args(root, out)) == 0
    first = json.loads((out / "timings.json").read_text())
    printed = capsys.readouterr().out
    assert cli.main(_args(root, out)) == 0
    assert json.loads((out / "timings.json").read_text()) == first  # setup, other too
    assert capsys.readouterr().out == printed


def test_the_command_line_imports_only_the_command_given():
    code = (
        "import sys\n"
        "from closecap import cli\n"
        "try:\n"
        "    cli.main(['detect', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print(sorted(m for m in sys.modules if m.startswith('closecap.')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    loaded = out.strip().splitlines()[-1]
    assert "closecap.commands.detect" in loaded
    for other in ("closecap.commands.run", "closecap.pipeline.run", "closecap.fit"):
        assert f"'{other}" not in loaded, other
    assert cli.command_module(["-v", "run", "--help"]) == "closecap.commands.run"
    assert cli.command_module(["--help", "run"]) is None  # the whole list of commands
    assert cli.command_module(["nosuch"]) is None


def test_the_quality_measures_run_in_a_thread_alongside_the_pictures(tmp_path):
    import threading

    from closecap.pipeline.config import ExportOptions, RunConfig
    from closecap.pipeline.export import ReportQuality

    cfg = RunConfig(out=tmp_path, calib=tmp_path / "c", export=ExportOptions())
    where = []

    def measure(masks_of):
        where.append(threading.current_thread().name)
        return {"height": {}, "motion": {}, "silhouette": {}}

    class NoMasks:  # a run without people asks no masks
        def get(self):
            raise AssertionError("no masks without people")

    ahead = ReportQuality(cfg, [], tmp_path, [], range(3), NoMasks(), measure).start()
    q, images = ahead.result()
    assert where[-1].startswith("quality") and q["notes"] == [] and images == []
    here = ReportQuality(cfg, [], tmp_path, [], range(3), NoMasks(), measure)
    assert here.result()[0] == q and where[-1] == threading.current_thread().name

    def boom(masks_of):
        raise RuntimeError("measures failed")

    failed = ReportQuality(cfg, [], tmp_path, [], range(3), NoMasks(), boom).start()
    failed.settle()  # the pictures failed: waited for, its own error not raised over theirs
    with pytest.raises(RuntimeError, match="measures failed"):
        failed.result()
