"""BVH reader: hierarchy + motion -> :class:`~closecap.mocap.clip.MocapClip`.

BVH conventions used: each joint's local rotation is the product of its
rotation channels in the order listed (``Zrotation Xrotation Yrotation`` gives
``Rz @ Rx @ Ry``, angles in degrees, column vectors); a joint's global transform
is its parent's times ``[R_local | offset (+ position channels)]``. End sites
become joints named ``<parent>_end`` (no rotation of their own).

Units: BVH files carry none. Pass ``unit_m`` (metres per file unit) or
``height_m`` (target standing height: the rest skeleton's vertical extent is
scaled to it); with neither, the unit is guessed from the rest height
(1.3-2.3 m tall in metres, centimetres, inches, or CMU ASF units of 1/0.45 inch as in the
cgspeed conversions) and logged.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.mocap.clip import CMU_ASF_UNIT_M, MocapClip, standing_height, y_up_to_world
from closecap.mocap.so3 import euler_to_rotmat

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BvhSkeleton:
    """Parsed BVH hierarchy (file units, file frame).

    names: (J,) joint names, end sites ``<parent>_end``; parents: (J,);
    offsets: (J, 3); channels: per joint the channel names (empty for end sites);
    channel_start: (J,) first column of each joint in a motion row.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    channel_start: np.ndarray

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions with every rotation zero, file units."""
        pos = np.zeros((len(self.names), 3))
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] + (pos[p] if p >= 0 else 0.0)
        return pos


def _tokens(text: str):
    for line_no, line in enumerate(text.splitlines(), 1):
        for tok in line.replace("{", " { ").replace("}", " } ").split():
            yield line_no, tok


def parse_bvh(path: str | Path) -> tuple[BvhSkeleton, np.ndarray, float]:
    """Read a BVH file -> (skeleton, motion (F, C) raw channel values, frame time in s)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise InputError(f"cannot read BVH file: {err}", path=path, fix="check the path") from err
    head, sep, motion_text = text.partition("MOTION")
    if not sep or "HIERARCHY" not in head:
        raise InputError(
            "not a BVH file (no HIERARCHY/MOTION sections)",
            path=path,
            fix="pass a .bvh motion file",
        )
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    starts: list[int] = []
    stack: list[int] = []
    pending: int | None = None
    ncol = 0
    toks = list(_tokens(head.split("HIERARCHY", 1)[1]))
    i = 0
    try:
        while i < len(toks):
            _, t = toks[i]
            if t in ("ROOT", "JOINT"):
                name = toks[i + 1][1]
                parents.append(stack[-1] if stack else -1)
                names.append(name)
                offsets.append([0.0, 0.0, 0.0])
                channels.append(())
                starts.append(ncol)
                pending = len(names) - 1
                i += 2
            elif t == "End":
                parent = stack[-1]
                names.append(f"{names[parent]}_end")
                parents.append(parent)
                offsets.append([0.0, 0.0, 0.0])
                channels.append(())
                starts.append(ncol)
                pending = len(names) - 1
                i += 2
            elif t == "{":
                if pending is None:
                    raise ValueError("unexpected '{'")
                stack.append(pending)
                pending = None
                i += 1
            elif t == "}":
                stack.pop()
                i += 1
            elif t == "OFFSET":
                offsets[stack[-1]] = [float(toks[i + k][1]) for k in (1, 2, 3)]
                i += 4
            elif t == "CHANNELS":
                n = int(toks[i + 1][1])
                chans = tuple(toks[i + 2 + k][1] for k in range(n))
                channels[stack[-1]] = chans
                starts[stack[-1]] = ncol
                ncol += n
                i += 2 + n
            else:
                raise ValueError(f"unexpected token {t!r}")
    except (IndexError, ValueError) as err:
        line = toks[min(i, len(toks) - 1)][0] if toks else 0
        raise InputError(
            f"malformed BVH hierarchy near line {line}: {err}",
            path=path,
            fix="check the file is a complete BVH export",
        ) from err
    # Channel columns must be contiguous in declaration order (they are, as parsed).
    lines = [ln for ln in motion_text.splitlines() if ln.strip()]
    try:
        nframes = int(lines[0].split(":")[1])
        frame_time = float(lines[1].split(":")[1])
        body = lines[2 : 2 + nframes]
        motion = np.array(" ".join(body).split(), dtype=float)
        if motion.size != nframes * ncol or len(body) != nframes:
            raise ValueError(
                f"{motion.size} values in {len(body)} rows, expected {nframes} rows of {ncol}"
            )
        motion = motion.reshape(nframes, ncol)
    except (IndexError, ValueError) as err:
        raise InputError(
            f"malformed BVH MOTION section: {err}",
            path=path,
            fix="check the Frames and Frame Time lines",
        ) from err
    if motion.ndim != 2 or motion.shape[0] != nframes or motion.shape[1] != ncol:
        raise InputError(
            f"BVH motion has shape {motion.shape}, expected ({nframes}, {ncol})",
            path=path,
            fix="the file is truncated or its channel count does not match the hierarchy",
        )
    skel = BvhSkeleton(
        tuple(names), np.array(parents), np.array(offsets), tuple(channels), np.array(starts)
    )
    return skel, motion, frame_time


