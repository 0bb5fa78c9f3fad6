"""Initial global rotation and translation from the tracker's 3D skeleton.

The model's keypoints at the current shape, zero body pose and ``Rh = Th = 0``
are aligned to the triangulated keypoints by a rigid Procrustes (Kabsch) fit
on the torso (shoulders and hips; other confident points are added when fewer
than three torso points are known). The translation is then read off the
model evaluated at the found rotation, so the result does not depend on the
point about which the model applies ``Rh``.
"""

from __future__ import annotations

import numpy as np

from closecap.body import BodyModel
from closecap.body.rotation import kabsch, rotmat_to_rotvec
from closecap.keypoints import COCO23_NAMES

__all__ = ["TORSO", "init_global", "kabsch", "rotmat_to_rotvec"]

TORSO = tuple(
    COCO23_NAMES.index(n) for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")
)


def _model_keypoints(model: BodyModel, pose_body, betas, Rh, Th) -> np.ndarray:
    poses = np.concatenate([np.zeros(3), pose_body])[None]
    kps, _ = model.keypoints_jacobian(poses, betas[None], Rh[None], Th[None])
    return np.asarray(kps[0])


def init_global(
    model: BodyModel,
    betas: np.ndarray,
    keypoints3d: np.ndarray,
    pose_body: np.ndarray | None = None,
    min_conf: float = 0.05,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Rh (3,), Th (3,) placing the model on a triangulated skeleton, or None.

    keypoints3d: (23, 4) x, y, z metres + confidence (0 = missing). None when fewer than
    three confident keypoints are available.
    """
    D = (int(model.num_joints) - 1) * 3
    pose_body = np.zeros(D) if pose_body is None else np.asarray(pose_body, float)
    kp = np.asarray(keypoints3d, float)
    ok = (kp[:, 3] > min_conf) & np.all(np.isfinite(kp[:, :3]), axis=1)
    idx = [i for i in TORSO if ok[i]]
    if len(idx) < 3:
        idx = sorted(set(idx) | set(np.nonzero(ok)[0].tolist()))
    if len(idx) == 0:
        return None
    rest = _model_keypoints(model, pose_body, betas, np.zeros(3), np.zeros(3))
    if len(idx) >= 3:
        R, _ = kabsch(rest[idx], kp[idx, :3], kp[idx, 3])
        Rh = rotmat_to_rotvec(R)
    else:
        Rh = np.zeros(3)
    posed = _model_keypoints(model, pose_body, betas, Rh, np.zeros(3))
    w = kp[idx, 3] / kp[idx, 3].sum()
    Th = w @ (kp[idx, :3] - posed[idx])
    return Rh, Th
