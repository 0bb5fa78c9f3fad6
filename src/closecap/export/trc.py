"""TRC export of one person's 3D keypoints as Pose2Sim / OpenSim marker trajectories.

The file is what Pose2Sim's triangulation step writes (``make_trc``), so Pose2Sim's
kinematics step and OpenSim's scaling and inverse kinematics read it as their own:

* five header lines, tab-separated::

    PathFileType  4  (X/Y/Z)  person_0.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  ...
    30  30  120  21  m  30  0  120
    Frame#  Time  CHip      RHip ...
                  X1  Y1  Z1  X2 ...

  (the second line ends with ``OrigNumFrames``, the third with the number of frames)

* one row per frame: ``Frame#`` (the closecap frame number), ``Time = frame / DataRate``
  in seconds, then x, y, z per marker in **metres**;
* markers named and ordered as Pose2Sim's ``BODY_25`` (default, 21 markers) or
  ``HALPE_26`` tree (:mod:`closecap.io.joint_maps`); ``CHip`` / ``Hip`` and ``Neck`` are
  the midpoints of the hips and shoulders, Halpe's ``Head`` is never available;
* axes **Y up** as OpenSim expects. Pose2Sim turns its Z-up calibration world into Y up
  by ``(x, y, z) -> (y, z, x)`` (its ``zup2yup``); closecap does the same after first
  turning its world so the estimated up direction is +Z (:func:`trc_rotation`; for a
  Z-up world, such as Pose2Sim's own Qualisys calibrations, that first turn is the
  identity and the file has exactly Pose2Sim's axes);
* a marker that is missing in a frame (person absent, joint not computed) is written as
  empty fields, which is how Pose2Sim's pandas writer writes NaN when its gap filling is
  off; OpenSim reads empty fields as missing markers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from closecap.export.rotations import rotation_between
from closecap.io.atomic import atomic_writer
from closecap.io.joint_maps import pose2sim_markers
from closecap.io.layouts import from_coco23

# Pose2Sim's zup2yup: TRC (X, Y, Z) = world (y, z, x).
ZUP_TO_YUP: np.ndarray = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def trc_rotation(up: np.ndarray) -> np.ndarray:
    """(3, 3) rotation world -> TRC axes: the world's ``up`` (3,) becomes +Y, and for
    ``up = +Z`` it is exactly Pose2Sim's ``zup2yup``."""
    return ZUP_TO_YUP @ rotation_between(np.asarray(up, float), np.array([0.0, 0.0, 1.0]))


def trc_markers(keypoints: np.ndarray, layout: str = "body25") -> tuple[list[str], np.ndarray]:
    """Pose2Sim markers from COCO23 keypoints.

    keypoints: (T, 23, 3) metres, NaN where missing. Returns (marker names (M,),
    (T, M, 3) marker positions, NaN where missing), in the keypoints' frame.
    """
    kps = np.asarray(keypoints, dtype=float)
    if kps.ndim != 3 or kps.shape[1:] != (23, 3):
        raise ValueError(f"keypoints must be (T, 23, 3) COCO23, got {kps.shape}")
    have = np.isfinite(kps).all(-1)
    with_conf = np.concatenate([np.where(have[..., None], kps, 0.0), have[..., None] * 1.0], -1)
    full = from_coco23(with_conf, layout)  # (T, K, 4); derived points: conf = min of sources
    markers = pose2sim_markers(layout)
    idx = [i for _, i in markers]
    out = np.where(full[:, idx, 3:4] > 0, full[:, idx, :3], np.nan)
    return [name for name, _ in markers], out


def trc_text(
    frames: np.ndarray,
    markers: np.ndarray,
    names: list[str],
    fps: float,
    file_name: str = "",
) -> str:
    """The TRC document (see the module docstring).

    frames: (T,) int frame numbers; markers: (T, M, 3) metres in TRC axes, NaN = missing;
    names: (M,) marker names; fps: frames per second.
    """
    frames = np.asarray(frames, dtype=int)
    markers = np.asarray(markers, dtype=float)
    T, M = markers.shape[:2]
    if len(frames) != T or len(names) != M:
        raise ValueError(f"{len(frames)} frames / {len(names)} names for markers {markers.shape}")
    start = int(frames[0]) if T else 0
    return _trc_header(names, fps, T, start, file_name) + _trc_rows(frames, markers, fps)