def bvh_forward(skel: BvhSkeleton, motion: np.ndarray):
    """Forward kinematics in the file frame.

    motion: (F, C) channel values (degrees for rotations).
    Returns positions (F, J, 3) file units and global rotations (F, J, 3, 3).
    """
    F, J = motion.shape[0], len(skel.names)
    pos = np.zeros((F, J, 3))
    rot = np.zeros((F, J, 3, 3))
    for j in range(J):
        chans = skel.channels[j]
        c0 = skel.channel_start[j]
        local_t = np.broadcast_to(skel.offsets[j], (F, 3)).copy()
        rot_axes, rot_cols = "", []
        for k, ch in enumerate(chans):
            col = motion[:, c0 + k]
            low = ch.lower()
            if low.endswith("position"):
                local_t[:, "xyz".index(low[0])] += col
            elif low.endswith("rotation"):
                rot_axes += low[0].upper()
                rot_cols.append(col)
        if rot_axes:
            local_r = euler_to_rotmat(np.deg2rad(np.stack(rot_cols, -1)), rot_axes)
        else:
            local_r = np.broadcast_to(np.eye(3), (F, 3, 3))
        p = skel.parents[j]
        if p < 0:
            rot[:, j] = local_r
            pos[:, j] = local_t
        else:
            rot[:, j] = rot[:, p] @ local_r
            pos[:, j] = pos[:, p] + np.einsum("fab,fb->fa", rot[:, p], local_t)
    return pos, rot


def guess_unit_m(rest_height: float) -> float:
    """Metres per file unit from a rest skeleton's height in file units (a person ~1.2-2.1 m)."""
    for unit in (1.0, 0.01, 0.0254, CMU_ASF_UNIT_M, 0.001):
        if 1.3 <= rest_height * unit <= 2.3:
            return unit
    raise ValueError(f"rest height {rest_height:g} matches no known unit")


def load_bvh(
    path: str | Path, unit_m: float | None = None, height_m: float | None = None
) -> MocapClip:
    """Read a BVH file into a :class:`MocapClip` (world: metres, Z up).

    unit_m: metres per file unit; height_m: scale so the rest skeleton is this tall.
    At most one of them; with neither the unit is guessed (module docstring).
    """
    path = Path(path)
    skel, motion, frame_time = parse_bvh(path)
    if frame_time <= 0:
        raise InputError("BVH Frame Time must be positive", path=path, fix="fix the header")
    scale = bvh_scale(skel, unit_m, height_m, path)
    pos, rot = bvh_forward(skel, motion)
    pos, rot = y_up_to_world(pos, scale, rot)
    return MocapClip(path.stem, skel.names, skel.parents, pos, fps_from_frame_time(frame_time), rot)


def fps_from_frame_time(frame_time: float) -> float:
    """Frames per second from a frame duration, snapped to an integer when within 0.1%."""
    if frame_time <= 0:
        raise ValueError("frame time must be positive")
    fps = 1.0 / frame_time
    return float(round(fps)) if abs(fps - round(fps)) < 1e-3 * fps else fps


def bvh_scale(
    skel: BvhSkeleton, unit_m: float | None, height_m: float | None, path: Path | None = None
) -> float:
    """Metres per file unit for ``load_bvh``'s ``unit_m`` / ``height_m`` arguments."""
    if unit_m is not None and height_m is not None:
        raise ValueError("give unit_m or height_m, not both")
    if unit_m is not None:
        return float(unit_m)
    rest_h = standing_height(skel.rest_positions())
    if height_m is not None:
        return float(height_m) / rest_h
    try:
        unit = guess_unit_m(rest_h)
    except ValueError as err:
        raise InputError(
            str(err), path=path, fix="pass unit_m (metres per file unit) or height_m"
        ) from err
    log.info(
        "%s: rest height %.3g file units, assuming %.5g m per unit",
        path.name if path else "bvh",
        rest_h,
        unit,
    )
    return unit
