"""A body model's joint tree and shape-linear rest joints, and its posed joints with
their analytic Jacobian.

Retargeting fits a model's *joints* to mocap joints, and the posed joints of a
linear-blend-skinned model (SMPL layout) depend only on the kinematic tree and
the shaped rest joints, which are linear in the shape coefficients::

    J_rest(betas) = J0 + Jdirs @ betas                        (J, 3)
    p_j = R(Rh) (q_j - c) + c + Th                            (world, metres)

with ``q`` the joints posed in the model frame and ``c`` the rotation centre of the
model's ``Rh`` (the origin for the EasyMocap convention, or the rest root joint;
:func:`rig_from_model` asks the model which). Only the public ``forward`` of the body
model is read, so any model that follows docs/ARCHITECTURE.md works. The posing and
its Jacobian are :class:`closecap.body.BodyModel`'s, on a model whose vertices are the
rest joints themselves (:func:`joints_forward`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from closecap.body import BodyModel
from closecap.mocap.so3 import rotvec_to_rotmat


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
    pose = np.asarray(pose, dtype=float)
    B = pose.shape[0]
    # Rh turns the joint model about its origin: put c there, and c + Th is its Th
    c = rest[0] if rig.rotate_about_root else np.zeros(3)
    model = _joint_model(rig, np.asarray(rest, dtype=float) - c)
    poses = pose.reshape(B, 3 * n).copy()
    poses[:, :3] = 0.0
    args = (poses, np.zeros((1, 1)), Rh, np.asarray(Th, dtype=float) + c)
    if not with_jacobian:
        return model.forward(*args).joints, None
    p, d = model.joints_jacobian(*args)
    rows = np.arange(n) if rows is None else np.asarray(rows)
    d = d[:, rows]  # columns [poses (3J), betas (1), Rh, Th]: drop the root and the beta
    return p, np.concatenate([d[..., 3 : 3 * n], d[..., -6:]], axis=-1)


_JOINT_MODELS: dict = {}  # the few latest joint models (one per clip shape)


def _joint_model(rig: JointRig, rest: np.ndarray) -> BodyModel:
    """A BodyModel whose vertices are the rest joints ``rest (J, 3)`` (one vertex per
    joint, weight 1, no shape): its posed joints and their Jacobian are the rig's."""
    key = (rig.parents.tobytes(), rest.tobytes())
    model = _JOINT_MODELS.get(key)
    if model is None:
        n = rig.num_joints
        eye = np.eye(n)
        model = BodyModel(
            v_template=rest.copy(),
            shapedirs=np.zeros((n, 3, 1)),
            posedirs=None,
            J_regressor=eye,
            weights=eye,
            parents=np.asarray(rig.parents, dtype=np.int64),
            faces=np.zeros((0, 3), dtype=np.int64),
            keypoint_regressor=sp.csr_matrix((23, n)),
            joint_names=rig.joint_names,
            name="joints",
        )
        while len(_JOINT_MODELS) >= 8:
            _JOINT_MODELS.pop(next(iter(_JOINT_MODELS)))
        _JOINT_MODELS[key] = model
    return model
