"""A tiny procedural body model (boxes on a 16-joint tree) for tests and quick scenes.

Not a realistic body: a closed mesh made of one box per bone (torso, limbs, head) plus
a 2 cm cube at each COCO23 keypoint, rigidly skinned, with a keypoint regressor that
averages each keypoint cube. It has the real ``BodyModel`` type (built with
:func:`closecap.body.build_model`), so every stage runs on it; it is the fallback
when the embedded default model is absent, and keeps evaluation tests fast
(264 vertices). World: Z up, metres, facing -Y at zero pose (its left is +X), feet at z = 0.

Betas: 0 = overall scale (+10 % per unit), 1 = girth (+20 % box width per unit).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from closecap.body import BodyModel, build_model, load_body_model
from closecap.errors import CloseCapError, InputError
from closecap.keypoints import COCO23_NAMES

JOINTS = (
    "pelvis",
    "spine",
    "neck",
    "head",
    "left_shoulder",
    "left_elbow",
    "left_wrist",
    "right_shoulder",
    "right_elbow",
    "right_wrist",
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_hip",
    "right_knee",
    "right_ankle",
)
PARENTS = (-1, 0, 1, 2, 2, 4, 5, 2, 7, 8, 0, 10, 11, 0, 13, 14)
# Rest joint positions (x = person's left, -y = forward, z = up), metres.
_REST = {
    "pelvis": (0, 0, 0.95),
    "spine": (0, 0, 1.2),
    "neck": (0, 0, 1.5),
    "head": (0, 0, 1.62),
    "left_shoulder": (0.19, 0, 1.45),
    "left_elbow": (0.45, 0, 1.42),
    "left_wrist": (0.7, 0, 1.4),
    "right_shoulder": (-0.19, 0, 1.45),
    "right_elbow": (-0.45, 0, 1.42),
    "right_wrist": (-0.7, 0, 1.4),
    "left_hip": (0.1, 0, 0.92),
    "left_knee": (0.11, 0, 0.5),
    "left_ankle": (0.12, 0, 0.08),
    "right_hip": (-0.1, 0, 0.92),
    "right_knee": (-0.11, 0, 0.5),
    "right_ankle": (-0.12, 0, 0.08),
}
# Boxes: (from joint, to joint, half width, skinning joint)
_BOXES = (
    ("pelvis", "neck", 0.14, "spine"),
    ("neck", "head", 0.05, "neck"),
    ("left_shoulder", "left_elbow", 0.045, "left_shoulder"),
    ("left_elbow", "left_wrist", 0.04, "left_elbow"),
    ("right_shoulder", "right_elbow", 0.045, "right_shoulder"),
    ("right_elbow", "right_wrist", 0.04, "right_elbow"),
    ("left_hip", "left_knee", 0.065, "left_hip"),
    ("left_knee", "left_ankle", 0.05, "left_knee"),
    ("right_hip", "right_knee", 0.065, "right_hip"),
    ("right_knee", "right_ankle", 0.05, "right_knee"),
)
# COCO23 keypoints: (position, skinning joint)
_KEYPOINTS = {
    "nose": ((0, -0.1, 1.66), "head"),
    "left_eye": ((0.035, -0.08, 1.7), "head"),
    "right_eye": ((-0.035, -0.08, 1.7), "head"),
    "left_ear": ((0.08, 0, 1.67), "head"),
    "right_ear": ((-0.08, 0, 1.67), "head"),
    "left_shoulder": ((0.19, 0, 1.45), "left_shoulder"),
    "right_shoulder": ((-0.19, 0, 1.45), "right_shoulder"),
    "left_elbow": ((0.45, 0, 1.42), "left_elbow"),
    "right_elbow": ((-0.45, 0, 1.42), "right_elbow"),
    "left_wrist": ((0.7, 0, 1.4), "left_wrist"),
    "right_wrist": ((-0.7, 0, 1.4), "right_wrist"),
    "left_hip": ((0.1, 0, 0.92), "left_hip"),
    "right_hip": ((-0.1, 0, 0.92), "right_hip"),
    "left_knee": ((0.11, 0, 0.5), "left_knee"),
    "right_knee": ((-0.11, 0, 0.5), "right_knee"),
    "left_ankle": ((0.12, 0, 0.08), "left_ankle"),
    "right_ankle": ((-0.12, 0, 0.08), "right_ankle"),
    "left_big_toe": ((0.1, -0.18, 0.02), "left_ankle"),
    "left_small_toe": ((0.16, -0.16, 0.02), "left_ankle"),
    "left_heel": ((0.12, 0.05, 0.02), "left_ankle"),
    "right_big_toe": ((-0.1, -0.18, 0.02), "right_ankle"),
    "right_small_toe": ((-0.16, -0.16, 0.02), "right_ankle"),
    "right_heel": ((-0.12, 0.05, 0.02), "right_ankle"),
}
# Outward triangles of a box whose corner index is 4*(w>0) + 2*(u>0) + (v>0) for a
# right-handed frame (w, u, v).
_BOX_FACES = np.array(
    [
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ]
)


def _box(a: np.ndarray, b: np.ndarray, half: float, pad: float) -> np.ndarray:
    """8 corners of a box from a to b (extended by ``pad`` at both ends), (8, 3)."""
    w = b - a
    length = np.linalg.norm(w)
    w = w / length
    ref = np.array([0.0, 1.0, 0.0]) if abs(w[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(ref, w)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    out = []
    for e in (-pad, length + pad):
        for su in (-1, 1):
            for sv in (-1, 1):
                out.append(a + w * e + half * (su * u + sv * v))
    return np.array(out)


@lru_cache(maxsize=1)
def _arrays() -> dict:
    jidx = {n: i for i, n in enumerate(JOINTS)}
    verts, faces, owner, girth = [], [], [], []
    for a, b, half, j in _BOXES:
        pa, pb = np.array(_REST[a], float), np.array(_REST[b], float)
        faces.append(_BOX_FACES + sum(len(x) for x in verts))
        verts.append(_box(pa, pb, half, pad=0.5 * half))
        owner += [jidx[j]] * 8
        girth.append(np.tile((pa + pb) / 2, (8, 1)))
    kreg = np.zeros((len(COCO23_NAMES), 0))
    kp_rows = []
    for k, name in enumerate(COCO23_NAMES):
        pos, j = _KEYPOINTS[name]
        c = np.array(pos, float)
        faces.append(_BOX_FACES + sum(len(x) for x in verts))
        verts.append(_box(c - [0, 0, 0.01], c + [0, 0, 0.01], 0.01, pad=0.0))
        owner += [jidx[j]] * 8
        girth.append(np.tile(c, (8, 1)))
        kp_rows.append((k, sum(len(x) for x in verts) - 8))
    v = np.concatenate(verts)
    nv = len(v)
    kreg = np.zeros((len(COCO23_NAMES), nv))
    for k, start in kp_rows:
        kreg[k, start : start + 8] = 1.0 / 8
    weights = np.zeros((nv, len(JOINTS)))
    weights[np.arange(nv), owner] = 1.0
    jreg = np.zeros((len(JOINTS), nv))
    # joint regressor: each joint = mean of the keypoint cube at the same place when there
    # is one, else the rest position held by an anchor: build it from the boxes' ends
    rest = np.array([_REST[n] for n in JOINTS], float)
    for j in range(len(JOINTS)):
        d = np.linalg.norm(v - rest[j], axis=1)
        near = np.argsort(d)[:8]
        # least-squares weights reproducing the rest joint exactly from 8 near vertices
        A = np.vstack([v[near].T, np.ones(8)])
        w, *_ = np.linalg.lstsq(A, np.append(rest[j], 1.0), rcond=None)
        jreg[j, near] = w
    shapedirs = np.zeros((nv, 3, 2))
    shapedirs[:, :, 0] = 0.1 * (v - [0, 0, 0])  # overall scale about the feet
    shapedirs[:, :, 1] = 0.2 * (v - np.concatenate(girth))
    shapedirs[:, 2, 1] = 0.0
    kt = np.stack([np.array(PARENTS), np.arange(len(JOINTS))])
    return {
        "v_template": v,
        "shapedirs": shapedirs,
        "J_regressor": jreg,
        "weights": weights,
        "kintree_table": kt,
        "f": np.concatenate(faces),
        "joint_names": np.array(JOINTS),
        "up_axis": "z",
        "keypoint_regressor": kreg,
    }


def write_toy_model(path: str | Path) -> Path:
    """Write the toy model as a model file (``.npz``) that ``--model PATH`` loads; returns it."""
    arrays = dict(_arrays())
    arrays["up_axis"] = np.array(arrays["up_axis"])
    np.savez(path, **arrays)
    return Path(path)


def toy_body_model() -> BodyModel:
    """The toy model as a :class:`closecap.body.BodyModel` (264 vertices)."""
    return build_model(dict(_arrays()), path="<toy body>", name="toy")


def load_model(name: str) -> BodyModel:
    """``"toy"`` for this model, else what :func:`closecap.body.load_body_model` loads
    (``"default"`` or a model file), with a one-line error naming the toy model as a fallback."""
    if name == "toy":
        return toy_body_model()
    try:
        return load_body_model(name)
    except CloseCapError as err:
        raise InputError(
            f"cannot load body model '{name}': {err}",
            fix="use --model toy for the tiny built-in model",
        ) from err
