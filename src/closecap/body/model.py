"""SMPL-layout body model: shape, pose, skinning, COCO23 keypoints and Jacobians.

Parameters follow SMPL/EasyMocap: ``poses (B, J*3)`` axis-angle of each joint
relative to its parent (radians; joint 0 is the root, kept zero by the fitter),
``betas (B, nb)`` shape coefficients, ``Rh (B, 3)`` global rotation
(axis-angle) and ``Th (B, 3)`` global translation in metres.

Rh/Th semantics (exactly EasyMocap's): with ``v`` the model-space output of
skinning (the root joint stays at its shape-dependent rest position
``J_root(betas)``, the root rotation ``poses[:, :3]`` turns about it),

    vertices = R(Rh) @ v + Th,   joints = R(Rh) @ j + Th,   keypoints = Kreg @ vertices,

so ``Rh`` turns the body about the *model origin* (not about the pelvis) and
``Th`` is where the model origin lands in the world. For SMPL files the model
origin is near the pelvis; for the default model it is on the floor between
the feet (see ``docs/body_models.md``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from closecap.body import jacobian as jac
from closecap.body import kernel, lbs
from closecap.body.rotation import rotvec_to_rotmat, rotvec_to_rotmat_jacobian
from closecap.body.smpl_io import read_model_file
from closecap.body.smpl_keypoints import (
    SMPL_JOINT_NAMES,
    is_smpl_topology,
    smpl_keypoint_regressor,
)
from closecap.errors import InputError
from closecap.keypoints import NUM_KEYPOINTS

log = logging.getLogger(__name__)

ASSETS = Path(__file__).resolve().parent / "assets"
DEFAULT_MODEL = ASSETS / "default_model.npz"
# batch size from which the kernel runs in its components-first layout instead of the
# batch-first one for a few bodies (closecap.body.kernel); the measured crossover is in
# docs/body_models.md ("Fast keypoints and Jacobians")
_COMPONENTS_FROM = 12
# the precisions a model computes in (BodyModel.dtype)
PRECISIONS = ("float64", "float32")


def _cast(x, dtype: np.dtype):
    """Float arrays (dense or sparse, also inside tuples) as ``dtype``; the rest as is."""
    if isinstance(x, np.ndarray) and x.dtype.kind == "f":
        return x.astype(dtype, copy=False)
    if sp.issparse(x) and x.dtype.kind == "f":
        return x.astype(dtype, copy=False)
    if isinstance(x, tuple):
        return tuple(_cast(v, dtype) for v in x)
    return x


def _cast_plan(plan, dtype: np.dtype):
    """A kernel plan (frozen dataclass) with its float arrays in ``dtype``."""
    if dtype == np.float64:
        return plan
    return dataclasses.replace(
        plan, **{f.name: _cast(getattr(plan, f.name), dtype) for f in dataclasses.fields(plan)}
    )


@dataclass(frozen=True)
class BodyOutput:
    """Posed body in the world frame, metres.

    vertices (B, V, 3) (None when only keypoints were asked for), joints (B, J, 3),
    keypoints (B, 23, 3) COCO23.
    """

    vertices: np.ndarray | None
    joints: np.ndarray
    keypoints: np.ndarray


@dataclass(frozen=True)
class BodyJacobian:
    """Keypoints/joints and their derivatives w.r.t. ``[poses, betas, Rh, Th]``.

    keypoints (B, 23, 3), d_keypoints (B, 23, 3, J*3 + nb + 6); joints (B, J, 3),
    d_joints (B, J, 3, J*3 + nb + 6) or None when not requested. Column order:
    ``poses`` (J*3), ``betas`` (nb), ``Rh`` (3), ``Th`` (3). For large batches the
    Jacobians are views of batch-last arrays (``np.ascontiguousarray`` them before handing
    them to code that needs contiguous memory); for a few bodies they are contiguous.
    """

    keypoints: np.ndarray
    d_keypoints: np.ndarray
    joints: np.ndarray
    d_joints: np.ndarray | None


# cached float64 tables that do not depend on BodyModel.dtype (astype shares them)
_FLOAT64_TABLES = (
    "_order",
    "_subtree",
    "_j0",
    "_js",
    "_bone_js",
    "_posedirs_flat",
    "_pose_blocks",
    "_folded",
    "_folded_joints",
)


@dataclass(frozen=True)
class _MeshArrays:
    """The mesh path's arrays in a model's precision (see ``BodyModel._mesh``)."""

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs_flat: np.ndarray | None
    weights: np.ndarray
    j0: np.ndarray
    js_flat: np.ndarray
    keypoint_regressor: sp.csr_matrix


class _Plans:
    """A model's kernel plans in one layout: the tree, and each point plan on first use."""

    def __init__(self, model: BodyModel, layout: str):
        self._model = model
        self.tree = _cast_plan(
            kernel.tree_plan(model._order, model._j0, model._js, layout), model.dtype
        )

    @cached_property
    def points(self) -> kernel.PointPlan:
        """The folded keypoint regressor."""
        return _cast_plan(kernel.point_plan(self._model._folded, self.tree), self._model.dtype)

    @cached_property
    def joints(self) -> kernel.PointPlan:
        """The posed joints as points."""
        return _cast_plan(
            kernel.point_plan(self._model._folded_joints, self.tree), self._model.dtype
        )


