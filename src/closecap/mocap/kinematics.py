"""Joint-only forward kinematics of a body model, with its analytic Jacobian.

Retargeting fits a model's *joints* to mocap joints, and the posed joints of a
linear-blend-skinned model (SMPL layout) depend only on the kinematic tree and
the shaped rest joints, which are linear in the shape coefficients::

    J_rest(betas) = J0 + Jdirs @ betas                        (J, 3)
    A_root = I, q_root = J_root;  A_j = A_p R(theta_j),  q_j = q_p + A_p (J_j - J_p)
    p_j = R(Rh) (q_j - c) + c + Th                            (world, metres)

with ``c`` the rotation centre of the model's ``Rh`` (the origin for the
EasyMocap convention, or the rest root joint; :func:`rig_from_model` asks the
model which). Only the public ``forward`` of the body model is used, so any
model that follows docs/ARCHITECTURE.md works.

Jacobian (``theta_j`` axis-angle of joint j, right-perturbation ``Jr``)::

    d p_k / d theta_j = -[p_k - p_j]x R(Rh) A_j Jr(theta_j)   for k a strict descendant of j
    d p / d Rh        = -[R(Rh) (q - c)]x Jl(Rh)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from closecap.mocap.so3 import rotvec_to_rotmat, skew, so3_left_jacobian, so3_right_jacobian


@dataclass(frozen=True)
class JointRig:
    """Kinematic tree and shape-linear rest joints of a body model.

    parents: (J,) with -1 at the root (joint 0); joint_names: (J,);
    J0: (J, 3) rest joints at betas = 0; Jdirs: (J, 3, nb) their shape basis;
    rotate_about_root: True when ``Rh`` turns about the rest root joint, False about
    the origin.
    """

    parents: np.ndarray
    joint_names: tuple[str, ...]
    J0: np.ndarray
    Jdirs: np.ndarray
    rotate_about_root: bool

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_betas(self) -> int:
        return self.Jdirs.shape[2]

    def rest_joints(self, betas: np.ndarray) -> np.ndarray:
        """(J, 3) rest joints for betas (nb,)."""
        return self.J0 + self.Jdirs @ np.asarray(betas, dtype=float)

    def strict_ancestors(self) -> np.ndarray:
        """(J, J) mask ``M[k, j]`` = 1 when j is a strict ancestor of k."""
        n = self.num_joints
        m = np.zeros((n, n))
        for k in range(n):
            j = self.parents[k]
            while j >= 0:
                m[k, j] = 1.0
                j = self.parents[j]
        return m


def rig_from_model(model) -> JointRig:
    """Read a body model's tree and shape-linear rest joints from its ``forward``.

    model: a body model with ``num_joints``, ``num_betas``, ``parents``, ``joint_names``
    and ``forward(poses, betas, Rh, Th) -> .joints (B, J, 3)``.
    """
    J, nb = int(model.num_joints), int(model.num_betas)
    betas = np.vstack([np.zeros(nb), np.eye(nb)])
    B = nb + 1
    out = model.forward(np.zeros((B, J * 3)), betas, np.zeros((B, 3)), np.zeros((B, 3)))
    joints = np.asarray(out.joints, dtype=float)
    J0 = joints[0]
    Jdirs = np.transpose(joints[1:] - J0, (1, 2, 0))
    # Which point does Rh turn about? Compare with both candidates.
    rv = np.array([[0.3, -0.5, 0.2]])
    turned = np.asarray(
        model.forward(np.zeros((1, J * 3)), np.zeros((1, nb)), rv, np.zeros((1, 3))).joints[0]
    )
    R = rotvec_to_rotmat(rv[0])
    about_origin = J0 @ R.T
    about_root = (J0 - J0[0]) @ R.T + J0[0]
    e_origin = np.abs(turned - about_origin).max()
    e_root = np.abs(turned - about_root).max()
    if min(e_origin, e_root) > 1e-6:
        raise ValueError("body model's Rh is neither a rotation about the origin nor the root")
    names = tuple(getattr(model, "joint_names", [f"joint{j}" for j in range(J)]))
    return JointRig(np.asarray(model.parents, int), names, J0, Jdirs, bool(e_root < e_origin))


def joints_forward(
    rig: JointRig,
    rest: np.ndarray,
    pose: np.ndarray,
    Rh: np.ndarray,
    Th: np.ndarray,
    rows: np.ndarray | None = None,
    with_jacobian: bool = True,
):
    """Posed joints of a batch of people sharing one shape, and their Jacobian.

    rest: (J, 3) rest joints; pose: (B, J, 3) axis-angle (joint 0, the root, is
    ignored and treated as zero: the global rotation is Rh); Rh, Th: (B, 3).
    rows: joint indices (R,) whose Jacobian is wanted (default all).
    Returns p (B, J, 3) world metres and, if asked, jac (B, R, 3, 3*(J-1) + 6) with
    respect to ``[pose[:, 1:].reshape(B, -1), Rh, Th]``.
    """
    n = rig.num_joints
    parents = rig.parents
    pose = np.asarray(pose, dtype=float)
    B = pose.shape[0]
    Rloc = rotvec_to_rotmat(pose[:, 1:])
    A = np.empty((B, n, 3, 3))
    q = np.empty((B, n, 3))
    A[:, 0] = np.eye(3)
    q[:, 0] = rest[0]
    bone = rest - rest[np.maximum(parents, 0)]
    for lvl in _levels(rig)[1:]:
        p = parents[lvl]
        A[:, lvl] = A[:, p] @ Rloc[:, lvl - 1]
        q[:, lvl] = q[:, p] + (A[:, p] @ bone[lvl][..., None])[..., 0]
    c = rest[0] if rig.rotate_about_root else np.zeros(3)
    Rg = rotvec_to_rotmat(Rh)
    rel = (q - c) @ np.swapaxes(Rg, 1, 2)
    pos = rel + c + np.asarray(Th, dtype=float)[:, None]
    if not with_jacobian:
        return pos, None
    rows = np.arange(n) if rows is None else np.asarray(rows)
    R = len(rows)
    jac = np.zeros((B, R, 3, 3 * (n - 1) + 6))
    M = Rg[:, None] @ A[:, 1:] @ so3_right_jacobian(pose[:, 1:])  # (B, J-1, 3, 3), world
    d = rel[:, rows, None, :] - rel[:, None, 1:, :]  # (B, R, J-1, 3)
    blocks = -skew(d) @ M[:, None]  # (B, R, J-1, 3, 3)
    blocks *= _ancestor_mask(rig)[rows][:, 1:, None, None]
    jac[..., : 3 * (n - 1)] = np.transpose(blocks, (0, 1, 3, 2, 4)).reshape(B, R, 3, -1)
    jac[..., -6:-3] = -skew(rel[:, rows]) @ so3_left_jacobian(Rh)[:, None]
    jac[..., -3:] = np.eye(3)
    return pos, jac


def _levels(rig: JointRig) -> list[np.ndarray]:
    key = ("levels", rig.parents.tobytes())
    lv = _MASKS.get(key)
    if lv is None:
        depth = np.zeros(rig.num_joints, int)
        for j in range(1, rig.num_joints):
            if rig.parents[j] >= j:
                raise ValueError("joints must be ordered parents first")
            depth[j] = depth[rig.parents[j]] + 1
        lv = _MASKS[key] = [np.flatnonzero(depth == k) for k in range(depth.max() + 1)]
    return lv


_MASKS: dict = {}


def _ancestor_mask(rig: JointRig) -> np.ndarray:
    key = rig.parents.tobytes()
    m = _MASKS.get(key)
    if m is None:
        m = _MASKS[key] = rig.strict_ancestors()
    return m
