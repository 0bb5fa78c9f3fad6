"""The fit stage's file writes: in a thread (``closecap.fit.outputs.FitWriter``) against in line.

Usage::

    python benchmarks/bench_fit_writes.py --frames 200 --views 4 --rounds 3

A synthetic take (``benchmarks/synth_long.py``: two people, ``--views`` of the mhhi ring) is
tracked once (``closecap run --keypoints ... --until track``); then ``--from fit --until fit``
runs in alternating rounds, each a fresh process, once with the fit's writer as it is and once
with a stand-in that writes every frame's files, its manifest mark and the fitter's state in
line (what the fit stage did before the writer's thread). Printed per mode: the fit stage's
wall seconds (``timings.json``) and the process's CPU seconds, means over the rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# closecap run with FitWriter replaced by one that writes in line (the fit stage before)
INLINE = """
import sys
from closecap.fit import outputs
from closecap.pipeline import run

class InLine(outputs.FitWriter):
    def submit(self, bodies, extra=None, then=None):
        outputs.write_fit_frame(self.out_dir, self.model, bodies, extra)
        if then is not None:
            then()

run.FitWriter = InLine
from closecap import cli
sys.exit(cli.main(sys.argv[1:]))
"""
AS_IS = "import sys; from closecap import cli; sys.exit(cli.main(sys.argv[1:]))"


def _closecap(code: str, args: list[str]) -> tuple[float, float]:
    """Wall seconds of the fit stage and CPU seconds of the process."""
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, env=env
    )
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        raise RuntimeError(res.stderr[-2000:])
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    out = Path(args[args.index("--out") + 1])
    rows = json.loads((out / "timings.json").read_text())
    return next((r["seconds"] for r in rows if r["stage"] == "fit"), 0.0), cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    opts = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "scene"
        subprocess.run(
            [sys.executable, str(ROOT / "benchmarks" / "synth_long.py"), "--frames",
             str(opts.frames), "--views", str(opts.views), "--out", str(scene)],
            check=True, capture_output=True, env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
        )  # fmt: skip
        out = Path(tmp) / "out"
        base = ["run", "--no-progress", "--keypoints", str(scene / "keypoints"), "--calib",
                str(scene / "calib"), "--no-refine-calib", "--out", str(out)]  # fmt: skip
        _closecap(AS_IS, [*base, "--until", "track"])
        modes = {"writer thread": AS_IS, "in line": INLINE}
        rows: dict[str, list[tuple[float, float]]] = {k: [] for k in modes}
        for r in range(opts.rounds):
            for name in modes if r % 2 == 0 else list(reversed(modes)):
                for p in ("smpl", "keypoints3d", "diagnostics"):
                    shutil.rmtree(out / p, ignore_errors=True)
                load = os.getloadavg()[0]
                t0 = time.perf_counter()
                wall, cpu = _closecap(modes[name], [*base, "--from", "fit", "--until", "fit"])
                took = time.perf_counter() - t0
                print(f"round {r + 1} {name}: fit {wall:.2f} s, process {took:.1f} s wall, "
                      f"{cpu:.1f} s CPU, load {load:.1f}", file=sys.stderr)  # fmt: skip
                rows[name].append((wall, cpu))
    print(f"| mode | fit stage s ({opts.frames} frames, {opts.views} views) | per frame ms | "
          "process CPU s |\n|---|---|---|---|")  # fmt: skip
    for name, rs in rows.items():
        wall = sum(w for w, _ in rs) / len(rs)
        cpu = sum(c for _, c in rs) / len(rs)
        print(f"| {name} | {wall:.2f} | {1000 * wall / opts.frames:.1f} | {cpu:.1f} |")


if __name__ == "__main__":
    main()
