"""C3D export of one person's 3D keypoints (the same markers and axes as the TRC file).

Written with the ``c3d`` package (pure Python, numpy only; the library Pose2Sim itself
uses for its C3D output), installed by the ``export-c3d`` extra. The file holds the
Pose2Sim marker set of :mod:`closecap.export.trc` as 3D points:

* coordinates in **millimetres** (``POINT:UNITS = mm``), in the TRC's Y-up axes
  (``POINT:X_SCREEN = +Z``, ``POINT:Y_SCREEN = +Y``, as Pose2Sim's ``convert_to_c3d``);
* stored as 32-bit floats (``POINT:SCALE = -1``): Pose2Sim stores 16-bit integers of
  1 mm, closecap keeps the sub-millimetre values;
* ``POINT:RATE`` = the frame rate; the first C3D frame number is the first closecap
  frame number; every frame from the first to the last is present;
* a missing marker has residual -1, the C3D "invalid" mark (its coordinates carry no
  meaning; readers report the sample as missing).
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from closecap.errors import MissingExtraError
from closecap.export.trc import trc_markers, trc_rotation
from closecap.io.atomic import atomic_writer
from closecap.io.joint_maps import pose2sim_markers


def c3d_available() -> bool:
    """Whether the optional ``c3d`` package is installed."""
    try:
        import c3d  # noqa: F401  (optional extra: export-c3d)
    except ImportError:
        return False
    return True


def c3d_bytes(first_frame: int, markers: np.ndarray, names: list[str], fps: float) -> bytes:
    """The C3D file for markers (T, M, 3) metres in TRC axes (NaN = missing)."""
    markers = np.asarray(markers, dtype=float)
    buf = io.BytesIO()
    write_c3d_stream(buf, first_frame, len(markers), [markers], names, fps)
    return buf.getvalue()


def write_c3d_stream(
    handle: BinaryIO,
    first_frame: int,
    frames: int,
    pieces: Iterable[np.ndarray],
    names: list[str],
    fps: float,
) -> None:
    """Write into ``handle`` the C3D file of ``frames`` frames of markers whose consecutive
    pieces (n, M, 3) (metres in TRC axes, NaN = missing) ``pieces`` yields, one piece at a
    time: the bytes of :func:`c3d_bytes` of the whole (a long take is never held whole)."""
    try:
        import c3d  # optional extra: export-c3d
    except ImportError as err:
        raise MissingExtraError("c3d", "export-c3d") from err
    if frames <= 0:
        raise ValueError("no frames to write")
    writer = c3d.Writer(point_rate=float(fps), analog_rate=0.0, point_scale=-1.0, point_units="mm")
    writer.set_point_labels(list(names))
    writer.set_screen_axis(X="+Z", Y="+Y")
    writer._frames = _Frames(frames, len(names), pieces)  # the writer reads them in order
    writer.set_start_frame(int(first_frame))
    writer._set_last_frame(int(first_frame) + frames - 1)  # the writer has no public setter
    with warnings.catch_warnings():
        # c3d warns "No analog data found in file." for a points-only file: that is intended
        warnings.filterwarnings("ignore", message="No analog data")
        writer.write(handle)


class _Frames:
    """The c3d writer's frames (``(points (M, 5), analog)`` each) made from marker pieces
    as the writer iterates over them; ``[0]``: an empty first frame (the writer reads only
    its shapes before the data)."""

    def __init__(self, frames: int, markers: int, pieces: Iterable[np.ndarray]):
        self.frames, self.markers, self.pieces = frames, markers, pieces

    def __len__(self) -> int:
        return self.frames

    def __getitem__(self, i: int):
        assert i == 0  # the writer reads the shapes of the first frame only
        return np.zeros((self.markers, 5)), np.zeros((0, 0))

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        M = self.markers
        for piece in self.pieces:
            for frame in np.asarray(piece, dtype=float):
                ok = np.isfinite(frame).all(-1)
                points = np.zeros((M, 5))
                points[ok, :3] = frame[ok] * 1000.0
                points[~ok, 3] = -1.0  # residual -1: invalid sample
                yield points, np.zeros((0, 0))


def write_c3d(
    path: str | Path,
    frames: np.ndarray,
    keypoints: np.ndarray,
    fps: float,
    world_to_trc: np.ndarray | None = None,
    layout: str = "body25",
) -> Path:
    """Write one person's COCO23 keypoints as a C3D file (atomically).

    frames: (T,) consecutive frame numbers; keypoints: (T, 23, 3) world metres, NaN where
    missing; world_to_trc: (3, 3) rotation into the Y-up axes (default Pose2Sim's
    ``zup2yup``); layout: Pose2Sim marker set. MissingExtraError without ``c3d``.
    """
    frames = np.asarray(frames, dtype=int)
    if len(frames) > 1 and not (np.diff(frames) == 1).all():
        raise ValueError("C3D frames must be consecutive")
    R = trc_rotation(np.array([0.0, 0.0, 1.0])) if world_to_trc is None else world_to_trc
    return write_c3d_chunks(path, frames, [keypoints], fps, R, layout)


def write_c3d_chunks(
    path: str | Path,
    frames: np.ndarray,
    pieces: Iterable[np.ndarray],
    fps: float,
    world_to_trc: np.ndarray,
    layout: str = "body25",
) -> Path:
    """:func:`write_c3d` of the keypoints whose consecutive pieces (n, 23, 3) ``pieces``
    yields (together ``len(frames)`` frames), one piece at a time: the same bytes."""
    frames = np.asarray(frames, dtype=int)
    names = [name for name, _ in pose2sim_markers(layout)]
    R = np.asarray(world_to_trc, float)
    markers = (trc_markers(k, layout)[1] @ R.T for k in pieces)
    with atomic_writer(Path(path)) as fh:
        write_c3d_stream(fh, int(frames[0]) if len(frames) else 0, len(frames), markers, names, fps)
    return Path(path)
