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