@dataclass(frozen=True, eq=False)
class BodyModel:
    """An SMPL-layout linear-blend-skinned body model.

    v_template (V, 3) metres; shapedirs (V, 3, nb); posedirs (V, 3, (J-1)*9) or None;
    J_regressor (J, V) dense; weights (V, J) rows sum to 1; parents (J,) with -1 at the
    root; faces (F, 3) int; keypoint_regressor (23, V) sparse over posed vertices. These
    arrays are float64; ``dtype`` is the precision of every output (float64, or float32
    for large batches at about half the time and memory: keypoints and Jacobians then
    differ from float64 by about 1e-6 m and 1e-6 m/rad). The pose-independent tables are
    built in float64 and rounded once. ``astype`` gives the same model in another precision.
    """

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray | None
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    keypoint_regressor: sp.csr_matrix
    joint_names: tuple[str, ...]
    name: str = "model"
    up_axis: str = "y"
    meta: dict = field(default_factory=dict)
    dtype: np.dtype = np.dtype(np.float64)

    def __post_init__(self):
        dt = np.dtype(self.dtype)
        if dt.name not in PRECISIONS:
            raise ValueError(f"body model precision must be one of {PRECISIONS}, got {dt}")
        object.__setattr__(self, "dtype", dt)

    def astype(self, dtype) -> BodyModel:
        """This model computing in ``dtype`` ("float64" or "float32"); self if unchanged."""
        if np.dtype(dtype) == self.dtype:
            return self
        other = dataclasses.replace(self, dtype=np.dtype(dtype))
        for name in _FLOAT64_TABLES:  # precision-independent, already built: shared
            if name in self.__dict__:
                other.__dict__[name] = self.__dict__[name]
        return other

    @property
    def num_joints(self) -> int:
        return self.weights.shape[1]

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[2]

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_params(self) -> int:
        """Columns of the Jacobians: J*3 + nb + 6."""
        return self.num_joints * 3 + self.num_betas + 6

    # ---- precomputed, pose-independent terms -------------------------------------------
    @cached_property
    def _order(self) -> lbs.TreeOrder:
        return lbs.tree_order(self.parents)

    @cached_property
    def _subtree(self) -> np.ndarray:
        return lbs.subtree_matrix(self.parents)

    @cached_property
    def _j0(self) -> np.ndarray:
        return self.J_regressor @ self.v_template  # (J, 3)

    @cached_property
    def _js(self) -> np.ndarray:
        return np.einsum("jv,vcn->jcn", self.J_regressor, self.shapedirs)  # (J, 3, nb)

    @cached_property
    def _bone_js(self) -> np.ndarray:
        """Shape derivative of each bone offset J_j - J_parent(j), roots: J_root; (J, 3, nb)."""
        p = self.parents
        out = self._js.copy()
        child = p >= 0
        out[child] -= self._js[p[child]]
        return out

    @cached_property
    def _posedirs_flat(self) -> np.ndarray | None:
        if self.posedirs is None:
            return None
        return self.posedirs.reshape(self.num_vertices * 3, -1)

    @cached_property
    def _pose_blocks(self) -> np.ndarray:
        """Index of each joint's 9-block in the pose feature (-1 for joint 0)."""
        return np.arange(self.num_joints) - 1

    @cached_property
    def _folded(self) -> jac.FoldedPoints:
        return jac.fold_points(
            self.keypoint_regressor,
            self.weights,
            self.v_template,
            self.shapedirs,
            self.posedirs,
            self._j0,
            self._js,
            self._subtree,
            self.parents,
            self._bone_js,
        )

    @cached_property
    def _folded_joints(self) -> jac.FoldedPoints:
        return jac.fold_joints(
            self.num_joints, self.num_betas, self._subtree, self.parents, self._bone_js, None
        )

    # ---- input handling ---------------------------------------------------------------
    def _inputs(self, poses, betas, Rh, Th):
        nj, nb = self.num_joints, self.num_betas
        arrs = []
        for name, val, width in (
            ("poses", poses, nj * 3),
            ("betas", betas, nb),
            ("Rh", Rh, 3),
            ("Th", Th, 3),
        ):
            a = np.asarray(val, dtype=self.dtype)
            if a.ndim == 1:
                a = a[None]
            if a.ndim != 2 or a.shape[1] != width:
                raise ValueError(
                    f"{name} must have shape (B, {width}) for this model "
                    f"({nj} joints, {nb} betas); got {np.shape(val)}"
                )
            arrs.append(a)
        b = max(a.shape[0] for a in arrs)
        for name, a in zip(("poses", "betas", "Rh", "Th"), arrs, strict=True):
            if a.shape[0] not in (1, b):
                raise ValueError(f"{name} has batch {a.shape[0]}, expected 1 or {b}")
        return [a if a.shape[0] == b else np.repeat(a, b, axis=0) for a in arrs]

    def _transforms(self, poses, betas, rh, th):
        """Local rotations (B, J, 3, 3), rest joints (B, J, 3), world rotations (B, J, 3, 3)
        and world joint positions (B, J, 3) with Rh and Th folded in (the mesh path)."""
        b, nj, mesh = poses.shape[0], self.num_joints, self._mesh
        # the joints' rotation vectors and Rh go through one vectorised call
        rot = rotvec_to_rotmat(np.concatenate([poses.reshape(b, nj, 3), rh[:, None]], axis=1))
        joints_rest = mesh.j0[None] + (betas @ mesh.js_flat.T).reshape(b, nj, 3)
        # Rh is the root's parent: world transforms come straight out of the chain.
        g_rot, g_t = lbs.global_transforms(rot[:, :nj], joints_rest, self._order, rot[:, nj], th)
        return rot[:, :nj], joints_rest, g_rot, g_t

    @cached_property
    def _mesh(self) -> _MeshArrays:
        """The arrays of the mesh path in the model's precision."""
        dt = self.dtype
        return _MeshArrays(
            v_template=_cast(self.v_template, dt),
            shapedirs=_cast(self.shapedirs, dt),
            posedirs_flat=_cast(self._posedirs_flat, dt),
            weights=_cast(self.weights, dt),
            j0=_cast(self._j0, dt),
            js_flat=_cast(self._js.reshape(self.num_joints * 3, self.num_betas), dt),
            keypoint_regressor=_cast(self.keypoint_regressor, dt),
        )

    # ---- public API -------------------------------------------------------------------
    def forward(self, poses, betas, Rh, Th, *, vertices: bool = True) -> BodyOutput:
        """Posed mesh, joints and COCO23 keypoints in the world frame (metres).

        poses (B, J*3), betas (B, nb), Rh (B, 3), Th (B, 3); a batch of 1 broadcasts.
        With ``vertices=False`` the mesh is skipped and keypoints come from the folded
        regressor (same values, much faster).
        """
        poses, betas, rh, th = self._inputs(poses, betas, Rh, Th)
        if not vertices:
            plans = self._plans(poses.shape[0])
            posed = kernel.transforms(plans.tree, poses, betas, rh, th, derivatives=False)
            kp = kernel.points(plans.points, posed, betas, self._pose_feature(posed, plans))
            return BodyOutput(vertices=None, joints=posed.joints(plans.tree), keypoints=kp)
        rot, joints_rest, wg_rot, wg_t = self._transforms(poses, betas, rh, th)
        mesh = self._mesh
        pfeat = lbs.pose_feature(rot) if self.posedirs is not None else None
        v = lbs.shape_blend(mesh.v_template, mesh.shapedirs, betas)
        if pfeat is not None:
            assert mesh.posedirs_flat is not None  # cast from posedirs, which is set
            v = v + (pfeat @ mesh.posedirs_flat.T).reshape(v.shape)
        verts = lbs.skin(mesh.weights, wg_rot, wg_t, joints_rest, v)
        kp = self._regress(verts)
        return BodyOutput(vertices=verts, joints=np.ascontiguousarray(wg_t), keypoints=kp)

    __call__ = forward

    def _regress(self, verts: np.ndarray) -> np.ndarray:
        b, v, _ = verts.shape
        flat = np.moveaxis(verts, 1, 0).reshape(v, b * 3)
        return np.moveaxis((self._mesh.keypoint_regressor @ flat).reshape(-1, b, 3), 1, 0)

    def keypoints(self, poses, betas, Rh, Th) -> np.ndarray:
        """COCO23 keypoints (B, 23, 3) without building the mesh."""
        return self.forward(poses, betas, Rh, Th, vertices=False).keypoints

    def jacobian(
        self, poses, betas, Rh, Th, *, joints: bool = False, columns: np.ndarray | None = None
    ) -> BodyJacobian:
        """Keypoints (and joints) with analytic derivatives; see :class:`BodyJacobian`.

        columns: the derivatives' columns to return (n,) (indices into [poses, betas, Rh,
        Th]), or None for all; a few bodies without pose correctives skip the others (the
        shape products too when no beta column is asked for).
        """
        poses, betas, rh, th = self._inputs(poses, betas, Rh, Th)
        nj = self.num_joints
        plans = self._plans(poses.shape[0])
        posed = kernel.transforms(plans.tree, poses, betas, rh, th)
        pfeat = self._pose_feature(posed, plans)
        if columns is not None and pfeat is None and plans.points.layout == "bodies":
            index = self._column_index(plans.points, columns)
            kp, d_kp = kernel.points_jacobian(plans.points, posed, betas, None, index)
            d_j = None
            if joints:
                index = self._column_index(plans.joints, columns)
                d_j = kernel.points_jacobian(plans.joints, posed, betas, None, index)[1]
            return BodyJacobian(
                keypoints=kp, d_keypoints=d_kp, joints=posed.joints(plans.tree), d_joints=d_j
            )
        kp, d_kp = kernel.points_jacobian(plans.points, posed, betas, pfeat)
        if pfeat is not None:
            _, drot = rotvec_to_rotmat_jacobian(poses.reshape(-1, nj, 3))
            d_kp[..., : nj * 3] += jac.corrective_jacobian(
                self._folded, posed.world_rot(plans.tree), drot, self._pose_blocks
            )
        d_j = kernel.points_jacobian(plans.joints, posed, betas)[1] if joints else None
        if columns is not None:
            d_kp = np.take(d_kp, columns, axis=-1)
            d_j = None if d_j is None else np.take(d_j, columns, axis=-1)
        return BodyJacobian(
            keypoints=kp, d_keypoints=d_kp, joints=posed.joints(plans.tree), d_joints=d_j
        )

    def _column_index(self, plan: kernel.PointPlan, columns: np.ndarray) -> kernel.ColumnIndex:
        """:func:`closecap.body.kernel.column_index` of a plan, kept per plan and columns."""
        cache = self.__dict__.setdefault("_column_indices", {})
        key = (id(plan), np.asarray(columns, np.int64).tobytes())
        hit = cache.get(key)
        if hit is None or hit[0] is not plan:
            hit = cache[key] = (plan, kernel.column_index(plan, columns))
        return hit[1]

    def _pose_feature(self, posed: kernel.Posed, plans: _Plans) -> np.ndarray | None:
        if self.posedirs is None:
            return None
        return lbs.pose_feature(posed.local_rot(plans.tree))

    def _plans(self, batch: int) -> _Plans:
        """The kernel's plans in the layout for a batch size (built on first use)."""
        layout = "components" if batch >= _COMPONENTS_FROM else "bodies"
        plans = self.__dict__.get(f"_plans_{layout}")
        if plans is None:
            plans = self.__dict__[f"_plans_{layout}"] = _Plans(self, layout)
        return plans

    def keypoints_jacobian(
        self, poses, betas, Rh, Th, columns: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """keypoints (B, 23, 3) and d keypoints / d[poses, betas, Rh, Th] (B, 23, 3, J*3+nb+6),
        or those of its ``columns`` (n,) alone (B, 23, 3, n) (see :meth:`jacobian`)."""
        out = self.jacobian(poses, betas, Rh, Th, columns=columns)
        return out.keypoints, out.d_keypoints

    def joints_jacobian(self, poses, betas, Rh, Th) -> tuple[np.ndarray, np.ndarray]:
        """posed joints (B, J, 3) and their Jacobian (B, J, 3, J*3+nb+6), without keypoints."""
        poses, betas, rh, th = self._inputs(poses, betas, Rh, Th)
        plans = self._plans(poses.shape[0])
        posed = kernel.transforms(plans.tree, poses, betas, rh, th)
        return posed.joints(plans.tree), kernel.points_jacobian(plans.joints, posed, betas)[1]

    def zero_params(self, batch: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All-zero poses, betas, Rh, Th for a batch."""
        return (
            np.zeros((batch, self.num_joints * 3)),
            np.zeros((batch, self.num_betas)),
            np.zeros((batch, 3)),
            np.zeros((batch, 3)),
        )

    def rest_mesh(self, betas=None) -> np.ndarray:
        """Shaped rest vertices (V, 3) (zero pose, no global transform)."""
        b = np.zeros((1, self.num_betas)) if betas is None else np.asarray(betas, float)[None]
        return lbs.shape_blend(self.v_template, self.shapedirs, b)[0]


def _parents_from_kintree(kintree: np.ndarray, path) -> np.ndarray:
    kt = np.asarray(kintree).astype(np.int64)
    if kt.ndim != 2 or kt.shape[0] != 2:
        raise InputError(
            f"kintree_table must be (2, J), got {kt.shape}",
            path=path,
            fix="row 0 holds the parent index of each joint",
        )
    parents = kt[0].copy()
    parents[(parents < 0) | (parents >= kt.shape[1])] = -1
    ids = kt[1]
    if not np.array_equal(ids, np.arange(kt.shape[1])):
        # Row 1 names the joints; map parent ids to column positions.
        pos = {int(v): i for i, v in enumerate(ids)}
        parents = np.array([pos.get(int(p), -1) if p >= 0 else -1 for p in kt[0]])
    if (parents < 0).sum() != 1:
        raise InputError(
            "kinematic tree must have exactly one root",
            path=path,
            fix="set the root's parent to -1 in kintree_table row 0",
        )
    return parents


def _dense(x) -> np.ndarray:
    return np.asarray(x.toarray() if sp.issparse(x) else x, dtype=np.float64)


def build_model(
    data: dict,
    path="<arrays>",
    num_betas: int | None = None,
    keypoint_regressor=None,
    name: str | None = None,
) -> BodyModel:
    """Validate a dict of SMPL-layout arrays (see :mod:`closecap.body.smpl_io`) into a model."""
    bad = lambda msg: InputError(msg, path=path, fix="check the model's SMPL-layout arrays")  # noqa: E731
    v_template = _dense(data["v_template"])
    if v_template.ndim != 2 or v_template.shape[1] != 3:
        raise bad(f"v_template must be (V, 3), got {v_template.shape}")
    nv = v_template.shape[0]
    shapedirs = _dense(data["shapedirs"])
    if shapedirs.ndim == 2:
        shapedirs = shapedirs[..., None]
    if shapedirs.shape[:2] != (nv, 3):
        raise bad(f"shapedirs must be (V, 3, nb) with V={nv}, got {shapedirs.shape}")
    if num_betas is not None:
        if num_betas > shapedirs.shape[2]:
            raise InputError(
                f"model has {shapedirs.shape[2]} betas, {num_betas} asked",
                path=path,
                fix=f"use at most {shapedirs.shape[2]} betas",
            )
        shapedirs = shapedirs[:, :, :num_betas]
    parents = _parents_from_kintree(data["kintree_table"], path)
    nj = len(parents)
    jreg = _dense(data["J_regressor"])
    if jreg.shape != (nj, nv):
        raise bad(f"J_regressor must be (J, V) = ({nj}, {nv}), got {jreg.shape}")
    weights = _dense(data["weights"])
    if weights.shape != (nv, nj):
        raise bad(f"weights must be (V, J) = ({nv}, {nj}), got {weights.shape}")
    sums = weights.sum(1, keepdims=True)
    if (sums <= 0).any():
        raise bad("some vertices have no skinning weight")
    weights = weights / sums
    posedirs = None
    if "posedirs" in data and data["posedirs"] is not None:
        posedirs = _dense(data["posedirs"])
        if posedirs.size == 0 or not np.any(posedirs):
            posedirs = None
        elif posedirs.shape != (nv, 3, (nj - 1) * 9):
            raise bad(f"posedirs must be (V, 3, {(nj - 1) * 9}), got {posedirs.shape}")
    faces = np.asarray(_dense(data["f"]), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= nv:
        raise bad("f must be (F, 3) vertex indices")
    for key, arr in (("v_template", v_template), ("shapedirs", shapedirs), ("weights", weights)):
        if not np.all(np.isfinite(arr)):
            raise bad(f"{key} holds NaN or infinite values")
    if keypoint_regressor is None:
        keypoint_regressor = data.get("keypoint_regressor")
    if keypoint_regressor is None:
        if not is_smpl_topology(nv, nj):
            raise InputError(
                "model has no COCO23 keypoint regressor and is not SMPL topology",
                path=path,
                fix="add a 'keypoint_regressor' (23, V) array to the .npz",
            )
        keypoint_regressor = smpl_keypoint_regressor(jreg)
    kreg = sp.csr_matrix(keypoint_regressor, dtype=np.float64)
    if kreg.shape != (NUM_KEYPOINTS, nv):
        raise bad(f"keypoint_regressor must be (23, {nv}), got {kreg.shape}")
    kreg.eliminate_zeros()
    names = data.get("joint_names")
    if names is not None and len(names) == nj:
        joint_names = tuple(str(n) for n in names)
    elif nj == len(SMPL_JOINT_NAMES):
        joint_names = SMPL_JOINT_NAMES
    elif is_smpl_topology(nv, nj):  # SMPL-H: the body joints, then the fingers
        joint_names = SMPL_JOINT_NAMES[:22] + tuple(f"hand_{j}" for j in range(22, nj))
    else:
        joint_names = tuple(f"joint_{j}" for j in range(nj))
    up = str(data.get("up_axis", "y"))
    meta = {}
    if "meta_json" in data:
        try:
            meta = json.loads(str(data["meta_json"]))
        except json.JSONDecodeError:
            log.warning("%s: ignoring unreadable meta_json", path)
    return BodyModel(
        v_template=v_template,
        shapedirs=shapedirs,
        posedirs=posedirs,
        J_regressor=jreg,
        weights=weights,
        parents=parents,
        faces=faces,
        keypoint_regressor=kreg,
        joint_names=joint_names,
        name=name or Path(str(path)).stem,
        up_axis=up,
        meta=meta,
    )


def load_body_model(
    path: str | Path = "default", num_betas: int | None = None, dtype="float64"
) -> BodyModel:
    """Load ``"default"`` (the embedded anny-derived model) or an SMPL ``.pkl`` / ``.npz``.

    num_betas: keep only the first ``num_betas`` shape coefficients (e.g. 10 of SMPL's 300).
    dtype: the precision of the model's outputs (see :class:`BodyModel`).
    """
    if str(path) == "default":
        if not DEFAULT_MODEL.is_file():
            raise InputError(
                "the embedded default body model is missing",
                path=DEFAULT_MODEL,
                fix="reinstall closecap or pass --model with an SMPL file",
            )
        model = build_model(
            read_model_file(DEFAULT_MODEL), DEFAULT_MODEL, num_betas, name="default"
        )
    else:
        model = build_model(read_model_file(path), path, num_betas)
    return model.astype(dtype)
