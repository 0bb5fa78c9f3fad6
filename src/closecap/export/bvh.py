"""BVH export of one person's motion on the body model's skeleton.

The hierarchy's offsets are the person's shaped rest joints (metres). The root
has six channels (position, then ``Zrotation Xrotation Yrotation``), every other
joint three, angles in degrees; ``R = Rz @ Rx @ Ry`` per joint, relative to its
parent, as BVH readers (Blender, MotionBuilder) expect. Positions are written
in a Y-up frame obtained by ``world_to_bvh`` (3, 3), default identity: offsets
``W (J_j - J_parent)``, root position ``W (R(Rh) J_root + Th)``, local rotations
``W R W^T``. Joint names become unique whitespace-free tokens; each leaf gets an End
Site that continues its bone. Motion row ``k`` is frame ``k`` of the sequence.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from closecap.io.atomic import atomic_writer


def _end_site(rest_joints: np.ndarray, parents: np.ndarray, j: int, W: np.ndarray) -> np.ndarray:
    """(3,) End Site offset of leaf joint ``j`` in the BVH frame: it continues the parent
    bone by a quarter of its length (2-10 cm), so a leaf bone (head, hands, feet) points the
    right way in Blender and MotionBuilder; straight up (+Y) for a lone root."""
    p = int(parents[j])
    bone = W @ (rest_joints[j] - rest_joints[p]) if p >= 0 else np.zeros(3)
    n = float(np.linalg.norm(bone))
    if n < 1e-9:
        return np.array([0.0, 0.05, 0.0])
    return bone / n * float(np.clip(0.25 * n, 0.02, 0.10))


def _euler_zxy_deg(rot: Rotation) -> np.ndarray:
    """(T,) rotations -> (T, 3) intrinsic Z, X, Y angles in degrees (``R = Rz @ Rx @ Ry``).

    At gimbal lock (X at +-90 degrees) SciPy warns and sets the Y angle to zero; the angles
    still compose to the same rotation, so the warning is silenced here.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        return rot.as_euler("ZXY", degrees=True)


def _bvh_names(joint_names, J: int) -> list[str]:
    """One whitespace-free, unique token per joint (BVH parsers split on whitespace)."""
    raw = list(joint_names) if joint_names else [f"joint_{i}" for i in range(J)]
    out: list[str] = []
    seen: set[str] = set()
    for i, name in enumerate(raw):
        tok = re.sub(r"[\s{}]+", "_", str(name).strip()) or f"joint_{i}"
        if tok in seen:
            tok = f"{tok}_{i}"
        seen.add(tok)
        out.append(tok)
    return out


def write_bvh(
    path: str | Path,
    rest_joints: np.ndarray,
    parents: np.ndarray,
    poses: np.ndarray,
    Rh: np.ndarray,
    Th: np.ndarray,
    fps: float,
    joint_names: list[str] | tuple[str, ...] | None = None,
    world_to_bvh: np.ndarray | None = None,
) -> None:
    """Write one person's motion as BVH.

    rest_joints: (J, 3) shaped rest joints in the model frame, metres.
    parents: (J,) parent index per joint, -1 for the root (parents precede children).
    poses: (T, J, 3) local axis-angle per joint. Rh, Th: (T, 3) global rotation/translation.
    """
    T = poses.shape[0]
    header, order = bvh_header(rest_joints, parents, T, fps, joint_names, world_to_bvh)
    # Written CHUNK frames at a time: a long take's motion (tens of MB of text) is never
    # held whole; every frame's numbers are computed from that frame alone.
    with atomic_writer(path) as fh:
        fh.write(header)
        for s in range(0, T, CHUNK):
            sl = slice(s, min(s + CHUNK, T))
            fh.write(
                bvh_motion(rest_joints, parents, order, poses[sl], Rh[sl], Th[sl], world_to_bvh)
            )


