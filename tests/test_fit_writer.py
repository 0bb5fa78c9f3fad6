"""``closecap.fit.outputs.FitWriter``: the fit's files written in a background thread give the
bytes of :func:`write_fit_frame` called in line; what a caller records after a frame runs
only once the frame's files are complete, in frame order; errors reach the caller; and a
process killed between a frame's files and its record leaves the frame unrecorded (the
resume of a killed run: tests/test_resume_identical.py, tests/test_distributed.py).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from closecap.errors import InputError
from closecap.eval.toybody import toy_body_model
from closecap.fit.outputs import FitWriter, write_fit_frame
from closecap.types import BodyParams, FrameBodies

SRC = str(Path(__file__).resolve().parents[1] / "src")
FOLDERS = ("smpl", "keypoints3d", "diagnostics")


def _bodies(model, frame: int) -> FrameBodies:
    rng = np.random.default_rng(frame)
    people = tuple(
        BodyParams(
            id=i,
            poses=0.1 * rng.standard_normal(model.num_joints * 3),
            shapes=0.5 * rng.standard_normal(model.num_betas),
            Rh=0.2 * rng.standard_normal(3),
            Th=rng.standard_normal(3),
            extra={"error_px": float(frame + i)},
        )
        for i in range(2)
    )
    return FrameBodies(frame=frame, people=people)


def _files(out: Path) -> dict[str, bytes]:
    return {
        f"{d}/{p.name}": p.read_bytes() for d in FOLDERS for p in sorted((out / d).glob("*.json"))
    }


def test_the_writer_writes_the_bytes_of_write_fit_frame_and_records_after_the_files(tmp_path):
    model = toy_body_model()
    frames = [_bodies(model, f) for f in range(20)]
    for b in frames:
        write_fit_frame(tmp_path / "inline", model, b, {0: {"confidence": 0.5}})
    recorded: list[int] = []

    def record(frame: int) -> None:  # runs in the writer's thread: the files are there
        for d in FOLDERS:
            doc = json.loads((tmp_path / "thread" / d / f"{frame:06d}.json").read_text())
            assert doc is not None
        recorded.append(frame)

    with FitWriter(tmp_path / "thread", model, max_pending=3) as writer:
        for b in frames:
            writer.submit(b, {0: {"confidence": 0.5}}, lambda f=b.frame: record(f))
    assert recorded == list(range(20))  # every frame, in order, by the end of the block
    assert _files(tmp_path / "thread") == _files(tmp_path / "inline")


def test_a_write_error_reaches_the_caller_and_later_frames_are_not_recorded(tmp_path):
    model = toy_body_model()
    (tmp_path / "smpl").write_text("a file where the folder goes")
    recorded: list[int] = []
    with pytest.raises(InputError), FitWriter(tmp_path, model) as writer:
        for f in range(5):
            writer.submit(_bodies(model, f), None, lambda f=f: recorded.append(f))
    assert recorded == []


KILLED = """
import os, signal, sys
from pathlib import Path
import numpy as np
from closecap.eval.toybody import toy_body_model
from closecap.fit import outputs
from closecap.types import BodyParams, FrameBodies
out, k = Path(sys.argv[1]), int(sys.argv[2])
model = toy_body_model()
orig, count = outputs.write_fit_frame, [0]
def wrapped(*a, **kw):  # the k-th frame's files are written, then the process is killed
    orig(*a, **kw)
    count[0] += 1
    if count[0] == k:
        os.kill(os.getpid(), signal.SIGKILL)
outputs.write_fit_frame = wrapped
def record(frame):
    with open(out / "recorded.txt", "a") as fh:
        fh.write(f"{frame}\\n")
with outputs.FitWriter(out, model) as writer:
    for f in range(20):
        people = (BodyParams(0, np.zeros(model.num_joints * 3), np.zeros(model.num_betas),
                             np.zeros(3), np.full(3, float(f))),)
        writer.submit(FrameBodies(f, people), None, lambda f=f: record(f))
"""


def test_a_kill_between_the_files_and_the_record_leaves_the_frame_unrecorded(tmp_path):
    env = {**os.environ, "PYTHONPATH": SRC}
    res = subprocess.run(
        [sys.executable, "-c", KILLED, str(tmp_path), "7"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert res.returncode == -signal.SIGKILL, res.stderr
    recorded = [int(x) for x in (tmp_path / "recorded.txt").read_text().split()]
    assert recorded == list(range(6))  # frames 0..5 recorded; frame 6 written, not recorded
    for f in range(7):  # every recorded frame (and the killed one) has its complete files
        for d in FOLDERS:
            json.loads((tmp_path / d / f"{f:06d}.json").read_text())
