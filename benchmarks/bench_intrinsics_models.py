"""Benchmark: does the distortion model move the principal point? (issue #14, intrinsics)

On Demo_SinglePerson's checkerboard images (4x7 inner corners, 60 mm), per camera: the
board views that ``closecap calib intrinsics`` finds (:func:`closecap.calib.intrinsics.
detect_board`, classic detector, then ``findChessboardCornersSB``, then its exhaustive
search), fitted by ``cv2.calibrateCameraExtended`` with k1 k2 p1 p2 k3 free, k3 fixed at 0,
k3 and the tangential terms fixed at 0, and k2 k3 p1 p2 fixed at 0; and, for the images
where the whole board is not found, the largest sub-grid of inner corners that
``findChessboardCornersSB`` finds (a partial board constrains the intrinsics just as well:
any part of the grid is a planar grid of the same squares). Columns: RMS px, focal length
against Calib.qca.txt's (%), principal point minus Calib.qca.txt's (% of the width) with
OpenCV's standard deviation of cx (px).

    python benchmarks/bench_intrinsics_models.py [--write]
"""

from __future__ import annotations

import argparse
import datetime
from pathlib import Path

import cv2
import numpy as np
from _bench import write_result  # benchmarks/_bench.py
from _machine import cpu_name  # benchmarks/_machine.py

from closecap.calib import read_calibration
from closecap.calib.intrinsics import _subpix, detect_board, parse_board

ROOT = Path(__file__).resolve().parents[1]
CALIB = ROOT / ".." / "shared" / "data" / "pose2sim" / "Demo_SinglePerson" / "calibration"
MODELS = (
    ("k1 k2 p1 p2 k3", 0),
    ("k3 = 0", cv2.CALIB_FIX_K3),
    ("k3 = p1 = p2 = 0", cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST),
    ("k1 only", cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST),
)


def partial(gray: np.ndarray, board) -> tuple[np.ndarray, np.ndarray] | None:
    """(corners, object points) of the largest sub-grid found, or None."""
    cols, rows = board.pattern
    small = cv2.resize(gray, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    sizes = sorted(
        ((c, r) for c in range(3, cols + 1) for r in range(3, rows + 1) if (c, r) != (cols, rows)),
        key=lambda p: -p[0] * p[1],
    )
    for c, r in sizes:
        ok, pts = cv2.findChessboardCornersSB(
            small, (c, r), cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
        )
        if ok:
            grid = np.mgrid[0:c, 0:r].T.reshape(-1, 2) * board.square
            obj = np.hstack([grid, np.zeros((len(grid), 1))])
            return _subpix(gray, pts.reshape(-1, 2) * 2), obj
    return None


def fit(views, size, flags):
    obj = [o.astype(np.float32).reshape(-1, 1, 3) for _, o in views]
    img = [c.astype(np.float32).reshape(-1, 1, 2) for c, _ in views]
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-10)
    rms, K, _, _, _, sd, *_ = cv2.calibrateCameraExtended(
        obj, img, size, None, None, flags=flags, criteria=crit
    )
    return rms, K, float(sd[2, 0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", action="store_true", help="write results/intrinsics_models.md")
    args = ap.parse_args()
    ref = {c.name: c for c in read_calibration(CALIB / "Calib.qca.txt")}
    board = parse_board("checkerboard:4x7:60")
    lines = [
        f"# Intrinsics: distortion model and partial boards (issue #14), {datetime.date.today()}",
        "",
        f"{cpu_name()}. `python benchmarks/bench_intrinsics_models.py --write`: Demo_SinglePerson "
        "board images; fx, cx, cy against Calib.qca.txt (cx, cy in % of the width; sd = "
        "OpenCV's standard deviation of cx).",
        "",
        "| camera | views | model | RMS px | fx % | cx % (sd px) | cy % |",
        "|---|---|---|---|---|---|---|",
    ]
    for folder in sorted((CALIB / "intrinsics").iterdir()):
        name = folder.name.replace("int_", "").replace("_img", "")
        whole, parts, size = [], [], (0, 0)
        for f in sorted(folder.glob("*.jpg")):
            gray = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2GRAY)
            size = (gray.shape[1], gray.shape[0])
            c = detect_board(gray, board)
            if c is not None:
                whole.append((c, board.object_points()))
            else:
                p = partial(gray, board)
                if p is not None:
                    parts.append((f.name, p))
        r, w = ref[name].K, size[0]
        sets = [(f"{len(whole)} whole", whole, MODELS)]
        if parts:
            label = ", ".join(f"{n} ({len(p[0])} corners)" for n, p in parts)
            sets.append((f"+ partial {label}", whole + [p for _, p in parts], MODELS[:2]))
        for views_label, views, models in sets:
            for model, flags in models:
                rms, K, sd = fit(views, size, flags)
                lines.append(
                    f"| {name} | {views_label} | {model} | {rms:.3f} | "
                    f"{100 * (K[0, 0] / r[0, 0] - 1):+.2f} | "
                    f"{100 * (K[0, 2] - r[0, 2]) / w:+.2f} ({sd:.1f}) | "
                    f"{100 * (K[1, 2] - r[1, 2]) / w:+.2f} |"
                )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        print(f"wrote {write_result('intrinsics_models.md', text)}")


if __name__ == "__main__":
    main()
