"""tools/opensim_check.py: OpenSim's marker errors parsed from its log, and (when Pose2Sim and
OpenSim are installed) a real scaling + inverse kinematics run on a TRC that closecap wrote."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from closecap.body.model import load_body_model
from closecap.export.trc import write_trc

ROOT = Path(__file__).resolve().parents[1]


def _tool() -> ModuleType:
    path = ROOT / "tools" / "opensim_check.py"
    spec = importlib.util.spec_from_file_location("opensim_check", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


LOG = """[info] Frame 0 (t = 0):\t marker error: RMS = 0.020, max = 0.05 (RElbow)
[info] Frame 1 (t = 0.03):\t marker error: RMS = 0.030, max = 0.06 (RElbow)
[info] Frame 2 (t = 0.06):\t marker error: RMS = 0.010, max = 0.02 (LKnee)
[info] InverseKinematicsTool completed 3 frames in 1 second(s).
[info] Frame 0 (t = 0):\t marker error: RMS = 0.015, max = 0.03 (LShoulder)
[info] InverseKinematicsTool completed 1 frames in 1 second(s).
"""


def test_marker_errors_per_ik_run() -> None:
    rows = _tool().marker_errors(LOG)
    assert [r["frames"] for r in rows] == [3, 1]
    assert rows[0]["median_rms_m"] == pytest.approx(0.020)
    assert rows[0]["max_rms_m"] == pytest.approx(0.030)
    assert rows[0]["worst_marker"] == "RElbow"
    assert rows[1]["worst_marker"] == "LShoulder"


def test_no_trc_is_one_line(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "opensim_check.py"), str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "no person_*.trc" in proc.stdout
    assert "Traceback" not in proc.stderr


def test_opensim_scales_and_solves_a_run(tmp_path: Path) -> None:
    pytest.importorskip("opensim", reason="OpenSim is not installed (pip install opensim)")
    pytest.importorskip("Pose2Sim", reason="Pose2Sim is not installed (pip install pose2sim)")
    T = 30
    model = load_body_model("default")
    poses = np.zeros((T, model.num_joints * 3))
    # a slow knee and elbow bend, so the solver has motion to follow
    bend = np.linspace(0.0, 0.8, T)
    poses[:, 4 * 3] = bend  # left knee about x
    poses[:, 18 * 3 + 1] = -bend  # left elbow
    upright = np.tile([np.pi / 2, 0.0, 0.0], (T, 1))  # the model's +Y up -> the world's +Z
    betas = np.zeros((T, model.num_betas))
    kps = model.keypoints(poses, betas, upright, np.tile([0.0, 0.0, 0.95], (T, 1)))
    (tmp_path / "run" / "trc").mkdir(parents=True)
    write_trc(tmp_path / "run" / "trc" / "person_0.trc", np.arange(T), kps, fps=30.0)
    trcs = sorted((tmp_path / "run" / "trc").glob("*.trc"))
    rows = _tool().run_kinematics(trcs, tmp_path / "k", "BODY_25")
    assert len(rows) == 1 and rows[0]["frames"] == T
    assert float(rows[0]["median_rms_m"]) < 0.05
