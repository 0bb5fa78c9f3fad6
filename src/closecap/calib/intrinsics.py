"""Intrinsic calibration from images of a checkerboard or ChArUco board.

A board is written ``checkerboard:COLSxROWS:SQUARE_MM`` (COLS x ROWS *inner* corners,
the squares minus one along each side) or ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT]``
(COLS x ROWS *squares*, ArUco dictionary name such as ``DICT_4X4_50``, the default).
Board points are in metres in the board plane (z = 0).

Steps: :func:`detect_board` finds the corners of one image (sub-pixel), trying
``cv2.findChessboardCornersSB`` and the classic detector, then the exhaustive search;
:func:`select_frames` keeps the views that best cover the image; :func:`calibrate`
fits a ``"pinhole"`` (k1 k2 p1 p2 k3) or ``"fisheye"`` (k1..k4) camera, drops views
whose reprojection error stands out and refits. Results are :class:`IntrinsicsResult`
(the camera at the origin: R = I, t = 0).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from closecap.cameras import Camera
from closecap.errors import InputError

__all__ = [
    "Board",
    "BoardView",
    "IntrinsicsResult",
    "parse_board",
    "detect_board",
    "select_frames",
    "calibrate",
    "calibrate_views",
]

_BOARD_FIX = (
    "write checkerboard:COLSxROWS:SQUARE_MM with the INNER corner counts (squares - 1), "
    "e.g. checkerboard:4x7:60, or charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT]"
)
# Detection runs on an image whose longer side is at most this (speed); corners are
# then refined with cornerSubPix on the full image.
_DETECT_LONG_SIDE = 1280
# A view whose RMS reprojection error exceeds both this many pixels and this multiple
# of the median view error is dropped as a misdetection before the final fit.
_OUTLIER_PX = 1.0
_OUTLIER_RATIO = 3.0
MIN_VIEWS = 3


@dataclass(frozen=True)
class Board:
    """A calibration board.

    kind: ``"checkerboard"`` or ``"charuco"``.
    cols, rows: inner corners (checkerboard) or squares (charuco) along x and y.
    square: side of a square in metres; marker: ArUco marker side in metres (charuco).
    dictionary: ArUco dictionary name (charuco).
    """

    kind: str
    cols: int
    rows: int
    square: float
    marker: float = 0.0
    dictionary: str = "DICT_4X4_50"

    @property
    def pattern(self) -> tuple[int, int]:
        """(cols, rows) of inner corners."""
        if self.kind == "charuco":
            return self.cols - 1, self.rows - 1
        return self.cols, self.rows

    def object_points(self) -> np.ndarray:
        """(N, 3) inner corners in the board frame, metres, row-major (x fastest), z = 0."""
        c, r = self.pattern
        grid = np.mgrid[0:c, 0:r].T.reshape(-1, 2) * self.square
        return np.hstack([grid, np.zeros((len(grid), 1))])

    def describe(self) -> str:
        c, r = self.pattern
        return f"{self.kind} with {c}x{r} inner corners, {self.square * 1000:g} mm squares"


def parse_board(text: str) -> Board:
    """``checkerboard:4x7:60`` or ``charuco:5x7:40:30[:DICT_4X4_50]`` -> :class:`Board`."""
    parts = text.strip().split(":")
    kind = parts[0].lower()
    m = re.fullmatch(r"(\d+)[xX](\d+)", parts[1]) if len(parts) > 1 else None
    try:
        sizes = [float(v) for v in parts[2:4] if not v.upper().startswith("DICT")]
    except ValueError:
        sizes = []
    if kind not in ("checkerboard", "charuco") or m is None or not sizes or min(sizes) <= 0:
        raise InputError(f"bad board {text!r}", fix=_BOARD_FIX)
    cols, rows = int(m.group(1)), int(m.group(2))
    if kind == "checkerboard":
        if len(parts) != 3 or cols < 2 or rows < 2 or cols == rows == 2:
            raise InputError(f"bad board {text!r}", fix=_BOARD_FIX)
        return Board(kind, cols, rows, sizes[0] / 1000)
    if len(sizes) != 2 or cols < 3 or rows < 3 or sizes[1] >= sizes[0]:
        raise InputError(
            f"bad board {text!r}",
            fix="charuco needs COLSxROWS squares (>= 3 each), SQUARE_MM and a smaller MARKER_MM",
        )
    dictionary = parts[4].upper() if len(parts) > 4 else "DICT_4X4_50"
    if not hasattr(cv2.aruco, dictionary):
        raise InputError(f"unknown ArUco dictionary {dictionary!r}", fix="e.g. DICT_4X4_50")
    return Board(kind, cols, rows, sizes[0] / 1000, sizes[1] / 1000, dictionary)


@dataclass(frozen=True)
class BoardView:
    """The board found in one image: ``corners`` (N, 2) pixels matching
    ``object_points`` (N, 3) metres in the board frame."""

    label: str
    corners: np.ndarray
    object_points: np.ndarray


def _subpix(gray: np.ndarray, corners: np.ndarray) -> np.ndarray:
    pts = corners.reshape(-1, 1, 2).astype(np.float32)
    d = np.linalg.norm(np.diff(pts[:, 0], axis=0), axis=1)
    # Window half-size: a third of the smallest corner spacing, so that it never
    # reaches a neighbouring corner.
    win = int(np.clip(np.min(d[d > 0]) / 3 if (d > 0).any() else 5, 2, 15))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.001)
    cv2.cornerSubPix(gray, pts, (win, win), (-1, -1), crit)
    return pts.reshape(-1, 2).astype(np.float64)


def _charuco(gray: np.ndarray, board: Board) -> np.ndarray | None:
    aruco = cv2.aruco
    dictionary = aruco.getPredefinedDictionary(getattr(aruco, board.dictionary))
    cb = aruco.CharucoBoard((board.cols, board.rows), board.square, board.marker, dictionary)
    corners, ids, _, _ = aruco.CharucoDetector(cb).detectBoard(gray)
    if ids is None or len(ids) < 6:
        return None
    out = np.full((len(board.object_points()), 2), np.nan)
    out[ids.reshape(-1)] = corners.reshape(-1, 2)
    return out


def detect_board(image: np.ndarray, board: Board) -> np.ndarray | None:
    """Sub-pixel board corners (N, 2) in pixels in the order of
    ``board.object_points()``, or None when the board is not found.

    Checkerboard: the classic detector, then ``findChessboardCornersSB`` on a reduced
    image, then ``findChessboardCornersSB`` with ``CALIB_CB_EXHAUSTIVE`` at full size.
    ChArUco: corners not seen are NaN (at least 6 are found).
    """
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if board.kind == "charuco":
        return _charuco(gray, board)
    pattern = board.pattern
    scale = min(1.0, _DETECT_LONG_SIDE / max(gray.shape))
    small = (
        gray
        if scale == 1
        else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    )
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FILTER_QUADS
    ok, c = cv2.findChessboardCorners(gray, pattern, flags)
    if ok:
        return _subpix(gray, c)
    ok, c = cv2.findChessboardCornersSB(small, pattern, cv2.CALIB_CB_NORMALIZE_IMAGE)
    if ok:
        return _subpix(gray, c.reshape(-1, 2) / scale)
    ok, c = cv2.findChessboardCornersSB(
        gray,
        pattern,
        cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY,
    )
    if ok:
        return c.reshape(-1, 2).astype(np.float64)
    return None


def select_frames(
    views: Sequence[BoardView], image_size: tuple[int, int], max_views: int = 40, grid: int = 8
) -> list[int]:
    """Indices of at most ``max_views`` views chosen greedily for coverage: each pick adds
    the most cells of a ``grid`` x ``grid`` partition of the image (width, height) not
    yet covered by chosen corners; ties go to views with a more tilted board (larger
    aspect change), then to the earlier view. All views when there are few enough."""
    if len(views) <= max_views:
        return list(range(len(views)))
    w, h = image_size
    cells = []
    for v in views:
        c = v.corners[np.isfinite(v.corners[:, 0])]
        ix = np.clip((c[:, 0] / w * grid).astype(int), 0, grid - 1)
        iy = np.clip((c[:, 1] / h * grid).astype(int), 0, grid - 1)
        cells.append(set((iy * grid + ix).tolist()))
    covered: set[int] = set()
    chosen: list[int] = []
    left = set(range(len(views)))
    while left and len(chosen) < max_views:
        best = max(left, key=lambda i: (len(cells[i] - covered), len(cells[i]), -i))
        if not cells[best] - covered:
            covered = set()  # full coverage reached: start a second layer
            best = max(left, key=lambda i: (len(cells[i]), -i))
        chosen.append(best)
        covered |= cells[best]
        left.discard(best)
    return sorted(chosen)


@dataclass(frozen=True)
class IntrinsicsResult:
    """One camera's intrinsic calibration.

    camera: the fitted camera, R = I and t = 0 (no extrinsics yet).
    rms: RMS reprojection error over the used views, pixels.
    view_rms: per used view (label, RMS px).
    rejected: (label, reason) for every image not used.
    """

    camera: Camera
    rms: float
    view_rms: tuple[tuple[str, float], ...]
    rejected: tuple[tuple[str, str], ...]


def _fit(views: Sequence[BoardView], size: tuple[int, int], model: str):
    obj, img = [], []
    for v in views:
        ok = np.isfinite(v.corners[:, 0])
        obj.append(v.object_points[ok].astype(np.float64).reshape(-1, 1, 3))
        img.append(v.corners[ok].astype(np.float64).reshape(-1, 1, 2))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-10)
    if model == "fisheye":
        flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
        _, K, dist, rvecs, tvecs = cv2.fisheye.calibrate(
            obj, img, size, np.eye(3), np.zeros(4), flags=flags, criteria=crit
        )
    else:
        obj32 = [o.astype(np.float32) for o in obj]
        img32 = [i.astype(np.float32) for i in img]
        out = cv2.calibrateCameraExtended(obj32, img32, size, None, None, criteria=crit)
        _, K, dist, rvecs, tvecs, sd = out[:6]
        k3, sd_k3 = float(dist.reshape(-1)[4]), float(sd.reshape(-1)[8])
        if sd_k3 > abs(k3):
            # k3 is not determined by these views (its standard deviation exceeds its
            # value): fit k1 k2 p1 p2 only, as a free k3 would fit noise at the edges.
            flags = cv2.CALIB_FIX_K3
            _, K, dist, rvecs, tvecs = cv2.calibrateCamera(
                obj32, img32, size, None, None, flags=flags, criteria=crit
            )
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)[: 4 if model == "fisheye" else 5]
    errs = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        if model == "fisheye":
            proj, _ = cv2.fisheye.projectPoints(o, r, t, K, dist)
        else:
            proj, _ = cv2.projectPoints(o, r, t, K, dist)
        errs.append(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - i.reshape(-1, 2)) ** 2, 1))))
    total = sum(len(o) for o in obj)
    sq = sum(e**2 * len(o) for e, o in zip(errs, obj, strict=True))
    return K, dist, float(np.sqrt(sq / total)), np.array(errs)


def calibrate(
    views: Sequence[BoardView],
    image_size: tuple[int, int],
    name: str,
    model: str = "pinhole",
    rejected: Sequence[tuple[str, str]] = (),
    max_views: int = 40,
) -> IntrinsicsResult:
    """Fit one camera to its board views (image_size = (width, height) pixels).

    Views are first chosen for coverage (:func:`select_frames`); after a first fit, views
    whose RMS exceeds both 1 px and 3x the median are dropped and the camera refitted.
    Raises InputError when fewer than 3 views remain.
    """
    if model not in ("pinhole", "fisheye"):
        raise InputError(f"unknown camera model {model!r}", fix="use --model pinhole or fisheye")
    rejected = list(rejected)
    if len(views) < MIN_VIEWS:
        raise InputError(
            f"camera '{name}': the board was found in {len(views)} image(s), "
            f"{MIN_VIEWS} are needed",
            fix="film the board at more positions and angles, filling the image",
        )
    keep = select_frames(views, image_size, max_views)
    for i in sorted(set(range(len(views))) - set(keep)):
        rejected.append((views[i].label, "not needed for coverage"))
    views = [views[i] for i in keep]
    K, dist, rms, errs = _fit(views, image_size, model)
    med = float(np.median(errs))
    bad = (errs > _OUTLIER_PX) & (errs > _OUTLIER_RATIO * med)
    if bad.any() and (~bad).sum() >= MIN_VIEWS:
        for v, e in zip(views, errs, strict=True):
            if e > _OUTLIER_PX and e > _OUTLIER_RATIO * med:
                rejected.append((v.label, f"reprojection error {e:.2f} px (misdetected corners?)"))
        views = [v for v, b in zip(views, bad, strict=True) if not b]
        K, dist, rms, errs = _fit(views, image_size, model)
    cam = Camera(name, K, dist, np.eye(3), np.zeros(3), image_size[0], image_size[1], model)
    return IntrinsicsResult(
        cam,
        rms,
        tuple((v.label, float(e)) for v, e in zip(views, errs, strict=True)),
        tuple(rejected),
    )


def calibrate_views(
    images: Iterable[tuple[str, np.ndarray]],
    board: Board,
    name: str,
    model: str = "pinhole",
    max_views: int = 40,
    source: str | None = None,
) -> IntrinsicsResult:
    """Detect the board in (label, image) pairs (BGR or gray, all one size) and
    calibrate camera ``name``. ``source`` names the folder or video in errors.

    Raises InputError naming the images when the board is found in none of them.
    """
    found: list[BoardView] = []
    rejected: list[tuple[str, str]] = []
    labels: list[str] = []
    size: tuple[int, int] | None = None
    obj = board.object_points()
    for label, image in images:
        labels.append(label)
        h, w = image.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            rejected.append((label, f"image size {w}x{h} differs from {size[0]}x{size[1]}"))
            continue
        corners = detect_board(image, board)
        if corners is None:
            rejected.append((label, "board not found (wrong size, cut by the edge, or blurred)"))
        else:
            found.append(BoardView(label, corners, obj))
    if not labels:
        raise InputError(f"camera '{name}': no images", path=source, fix="check the path")
    if not found:
        shown = ", ".join(labels[:3]) + (f" and {len(labels) - 3} more" if len(labels) > 3 else "")
        raise InputError(
            f"camera '{name}': no {board.describe()} found in any of {len(labels)} image(s) "
            f"({shown})",
            path=source,
            fix="check --board: COLSxROWS counts the INNER corners (squares - 1) and the "
            "whole board must be in the image",
        )
    assert size is not None
    return calibrate(found, size, name, model, rejected, max_views)