def _trc_header(names: list[str], fps: float, T: int, start: int, file_name: str) -> str:
    """The five header lines of a TRC file of ``T`` frames from frame ``start``."""
    rate = f"{fps:g}"
    M = len(names)
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{file_name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
        "OrigDataStartFrame\tOrigNumFrames",
        "\t".join([rate, rate, str(T), str(M), "m", rate, str(start), str(T)]),
        "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t\t",
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(M)) + "\t",
    ]
    return "\n".join(lines) + "\n"


def _trc_rows(frames: np.ndarray, markers: np.ndarray, fps: float) -> str:
    """The data lines of ``frames`` (T,) with ``markers`` (T, M, 3), each ending in a newline."""
    T = len(frames)
    out = []
    for f, row in zip(frames, markers.reshape(T, -1), strict=True):
        # 1e-9 m resolution: a round trip is exact to far below a micrometre.
        values = ["" if not np.isfinite(v) else f"{v:.9f}" for v in row]
        out.append("\t".join([str(int(f)), f"{f / fps:.9g}", *values]) + "\n")
    return "".join(out)


CHUNK = 2048  # frames converted and written at a time


def write_trc(
    path: str | Path,
    frames: np.ndarray,
    keypoints: np.ndarray,
    fps: float,
    world_to_trc: np.ndarray | None = None,
    layout: str = "body25",
) -> Path:
    """Write one person's COCO23 keypoints as a Pose2Sim TRC file (atomically).

    frames: (T,) frame numbers; keypoints: (T, 23, 3) world metres, NaN where missing;
    fps: frame rate; world_to_trc: (3, 3) rotation into the TRC axes (default
    :func:`trc_rotation` of +Z, Pose2Sim's ``zup2yup``); layout: Pose2Sim marker set
    ``body25`` or ``halpe26``. Returns the path. Written ``CHUNK`` frames at a time (the
    text of a long take is never held whole): the bytes of :func:`trc_text`.
    """
    path = Path(path)
    R = trc_rotation(np.array([0.0, 0.0, 1.0])) if world_to_trc is None else world_to_trc
    frames = np.asarray(frames, dtype=int)
    names, _ = trc_markers(keypoints[:1], layout)
    if len(frames) != len(keypoints):
        raise ValueError(f"{len(frames)} frames for keypoints {np.shape(keypoints)}")
    start = int(frames[0]) if len(frames) else 0
    with atomic_writer(path) as fh:
        fh.write(_trc_header(names, fps, len(frames), start, path.name).encode())
        for s in range(0, len(frames), CHUNK):
            fh.write(trc_rows(frames[s : s + CHUNK], keypoints[s : s + CHUNK], fps, R, layout))
    return path


def trc_header(
    frames: int, start: int, fps: float, file_name: str, layout: str = "body25"
) -> bytes:
    """The header of :func:`write_trc`'s file of ``frames`` frames from frame ``start``."""
    names = [name for name, _ in pose2sim_markers(layout)]
    return _trc_header(names, fps, int(frames), int(start), file_name).encode()


def trc_rows(
    frames: np.ndarray,
    keypoints: np.ndarray,
    fps: float,
    world_to_trc: np.ndarray,
    layout: str = "body25",
) -> bytes:
    """The data lines of :func:`write_trc` for ``frames`` (T,) and their COCO23
    ``keypoints`` (T, 23, 3): each line depends on its frame alone, so the lines of
    consecutive pieces of a sequence, joined, are those of the whole sequence."""
    _, markers = trc_markers(keypoints, layout)
    markers = markers @ np.asarray(world_to_trc, float).T
    return _trc_rows(np.asarray(frames, dtype=int), markers, fps).encode()
