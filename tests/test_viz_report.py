"""report.html: its 3D viewer renders the bodies in a real headless browser (Debian chromium)."""

import numpy as np
import pytest

from closecap.export.gltf import PersonAnimation, build_glb
from closecap.pipeline.timing import StageTime
from closecap.viz.report import ReportData, ViewerScene, timing_rows, write_report


def _tube_person(pid, x, color, T=20):
    n, zs = 16, np.linspace(0, 1.7, 18)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    V = np.array([[0.15 * np.cos(a) + 0, 0.15 * np.sin(a), z] for z in zs for a in ang])
    F = []
    for i in range(len(zs) - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            F += [[a, b, b + n], [a, b + n, a + n]]
    J = np.array([[0, 0, 0], [0, 0, 0.6], [0, 0, 1.2]])
    W = np.zeros((len(V), 3))
    W[np.arange(len(V)), np.clip((V[:, 2] / 0.6).astype(int), 0, 2)] = 1
    poses = np.zeros((T, 3, 3))
    poses[:, 1, 0] = np.linspace(0, 0.8, T)
    return PersonAnimation(
        pid,
        V,
        J,
        np.array([-1, 0, 1]),
        np.array(F),
        W,
        poses,
        np.zeros((T, 3)),
        np.tile([x, 0, 0], (T, 1)),
        np.ones(T, bool),
        color=color,
    )


def test_timing_rows_total():
    rows = timing_rows([StageTime("detect", 10.0, 100), StageTime("fit", 5.0, 100, 200)])
    assert rows[-1][0] == "total" and rows[-1][1] == 15.0
    assert rows[-1][2] == pytest.approx(0.15) and rows[-1][3] == pytest.approx(0.075)
    assert rows[0][3] is None


def test_report_viewer_renders_bodies_in_headless_chromium(tmp_path, viewer_status):
    people = [_tube_person(0, 0.0, (0.9, 0.35, 0.2)), _tube_person(1, 0.8, (0.2, 0.6, 0.9))]
    z_up = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    glb = build_glb(people, 30.0, z_up)
    rep = write_report(
        tmp_path,
        ReportData(
            "test capture",
            {"views": "4"},
            [StageTime("fit", 1.0, 20, 40)],
            {0: np.linspace(1, 3, 20)},
            {0: np.full(20, 0.8)},
            viewer=ViewerScene(glb, 30.0, 20, centre=(0.4, 0.8, 0.0), radius=2.0),
        ),
    )
    html = rep.read_text()
    assert "Reprojection error" in html and "<svg" in html
    attrs = viewer_status(rep)
    assert attrs.get("ready") == "1", attrs
    assert attrs["meshes"] == "2" and attrs["frames"] == "20"
    # Both coloured bodies cover a visible part of the 1100x520 canvas.
    assert int(attrs["body-pixels"]) > 5000, attrs


# ---- issue #19: worst frames, frame label, no debug line, ticks, legends, rig labels ---------
def test_report_worst_frames_frame_label_and_no_debug_line(tmp_path):
    import re

    from closecap.viz.report import WorstFrame

    glb = build_glb([_tube_person(0, 0.0, (0.9, 0.35, 0.2))], 30.0, np.eye(3))
    frames = tuple(range(10, 30))
    rep = write_report(
        tmp_path,
        ReportData(
            "t",
            {"views": "4"},
            [StageTime("fit", 1.0, 20, 20)],
            {0: np.linspace(1, 3, 20)},
            {0: np.full(20, 0.8)},
            thumbnails=[("cam01, frame 29", "overlays/cam01/000029.jpg"), ("x", "y.jpg")],
            viewer=ViewerScene(glb, 30.0, 20, frame_numbers=frames),
            frames=frames,
            worst_frames=[WorstFrame(29, 3.0, 0, [("c", "overlays/cam01/000029.jpg")])],
        ),
    )
    html = rep.read_text()
    worst = html.index("Worst frames")
    assert "frame 29: 3.0 px (person 0)" in html[worst:]
    assert html.count("overlays/cam01/000029.jpg") == 2  # once (img + link), not again below
    assert 'id="viewer-frame-label"' in html and "frame_numbers" in html
    assert '"frame_numbers": [10, 11' in (tmp_path / "report_files" / "scene_data.js").read_text()
    assert "#viewer-status{display:none}" in html  # the status fields are for tests only
    xt = re.findall(r'class="tick" text-anchor="middle">([0-9]+)<', html)
    assert xt[0] == "10"  # the plots' x axis is in frame numbers


def test_plot_ticks_are_round_and_the_legend_is_below_the_lines():
    import re

    from closecap.viz.svgplot import line_plot, nice_ticks

    assert nice_ticks(0, 13.7) == [0, 5, 10, 15]
    assert nice_ticks(0, 0.93) == [0, 0.25, 0.5, 0.75, 1.0]
    assert nice_ticks(4500, 5514, 6)[0] == 4500
    svg = line_plot(
        {"person 0": np.linspace(0, 13.7, 7), "person 1": np.full(7, 2.0)},
        "t",
        "px",
        xs=np.arange(4500, 4507),
    )
    ticks = re.findall(r'class="tick" text-anchor="end">([^<]+)<', svg)
    assert ticks == ["0", "5", "10", "15"]
    xt = re.findall(r'class="tick" text-anchor="middle">([0-9]+)<', svg)
    assert xt[0] == "4500" and all(int(x) % 1 == 0 for x in xt)
    rect = re.search(r'<rect x="\d+" y="(\d+)" width="\d+" height="(\d+)"', svg)
    bottom = int(rect.group(1)) + int(rect.group(2))
    for y in re.findall(r'y="([\d.]+)" fill="#[0-9a-f]+" class="legend"', svg):
        assert float(y) > bottom  # under the plot area: it covers no line


def test_rig_labels_do_not_overlap():
    from closecap.calib.plot import _label_spot

    img = np.zeros((300, 300, 3), np.uint8)
    taken: list = []
    boxes = []
    for k in range(6):  # six cameras within a few pixels of each other
        _label_spot(img, f"cam{k:02d}", np.array([150.0 + k, 150.0]), 0.45, taken, None)
        boxes.append(taken[-1])
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert a[0] > b[2] or a[2] < b[0] or a[1] > b[3] or a[3] < b[1], (a, b)
