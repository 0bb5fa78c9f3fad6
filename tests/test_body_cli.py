"""``closecap body info|export-mesh|timing``."""

from __future__ import annotations

import numpy as np
from test_body_synth import make_model_arrays

from closecap import cli


def test_info_default(capsys):
    assert cli.main(["body", "info"]) == 0
    out = capsys.readouterr().out
    assert "joints             24" in out and "vertices           13718" in out
    assert "betas              10" in out and "23 (COCO23)" in out
    height = float(out.split("mean-shape height")[1].split()[0])
    assert 1.55 < height < 1.85


def test_info_user_npz(tmp_path, capsys):
    path = tmp_path / "tiny.npz"
    np.savez(path, **make_model_arrays(nv=30, nj=4, nb=2, seed=1))
    assert cli.main(["body", "info", "--model", str(path)]) == 0
    out = capsys.readouterr().out
    assert "joints             4" in out and "pose correctives   yes" in out


def test_export_mesh(tmp_path, capsys):
    path = tmp_path / "tall.obj"
    assert cli.main(["body", "export-mesh", "--betas", "2", "--out", str(path)]) == 0
    lines = path.read_text().splitlines()
    verts = np.array([[float(v) for v in ln.split()[1:]] for ln in lines if ln.startswith("v ")])
    faces = [ln for ln in lines if ln.startswith("f ")]
    assert verts.shape == (13718, 3) and len(faces) == 27420
    assert abs(verts[:, 2].min()) < 0.05


def test_bad_betas_is_a_user_error(tmp_path, capsys):
    rc = cli.main(["body", "export-mesh", "--betas", "1,x", "--out", str(tmp_path / "a.obj")])
    assert rc == 2 and "--betas" in capsys.readouterr().err
    rc = cli.main(["body", "info", "--model", str(tmp_path / "missing.pkl")])
    assert rc == 2 and "not found" in capsys.readouterr().err


def test_timing_both_precisions(tmp_path, capsys):
    path = tmp_path / "tiny.npz"
    np.savez(path, **make_model_arrays(nv=30, nj=4, nb=2, seed=1))
    args = [
        "body",
        "timing",
        "--model",
        str(path),
        "--batch",
        "1,20",
        "--repeat",
        "1",
        "--min-time",
        "0.01",
    ]
    assert cli.main(args) == 0
    rows = [ln.split() for ln in capsys.readouterr().out.splitlines()[2:]]
    cases = {(" ".join(r[:-6]), r[-6], r[-5]) for r in rows}
    for precision in ("float64", "float32"):
        for batch in ("1", "20"):
            assert ("keypoints + Jacobian", precision, batch) in cases
        assert ("full mesh", precision, "1") in cases
    assert all(float(r[-4]) > 0 and r[-3] == "ms" and r[-1] == "us" for r in rows)


def test_timing_bad_batch_is_a_user_error(capsys):
    assert cli.main(["body", "timing", "--batch", "0"]) == 2
    assert "--batch" in capsys.readouterr().err
    assert cli.main(["body", "timing", "--batch", "100000000"]) == 2
    assert "GB" in capsys.readouterr().err