def bvh_header(
    rest_joints: np.ndarray,
    parents: np.ndarray,
    frames: int,
    fps: float,
    joint_names: list[str] | tuple[str, ...] | None = None,
    world_to_bvh: np.ndarray | None = None,
) -> tuple[bytes, list[int]]:
    """The BVH file up to its first motion row (hierarchy, ``Frames: frames``, frame time)
    and the joints in the order of the motion columns (arguments as :func:`write_bvh`)."""
    J = rest_joints.shape[0]
    names = _bvh_names(joint_names, J)
    W = np.eye(3) if world_to_bvh is None else np.asarray(world_to_bvh, float)
    children: dict[int, list[int]] = {i: [] for i in range(J)}
    for i in range(J):
        if parents[i] >= 0:
            children[int(parents[i])].append(i)
    root = int(np.flatnonzero(np.asarray(parents) < 0)[0])
    order: list[int] = []
    lines: list[str] = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        order.append(j)
        if j == root:
            lines.append(f"ROOT {names[j]}")
            lines.append(f"{ind}{{")
            lines.append(f"{ind}  OFFSET 0.000000 0.000000 0.000000")
            lines.append(
                f"{ind}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"
            )
        else:
            off = W @ (rest_joints[j] - rest_joints[parents[j]])
            lines.append(f"{ind}JOINT {names[j]}")
            lines.append(f"{ind}{{")
            lines.append(f"{ind}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
            lines.append(f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation")
        if children[j]:
            for c in children[j]:
                emit(c, depth + 1)
        else:
            end = _end_site(rest_joints, parents, j, W)
            lines.append(f"{ind}  End Site")
            lines.append(f"{ind}  {{")
            lines.append(f"{ind}    OFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}")
            lines.append(f"{ind}  }}")
        lines.append(f"{ind}}}")

    emit(root, 0)
    lines += ["MOTION", f"Frames: {int(frames)}", f"Frame Time: {1.0 / fps:.8f}"]
    return ("\n".join(lines) + "\n").encode(), order


def bvh_motion(
    rest_joints: np.ndarray,
    parents: np.ndarray,
    order: list[int],
    poses: np.ndarray,
    Rh: np.ndarray,
    Th: np.ndarray,
    world_to_bvh: np.ndarray | None = None,
) -> bytes:
    """The motion rows of ``poses`` (T, J, 3), ``Rh``, ``Th`` (T, 3), one line per frame
    (``order`` from :func:`bvh_header`). Each row depends on its frame alone: the rows of
    consecutive pieces of a sequence, joined, are the rows of the whole sequence."""
    T = poses.shape[0]
    if T == 0:
        return b""
    W = np.eye(3) if world_to_bvh is None else np.asarray(world_to_bvh, float)
    root = int(np.flatnonzero(np.asarray(parents) < 0)[0])
    if T == 1:  # a (1, 3) @ (3, 3) product takes BLAS's other path: its last bits differ
        poses, Rh, Th = (np.concatenate([a, a]) for a in (poses, Rh, Th))
    motion = _motion_rows(rest_joints, root, order, poses, Rh, Th, W)[:T]
    return "".join(" ".join(f"{x:.5f}" for x in row) + "\n" for row in motion).encode()


CHUNK = 2048  # frames of motion computed and written at a time


def _motion_rows(rest_joints, root: int, order: list[int], poses, Rh, Th, W) -> np.ndarray:
    """(T, 3 + 3 J) BVH motion rows of ``poses`` (T, J, 3), ``Rh``, ``Th`` (T, 3): the
    root's position, then each joint's Z X Y angles in degrees, joints in ``order``."""
    T, J = poses.shape[:2]
    # The root's world rotation and position: W R(Rh) [R(pose_root) at J_root] + W Th.
    # Offsets are written in the BVH frame (W @ model offset), so every local rotation is
    # conjugated by W: R_bvh = W R W^T.
    R_glob = (
        Rotation.from_matrix(W)
        * Rotation.from_rotvec(Rh)
        * Rotation.from_rotvec(poses[:, root])
        * Rotation.from_matrix(W.T)
    )
    root_pos = (Rotation.from_rotvec(Rh).apply(np.tile(rest_joints[root], (T, 1))) + Th) @ W.T
    eul = np.zeros((T, J, 3))
    eul[:, root] = _euler_zxy_deg(R_glob)
    for j in range(J):
        if j != root:
            rj = (
                Rotation.from_matrix(W)
                * Rotation.from_rotvec(poses[:, j])
                * Rotation.from_matrix(W.T)
            )
            eul[:, j] = _euler_zxy_deg(rj)
    cols = [root_pos] + [eul[:, j] for j in order]
    return np.concatenate(cols, axis=1)
