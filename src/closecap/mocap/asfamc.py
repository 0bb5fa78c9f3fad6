"""Acclaim ASF (skeleton) + AMC (motion) reader, as used by the CMU mocap database.

ASF conventions (Acclaim spec, as CMU's own player applies them): a bone has a
``direction`` (unit vector in the world frame at rest), a ``length`` and an
``axis a b c ORDER`` giving its local frame ``C`` (``ORDER = XYZ`` means rotate
about X first, so ``C = Rz(c) Ry(b) Rx(a)``). The AMC gives per bone the
degrees of freedom listed in ``dof`` (``rx ry rz``), composed the same way into
``M``. The global rotation of bone b is ``R_b = R_parent C M C^-1`` and its end
is ``start + length * R_b @ direction``.

Joints of the returned clip sit where bones *start* (named after the bone,
the naming of the CMU expmap skeleton: ``lfemur`` is the hip, ``ltibia`` the
knee), plus ``<bone>_end`` for bones without children; ``root`` is the root.
Lengths are scaled by ``:units length`` (CMU: 0.45, so 1 unit = 1/0.45 inch).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from closecap.errors import InputError
from closecap.mocap.clip import MocapClip, y_up_to_world
from closecap.mocap.so3 import axis_rotmat


@dataclass(frozen=True)
class AsfBone:
    name: str
    direction: np.ndarray  # (3,) unit, world frame at rest
    length: float  # file length units
    axis: np.ndarray  # (3,) degrees (or radians, per :units angle)
    axis_order: str  # e.g. "XYZ"
    dof: tuple[str, ...]  # e.g. ("rx", "ry", "rz")


@dataclass(frozen=True)
class AsfSkeleton:
    """Parsed ASF: bones by name, parent bone of each bone ("root" for the root's children)."""

    bones: dict
    parent: dict
    order: tuple[str, ...]  # root channel order, e.g. TX TY TZ RX RY RZ
    root_axis: str
    root_position: np.ndarray
    root_orientation: np.ndarray
    length_unit: float  # ":units length" (metres per unit = 0.0254 / length_unit)
    degrees: bool


def _ordered_rot(angles: dict, order: str) -> np.ndarray:
    """Rotation applying axes in ``order`` (first letter first): ``R_last ... R_first``.

    angles: axis letter -> (F,) radians (missing axes are zero).
    """
    F = len(next(iter(angles.values()))) if angles else 1
    R = np.broadcast_to(np.eye(3), (F, 3, 3)).copy()
    for ax in order:
        if ax in angles:
            R = axis_rotmat(ax, angles[ax]) @ R
    return R


def _axis_frame(xyz_angles: np.ndarray, order: str) -> np.ndarray:
    """(1, 3, 3) frame of an ASF ``axis`` line (angles about X, Y, Z in radians)."""
    return _ordered_rot(
        {ax: np.full(1, float(v)) for ax, v in zip("XYZ", xyz_angles, strict=True)}, order
    )


def parse_asf(path: str | Path) -> AsfSkeleton:
    """Read an ASF skeleton file."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as err:
        raise InputError(f"cannot read ASF file: {err}", path=path, fix="check the path") from err
    section = None
    bones: dict = {}
    parent: dict = {}
    cur: dict | None = None
    length_unit, degrees = 1.0, True
    order, root_axis = ("TX", "TY", "TZ", "RX", "RY", "RZ"), "XYZ"
    root_pos, root_ori = np.zeros(3), np.zeros(3)
    try:
        for raw in lines:
            line = raw.split("#", 1)[0].strip()
            if not line:
                continue
            if line.startswith(":"):
                section = line.split()[0][1:].lower()
                continue
            tok = line.split()
            key = tok[0].lower()
            if section == "units":
                if key == "length":
                    length_unit = float(tok[1])
                elif key == "angle":
                    degrees = tok[1].lower().startswith("deg")
            elif section == "root":
                if key == "order":
                    order = tuple(t.upper() for t in tok[1:])
                elif key == "axis":
                    root_axis = tok[1].upper()
                elif key == "position":
                    root_pos = np.array([float(t) for t in tok[1:4]])
                elif key == "orientation":
                    root_ori = np.array([float(t) for t in tok[1:4]])
            elif section == "bonedata":
                if key == "begin":
                    cur = {"dof": ()}
                elif key == "end":
                    b = AsfBone(
                        cur["name"],
                        np.asarray(cur["direction"], float),
                        float(cur["length"]),
                        np.asarray(cur["axis"], float),
                        cur["axis_order"],
                        cur["dof"],
                    )
                    bones[b.name] = b
                    cur = None
                elif cur is not None:
                    if key == "name":
                        cur["name"] = tok[1]
                    elif key == "direction":
                        cur["direction"] = [float(t) for t in tok[1:4]]
                    elif key == "length":
                        cur["length"] = float(tok[1])
                    elif key == "axis":
                        cur["axis"] = [float(t) for t in tok[1:4]]
                        cur["axis_order"] = tok[4].upper() if len(tok) > 4 else "XYZ"
                    elif key == "dof":
                        cur["dof"] = tuple(t.lower() for t in tok[1:])
            elif section == "hierarchy":
                if key in ("begin", "end"):
                    continue
                for child in tok[1:]:
                    parent[child] = tok[0]
    except (IndexError, KeyError, ValueError) as err:
        raise InputError(
            f"malformed ASF file: {err}",
            path=path,
            fix="check the :bonedata and :hierarchy sections",
        ) from err
    missing = [b for b in bones if b not in parent]
    if not bones or missing:
        raise InputError(
            f"ASF bones without a parent in :hierarchy: {missing[:5]}",
            path=path,
            fix="check the :hierarchy section",
        )
    return AsfSkeleton(bones, parent, order, root_axis, root_pos, root_ori, length_unit, degrees)


def parse_amc(path: str | Path, skel: AsfSkeleton) -> dict:
    """Read an AMC motion -> {bone name or "root": (F, n_values) float array}."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as err:
        raise InputError(f"cannot read AMC file: {err}", path=path, fix="check the path") from err
    frames: list[dict] = []
    try:
        for raw in lines:
            line = raw.strip()
            if not line or line.startswith(("#", ":")):
                continue
            tok = line.split()
            if len(tok) == 1 and tok[0].isdigit():
                frames.append({})
                continue
            if not frames:
                raise ValueError("values before the first frame number")
            frames[-1][tok[0]] = [float(t) for t in tok[1:]]
    except ValueError as err:
        raise InputError(
            f"malformed AMC file: {err}", path=path, fix="check it is an AMC motion for this ASF"
        ) from err
    if not frames:
        raise InputError("AMC file has no frames", path=path, fix="check the file")
    names = set(frames[0])
    out = {}
    for name in names:
        try:
            out[name] = np.array([f[name] for f in frames], dtype=float)
        except KeyError as err:
            raise InputError(
                f"AMC frame lacks bone {err}",
                path=path,
                fix="the file is truncated or inconsistent",
            ) from err
    if "root" not in out:
        raise InputError("AMC has no root values", path=path, fix="check the file")
    return out


def asf_forward(skel: AsfSkeleton, motion: dict):
    """Forward kinematics in the file frame (Y up, file units).

    Returns joint names (J,), parents (J,), positions (F, J, 3) and global rotations
    (F, J, 3, 3) of the bone starting at each joint (identity for end sites' parents
    frame is copied), with the joint layout of the module docstring.
    """
    to_rad = np.pi / 180.0 if skel.degrees else 1.0
    root = motion["root"]
    F = root.shape[0]
    trans = np.tile(skel.root_position, (F, 1)).astype(float)
    rot_angles: dict = {}
    for k, ch in enumerate(skel.order):
        if ch.startswith("T"):
            trans[:, "XYZ".index(ch[1])] += root[:, k]
        elif ch.startswith("R"):
            rot_angles[ch[1]] = root[:, k] * to_rad
    C_root = _axis_frame(skel.root_orientation * to_rad, skel.root_axis)
    R_root = C_root @ _ordered_rot(rot_angles, skel.root_axis) @ np.swapaxes(C_root, -1, -2)
    names = ["root"]
    parents = [-1]
    pos = [trans]
    rots = [R_root]
    index = {"root": 0}
    bone_rot = {"root": R_root}
    bone_end = {"root": trans}
    children: dict = {}
    for b, p in skel.parent.items():
        children.setdefault(p, []).append(b)
    todo = list(children.get("root", []))
    while todo:
        b = todo.pop(0)
        bone = skel.bones[b]
        p = skel.parent[b]
        C = _axis_frame(bone.axis * to_rad, bone.axis_order)
        angles = {}
        vals = motion.get(b)
        for k, d in enumerate(bone.dof):
            if d.startswith("r") and vals is not None:
                angles[d[1].upper()] = vals[:, k] * to_rad
        M = _ordered_rot(angles, bone.axis_order) if angles else np.eye(3)[None]
        R = bone_rot[p] @ C @ M @ np.swapaxes(C, -1, -2)
        R = np.broadcast_to(R, (F, 3, 3))
        start = bone_end[p]
        end = start + bone.length * np.einsum("fab,b->fa", R, bone.direction)
        names.append(b)
        parents.append(index[p])
        index[b] = len(names) - 1
        pos.append(start)
        rots.append(R)
        bone_rot[b] = R
        bone_end[b] = end
        kids = children.get(b, [])
        if not kids:
            names.append(f"{b}_end")
            parents.append(index[b])
            pos.append(end)
            rots.append(R)
        todo.extend(kids)
    return (tuple(names), np.array(parents), np.stack(pos, 1), np.stack(rots, 1))


def load_asf_amc(asf_path: str | Path, amc_path: str | Path, fps: float = 120.0) -> MocapClip:
    """Read an ASF skeleton and AMC motion into a :class:`MocapClip` (metres, Z up).

    fps: AMC files do not store a rate; CMU captures are 120 fps.
    """
    skel = parse_asf(asf_path)
    motion = parse_amc(amc_path, skel)
    names, parents, pos, rot = asf_forward(skel, motion)
    unit_m = 0.0254 / skel.length_unit
    pos, rot = y_up_to_world(pos, unit_m, rot)
    return MocapClip(Path(amc_path).stem, names, parents, pos, float(fps), rot)
