"""Chunks fitted in parallel instead of in a chain: how far from the chained fits?

Usage::

    closecap run --keypoints KP --calib CALIB --out RUN --until track     # the tracks
    python benchmarks/bench_fit_split.py RUN CALIB 25 5,30 100

The chained fit (one :class:`~closecap.fit.sequence.SequenceFitter` over frames 0..N-1, as a
single process and a distributed run's chain of fit tasks do) against chunks of ``SIZE``
frames fitted each on its own from the fitter's shapes and floor after the first chunk (its
state with every pose field removed), warmed up over the ``WARMUPS`` frames before the chunk:
prints, per chunk, the largest and the median distance of the chunk's model keypoints from
the chained ones. #16 would fit chunks in parallel this way if it stayed within 1 mm.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from closecap.body import load_body_model
from closecap.calib import read_calibration
from closecap.fit.config import FitConfig
from closecap.fit.sequence import SequenceFitter
from closecap.pipeline.refine import refined_cameras
from closecap.track.records import read_tracks_frame, track_file

POSE_FIELDS = ("pose_body", "Rh", "Th", "velocity", "keypoints", "skeleton", "errors")


def main() -> None:
    out, calib = Path(sys.argv[1]), Path(sys.argv[2])
    size, warmups, n = int(sys.argv[3]), [int(x) for x in sys.argv[4].split(",")], int(sys.argv[5])
    cams = refined_cameras(out, read_calibration(calib))
    model = load_body_model("default")
    cfg = FitConfig.for_mode("default")
    tracks = [read_tracks_frame(track_file(out / "tracks", f)) for f in range(n)]

    def kps(b) -> np.ndarray:
        fwd = model.forward(b.poses[None], b.shapes[None], b.Rh[None], b.Th[None], vertices=False)
        return fwd.keypoints[0]

    def fit(fitter: SequenceFitter, frames, flush: bool = False) -> dict:
        got = {}
        for f in frames:
            for fb in fitter.push(tracks[f]):
                got[fb.frame] = {p.id: kps(p) for p in fb.people}
        for fb in fitter.flush() if flush else []:
            got[fb.frame] = {p.id: kps(p) for p in fb.people}
        return got

    t0 = time.process_time()
    chain = SequenceFitter(cams, model, cfg, keep_states=True)
    ref = fit(chain, range(n), flush=True)
    print(f"chained fit of {n} frames: {time.process_time() - t0:.1f} s CPU")
    base = chain.pop_state(size - 1)
    assert base is not None, "the first chunk emitted no frame (a shape window longer?)"
    shapes = {k: v for k, v in base.items() if not k.endswith(tuple("." + f for f in POSE_FIELDS))}
    for w in warmups:
        rows = []
        for s in range(size, n, size):
            fitter = SequenceFitter(cams, model, cfg)
            fitter.restore_state(shapes)
            got = fit(fitter, range(max(0, s - w), min(n, s + size)))
            d = [
                np.linalg.norm(got[t][i] - ref[t][i], axis=-1).max()
                for t in range(s, min(n, s + size))
                for i in ref[t]
                if i in got.get(t, {})
            ]
            rows.append(
                f"chunk at {s}: max {1000 * max(d):.2f} mm, median {1000 * np.median(d):.3f}"
            )
        print(f"warm-up {w} frames: " + "; ".join(rows))


if __name__ == "__main__":
    main()
