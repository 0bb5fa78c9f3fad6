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

A second table weighs Calib.qca.txt's principal points against the boards: per camera the
detector that found each board (classic, ``findChessboardCornersSB`` on the reduced image,
or the exhaustive search) and whether every view's corner order has the same handedness (a
mirrored order would bias the fit; one started from the opposite corner is a rotation of
the board in its plane, which its pose absorbs); then the fit with the principal point
free, held at Calib.qca.txt's and held at the image centre: RMS and the mean RMS of each
board view left out of the fit and placed by PnP with the other views' intrinsics
(held-out); Calib.qca.txt's intrinsics as they are (each view's pose by PnP); the cx of
the fits leaving out one view each (range).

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


def detector_used(gray: np.ndarray, board) -> str:
    """Which step of :func:`detect_board` finds the whole board (its order of tries)."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FILTER_QUADS
    if cv2.findChessboardCorners(gray, board.pattern, flags)[0]:
        return "classic"
    scale = min(1.0, 1280 / max(gray.shape))
    small = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    if cv2.findChessboardCornersSB(small, board.pattern, cv2.CALIB_CB_NORMALIZE_IMAGE)[0]:
        return "SB"
    return "exhaustive"


def handedness(corners: np.ndarray, board) -> int:
    """Sign of the image-plane cross product of the board's first row and first column."""
    cols, rows = board.pattern
    g = corners.reshape(rows, cols, 2)
    a, b = g[0, -1] - g[0, 0], g[-1, 0] - g[0, 0]
    return int(np.sign(a[0] * b[1] - a[1] * b[0]))


def fit_pp(views, size, K0=None):
    """RMS, K, dist with the principal point free (K0 None) or held at K0's."""
    obj = [o.astype(np.float32).reshape(-1, 1, 3) for _, o in views]
    img = [c.astype(np.float32).reshape(-1, 1, 2) for c, _ in views]
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-10)
    if K0 is None:
        rms, K, d, _, _ = cv2.calibrateCamera(obj, img, size, None, None, criteria=crit)
    else:
        flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_PRINCIPAL_POINT
        rms, K, d, _, _ = cv2.calibrateCamera(
            obj, img, size, K0.copy(), np.zeros(5), flags=flags, criteria=crit
        )
    return rms, K, d.ravel()


def view_rms(K, dist, view) -> float:
    """RMS px of one board view placed by PnP with intrinsics K, dist."""
    c, o = view
    _, r, t = cv2.solvePnP(o, c, K, dist)
    _, r, t = cv2.solvePnP(o, c, K, dist, r, t, True, cv2.SOLVEPNP_ITERATIVE)
    p, _ = cv2.projectPoints(o, r, t, K, dist)
    return float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - c) ** 2, 1))))


def principal_point_rows(name, whole, used, size, ref) -> list[str]:
    w, h = size
    Kq = ref.K
    dq = np.zeros(5)
    dq[: min(5, ref.dist.size)] = ref.dist[:5]
    centre = np.array([[Kq[0, 0], 0, (w - 1) / 2], [0, Kq[1, 1], (h - 1) / 2], [0, 0, 1]])
    hands = {handedness(c, BOARD) for c, _ in whole}
    cells = [f"{name}", ", ".join(f"{k} {used.count(k)}" for k in sorted(set(used))),
             "yes" if len(hands) == 1 else "NO"]  # fmt: skip
    cx_free = None
    for K0 in (None, Kq, centre):
        rms, K, _ = fit_pp(whole, size, K0)
        held = []
        for k in range(len(whole)):
            _, Kk, dk = fit_pp([v for j, v in enumerate(whole) if j != k], size, K0)
            held.append(view_rms(Kk, dk, whole[k]))
        cells.append(f"{rms:.3f} / {np.mean(held):.3f}")
        if K0 is None:
            cx_free = K[0, 2]
    as_is = np.mean([view_rms(Kq, dq, v) for v in whole])
    jack = [
        fit_pp([v for j, v in enumerate(whole) if j != k], size)[1][0, 2] for k in range(len(whole))
    ]
    cells += [f"{as_is:.3f}", f"{cx_free:.1f} ({min(jack):.1f}-{max(jack):.1f})", f"{Kq[0, 2]:.1f}"]
    return ["| " + " | ".join(cells) + " |"]


BOARD = parse_board("checkerboard:4x7:60")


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
    pp_rows = [
        "",
        "Calib.qca.txt's principal point against the boards (RMS / held-out RMS px; cx px, "
        "the range of the fits leaving out one view in brackets):",
        "",
        "| camera | detector (views) | order consistent | pp free | pp at Calib.qca.txt's | "
        "pp at the image centre | Calib.qca.txt as is | cx boards | cx Calib.qca.txt |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for folder in sorted((CALIB / "intrinsics").iterdir()):
        name = folder.name.replace("int_", "").replace("_img", "")
        whole, parts, size, used = [], [], (0, 0), []
        for f in sorted(folder.glob("*.jpg")):
            gray = cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2GRAY)
            size = (gray.shape[1], gray.shape[0])
            c = detect_board(gray, board)
            if c is not None:
                whole.append((c, board.object_points()))
                used.append(detector_used(gray, board))
            else:
                p = partial(gray, board)
                if p is not None:
                    parts.append((f.name, p))
        pp_rows += principal_point_rows(name, whole, used, size, ref[name])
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
    text = "\n".join(lines + pp_rows) + "\n"
    print(text)
    if args.write:
        print(f"wrote {write_result('intrinsics_models.md', text)}")


if __name__ == "__main__":
    main()
