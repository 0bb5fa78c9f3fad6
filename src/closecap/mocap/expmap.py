"""Exponential-map CMU clips (the CMU-Mocap benchmark of Li et al. CVPR 2018).

Each text row holds 3 + 3 * J floats: the root position (CMU ASF units, Y up)
then one exponential map (axis-angle, radians) per joint of the skeleton file
(``skeleton_38_inferred.json``: ``names``, ``parents``, ``offsets_asf_units``).
Forward kinematics follows that data's row-vector convention::

    R_i = exp(r_i) @ R_parent            (R_0 = exp(r_0))
    x_i = offset_i @ R_parent + x_parent  (x_0 = root position + offset_0)

so in column-vector form the global orientation of joint i is ``R_i.T``.
Joint positions are bone starts, named as in the skeleton file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.mocap.clip import CMU_ASF_UNIT_M, MocapClip, y_up_to_world
from closecap.mocap.so3 import rotvec_to_rotmat


@dataclass(frozen=True)
class ExpmapSkeleton:
    names: tuple[str, ...]
    parents: np.ndarray  # (J,)
    offsets: np.ndarray  # (J, 3) ASF units, in the parent's (row-vector) frame


def load_expmap_skeleton(path: str | Path) -> ExpmapSkeleton:
    """Read ``skeleton_38_inferred.json`` (or a file with the same keys)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        sk = ExpmapSkeleton(
            tuple(data["names"]),
            np.asarray(data["parents"], int),
            np.asarray(data["offsets_asf_units"], float),
        )
    except (OSError, ValueError, KeyError) as err:
        raise InputError(
            f"cannot read expmap skeleton: {err}",
            path=path,
            fix="pass skeleton_38_inferred.json (names, parents, offsets_asf_units)",
        ) from err
    if not (len(sk.names) == len(sk.parents) == len(sk.offsets)):
        raise InputError(
            "skeleton names, parents and offsets differ in length",
            path=path,
            fix="check the skeleton file",
        )
    return sk


def expmap_forward(skel: ExpmapSkeleton, rows: np.ndarray):
    """rows: (F, 3 + 3J) -> positions (F, J, 3) ASF units and global rotations (F, J, 3, 3)
    (column-vector convention, file frame)."""
    F = rows.shape[0]
    J = len(skel.names)
    root = rows[:, :3]
    R_local = rotvec_to_rotmat(rows[:, 3:].reshape(F, J, 3))
    R = np.zeros((F, J, 3, 3))  # row-vector convention, as in the data's own code
    x = np.zeros((F, J, 3))
    for i, p in enumerate(skel.parents):
        if p < 0:
            R[:, i] = R_local[:, i]
            x[:, i] = root + skel.offsets[i]
        else:
            R[:, i] = R_local[:, i] @ R[:, p]
            x[:, i] = skel.offsets[i] @ R[:, p] + x[:, p]
    return x, np.swapaxes(R, -1, -2)


def restore_thorax(skel: ExpmapSkeleton) -> ExpmapSkeleton:
    """Give the thorax bone the upper back's offset when the skeleton has it at zero.

    The converter's hard-coded skeleton has a zero-length thorax, so its neck and
    shoulders sit ~11 cm too low on the spine; real CMU ASF skeletons have
    ``thorax`` about as long as ``upperback`` (1.98-2.21 vs 1.96-2.20 units in the
    four ASF files here). The data's thorax rotations are kept and now act on it.
    """
    names = skel.names
    if not {"thorax", "lowerneck", "upperback"} <= set(names):
        return skel
    th, ln = names.index("thorax"), names.index("lowerneck")
    if skel.parents[ln] != th or np.any(skel.offsets[ln] != 0):
        return skel
    offsets = skel.offsets.copy()
    offsets[ln] = offsets[th]  # the upper back's bone vector
    for j, p in enumerate(skel.parents):  # clavicles start at the thorax's end too
        if p == th and j != ln and np.all(offsets[j] == 0):
            offsets[j] = offsets[th]
    return ExpmapSkeleton(names, skel.parents, offsets)


def load_expmap(
    path: str | Path,
    skeleton: str | Path | ExpmapSkeleton | None = None,
    fps: float = 120.0,
    fix_thorax: bool = True,
) -> MocapClip:
    """Read one expmap CSV clip into a :class:`MocapClip` (metres, Z up).

    skeleton: the skeleton JSON (default: ``skeleton_38_inferred.json`` in the
    folder above ``cmu_mocap/``, searched upwards from the clip);
    fix_thorax: restore the thorax bone the converter's skeleton lacks
    (:func:`restore_thorax`).
    """
    path = Path(path)
    if skeleton is None:
        skeleton = _find_skeleton(path)
    skel = skeleton if isinstance(skeleton, ExpmapSkeleton) else load_expmap_skeleton(skeleton)
    if fix_thorax:
        skel = restore_thorax(skel)
    try:
        rows = np.loadtxt(path, delimiter=",", ndmin=2)
    except (OSError, ValueError) as err:
        raise InputError(
            f"cannot read expmap clip: {err}",
            path=path,
            fix="expected comma-separated rows of 3 + 3*J floats",
        ) from err
    J = len(skel.names)
    if rows.shape[1] != 3 + 3 * J:
        raise InputError(
            f"rows have {rows.shape[1]} values, skeleton needs {3 + 3 * J}",
            path=path,
            fix="use the skeleton file that matches these clips",
        )
    pos, rot = expmap_forward(skel, rows)
    pos, rot = y_up_to_world(pos, CMU_ASF_UNIT_M, rot)
    return MocapClip(path.stem, skel.names, skel.parents, pos, float(fps), rot)


def _find_skeleton(path: Path) -> Path:
    for folder in path.resolve().parents:
        cand = folder / "skeleton_38_inferred.json"
        if cand.exists():
            return cand
    raise InputError(
        "no skeleton_38_inferred.json found above the clip", path=path, fix="pass skeleton=PATH"
    )
