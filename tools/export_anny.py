"""Export closecap's default body model from anny (Apache-2.0 code, CC0 MakeHuman assets).

Writes ``src/closecap/body/assets/default_model.npz`` (SMPL layout, see
``closecap.body.smpl_io``) and ``default_model.json`` (provenance and measured errors).

Needs the ``export`` extra (``anny``, ``torch``) in its own environment, e.g.::

    python -m venv /work/venvs/anny && /work/venvs/anny/bin/pip install torch==2.13.0
    /work/venvs/anny/bin/pip install --no-deps anny==0.6.2
    /work/venvs/anny/bin/pip install roma trimesh safetensors pyyaml pillow requests scipy
    ANNY_CACHE_DIR=/work/venvs/anny-cache PYTHONPATH=src \\
        /work/venvs/anny/bin/python tools/export_anny.py --samples 3000

What it does:

1. Skeleton: anny's 104-bone default rig is merged onto SMPL's 24-joint tree (names and
   order of SMPL). Every anny bone is assigned to one joint (table ``JOINT_BONES``):
   twist and helper bones go to their nearest kept ancestor, all toe bones to the new
   ``*_foot`` joint (head: mean of the toe roots), all finger bones to the new ``*_hand``
   joint (head: mean of the four finger knuckles); skinning weights of merged bones add up.
2. Shape: ``--samples`` phenotypes from anny's WHO-calibrated ``SimpleShapeDistribution``
   with the morphological age drawn 75 % uniformly in [18, 65] years and 25 % uniformly in
   [1, 90] (adults weighted, all ages covered); each rest mesh is moved so its lowest
   vertex is at z = 0 (feet on the floor); PCA over the meshes; ``v_template`` is the mean,
   ``shapedirs`` the first 10 components scaled by their standard deviation, so that
   ``betas ~ N(0, I)`` reproduces the sample distribution (as in SMPL).
3. Joints: ``J_regressor`` rows are fitted (regularised least squares, local support of
   vertices near the joint) so that ``J_regressor @ vertices`` gives the rest joint heads
   over all samples, hence joints follow shape.
4. Keypoints: anny's ``KeypointsRegressor.coco`` (23 points) reordered to COCO23.
5. Checks: mean / max vertex error of the exported model against anny's own forward pass
   over held-out shapes and random poses of the kept joints, recorded in the JSON.

Axes of the exported model: Z up, the body faces -Y, +X is the subject's left; metres.
Rest pose: anny's (MakeHuman) A-pose.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

log = logging.getLogger("export_anny")
REPO = Path(__file__).resolve().parents[1]
OUT_DIR = REPO / "src" / "closecap" / "body" / "assets"

SMPL_JOINTS = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

# joint -> the anny bone whose head is the joint (None: a new joint, head from HEAD_MEANS)
JOINT_HEAD_BONE = {
    "pelvis": "root",
    "spine1": "spine04",
    "spine2": "spine02",
    "spine3": "spine01",
    "neck": "neck01",
    "head": "head",
    **{
        f"{s}_{k}": f"{b}.{c}"
        for s, c in (("left", "L"), ("right", "R"))
        for k, b in (
            ("hip", "upperleg01"),
            ("knee", "lowerleg01"),
            ("ankle", "foot"),
            ("collar", "clavicle"),
            ("shoulder", "upperarm01"),
            ("elbow", "lowerarm01"),
            ("wrist", "wrist"),
        )
    },
}
HEAD_MEANS = {
    f"{s}_foot": [f"toe{i}-1.{c}" for i in range(1, 6)] for s, c in (("left", "L"), ("right", "R"))
} | {
    f"{s}_hand": [f"finger{i}-1.{c}" for i in range(2, 6)]
    for s, c in (("left", "L"), ("right", "R"))
}


def bone_to_joint(labels: list[str], parents: list[int]) -> np.ndarray:
    """Joint index of every anny bone (toes -> *_foot, fingers -> *_hand, else kept ancestor)."""
    head_of = {b: SMPL_JOINTS.index(j) for j, b in JOINT_HEAD_BONE.items()}
    out = np.full(len(labels), -1)
    for i, lab in enumerate(labels):
        side = "left" if lab.endswith(".L") else "right"
        if lab.startswith("toe"):
            out[i] = SMPL_JOINTS.index(f"{side}_foot")
            continue
        if lab.startswith("finger"):
            out[i] = SMPL_JOINTS.index(f"{side}_hand")
            continue
        k = i
        while k >= 0 and labels[k] not in head_of:
            k = parents[k]
        out[i] = head_of[labels[k]] if k >= 0 else 0
    return out


class _Fixed:
    """A 'distribution' that returns given samples (to drive anny's shape sampler)."""

    def __init__(self, values):
        self.values = values

    def sample(self, shape):
        return self.values[: shape[0]]


def sample_phenotypes(model, n: int, seed: int):
    import torch
    from anny.shape_distribution import SimpleShapeDistribution

    rng = np.random.default_rng(seed)
    adult = rng.random(n) < 0.75
    ages = np.where(adult, rng.uniform(18, 65, n), rng.uniform(1, 90, n))
    torch.manual_seed(seed)
    dist = SimpleShapeDistribution(
        model, morphological_age_distribution=_Fixed(torch.as_tensor(ages, dtype=model.dtype))
    )
    _, kw = dist.sample(n)
    return ages, {k: v.clamp(0, 1) for k, v in kw.items()}


def rest_meshes(model, phen: dict, chunk: int = 100):
    """Rest vertices (N, V, 3) and rest bone heads (N, nbones, 3) for phenotypes."""
    import torch

    n = len(next(iter(phen.values())))
    verts, heads, poses = [], [], []
    with torch.no_grad():
        for s in range(0, n, chunk):
            kw = {k: v[s : s + chunk] for k, v in phen.items()}
            coeffs = model._get_phenotype_blendshape_coefficients(
                model._parse_parameter_kwargs(kw, model.phenotype_labels, 0.5, "phen"),
                model._parse_parameter_kwargs(None, model.local_change_labels, 0.0, "lc"),
                model._parse_parameter_kwargs(None, model.facial_action_labels, 0.0, "fa"),
            )
            rest = model.get_rest_model(coeffs)
            verts.append(rest["rest_vertices"].numpy())
            heads.append(rest["rest_bone_heads"].numpy())
            poses.append(rest["rest_bone_poses"].numpy())
    return np.concatenate(verts), np.concatenate(heads), np.concatenate(poses)


def joint_heads(heads: np.ndarray, labels: list[str]) -> np.ndarray:
    """(N, 24, 3) joint positions from anny bone heads (N, nbones, 3)."""
    out = np.zeros(heads.shape[:1] + (len(SMPL_JOINTS), 3))
    for j, name in enumerate(SMPL_JOINTS):
        if name in JOINT_HEAD_BONE:
            out[:, j] = heads[:, labels.index(JOINT_HEAD_BONE[name])]
        else:
            out[:, j] = heads[:, [labels.index(b) for b in HEAD_MEANS[name]]].mean(1)
    return out


def fit_joint_regressor(basis_v, basis_j, weights, support=1000, ridge=1e-8):
    """(J, V) regressor with ``J_regressor @ vertices == joints`` over anny's whole shape space.

    basis_v (1 + nbs, V, 3): anny's template vertices then its blendshapes; basis_j
    (1 + nbs, J, 3): the joints' template heads then their blendshapes (anny's bone heads
    are linear in the same coefficients). Each row uses the ``support`` vertices nearest to
    the joint among those skinned by it or its parent, sums to 1 (so the per-sample floor
    shift carries over) and has a tiny ridge pull toward equal weights.
    Returns the regressor and each row's max residual over the basis (metres).
    """
    nv = basis_v.shape[1]
    nj = basis_j.shape[1]
    reg = np.zeros((nj, nv))
    resid = np.zeros(nj)
    for j in range(nj):
        p = SMPL_PARENTS[j]
        near = weights[:, j] > 0.05
        if p >= 0:
            near |= weights[:, p] > 0.05
        cand = np.flatnonzero(near)
        d = np.linalg.norm(basis_v[0, cand] - basis_j[0, j], axis=1)
        idx = cand[np.argsort(d)[:support]]
        a = basis_v[:, idx, :].transpose(0, 2, 1).reshape(-1, len(idx))
        b = basis_j[:, j, :].reshape(-1)
        s = len(idx)
        big = 1e3
        lhs = np.vstack([a, big * np.ones((1, s)), np.sqrt(ridge) * np.eye(s)])
        rhs = np.concatenate([b, [big], np.sqrt(ridge) * np.full(s, 1.0 / s)])
        w = np.linalg.solve(lhs.T @ lhs, lhs.T @ rhs)  # normal equations: fast, ridge-damped
        reg[j, idx] = w
        resid[j] = np.abs(a @ w - b).max()
    return reg, resid


def anny_posed_vertices(
    model, phen_one: dict, rot_world: np.ndarray, b2j: np.ndarray, labels: list[str], z_shift: float
):
    """anny's own forward pass for one shape with the given joint rotations.

    rot_world (24, 3, 3): local joint rotations (SMPL convention); each anny bone moves
    with its joint's transform, built here on anny's own rest bone heads of this shape.
    """
    import torch

    _, heads, rest_poses = rest_meshes(model, phen_one)
    jh = joint_heads(heads, labels)[0]
    g = [None] * len(SMPL_JOINTS)
    for j, p in enumerate(SMPL_PARENTS):
        local = np.eye(4)
        local[:3, :3] = rot_world[j]
        local[:3, 3] = jh[j] - (jh[p] if p >= 0 else 0)
        g[j] = local if p < 0 else g[p] @ local
    a = []
    for j in range(len(SMPL_JOINTS)):
        un = np.eye(4)
        un[:3, 3] = -jh[j]
        a.append(g[j] @ un)
    a = np.stack(a)
    world_poses = a[b2j] @ rest_poses[0]  # (nbones, 4, 4) W_c = T_c P_c
    kw = {k: v for k, v in phen_one.items()}
    with torch.no_grad():
        out = model(
            pose_parameters=torch.as_tensor(world_poses[None]),
            phenotype_kwargs=kw,
            pose_parameterization="world",
        )
    v = out["vertices"][0].numpy().copy()
    v[:, 2] += z_shift
    return v


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=3000, help="phenotype samples for the PCA")
    ap.add_argument("--test-samples", type=int, default=200, help="held-out shapes for checks")
    ap.add_argument("--poses", type=int, default=20, help="random poses for the posed check")
    ap.add_argument("--betas", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--prune", type=float, default=1e-4, help="drop keypoint-regressor weights below this"
    )
    ap.add_argument("--out", type=Path, default=OUT_DIR / "default_model.npz")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    from closecap.errors import MissingExtraError

    try:
        import anny
        import torch
    except ImportError as err:
        raise MissingExtraError(err.name or "anny", "export") from err

    from closecap.body import build_model
    from closecap.body.rotation import rotvec_to_rotmat
    from closecap.keypoints import COCO23_NAMES

    t0 = time.time()
    model = anny.Anny()
    labels, parents = list(model.bone_labels), list(model.bone_parents)
    b2j = bone_to_joint(labels, parents)
    log.info("anny loaded (%d bones, %d vertices)", len(labels), len(model.template_vertices))

    nv = len(model.template_vertices)
    bw = model.vertex_bone_weights.numpy()
    bi = model.vertex_bone_indices.numpy()
    weights = np.zeros((nv, len(SMPL_JOINTS)))
    np.add.at(weights, (np.repeat(np.arange(nv), bi.shape[1]), b2j[bi.ravel()]), bw.ravel())
    weights /= weights.sum(1, keepdims=True)

    ages, phen = sample_phenotypes(model, args.samples + args.test_samples, args.seed)
    verts, heads, _ = rest_meshes(model, phen)
    shift = -verts[..., 2].min(1)  # per-sample: lowest vertex to z = 0
    verts[..., 2] += shift[:, None]
    joints = joint_heads(heads, labels)
    joints[..., 2] += shift[:, None]
    tr_v, te_v = verts[: args.samples], verts[args.samples :]
    tr_j, te_j = joints[: args.samples], joints[args.samples :]
    log.info("sampled %d rest meshes (%.0f s)", len(verts), time.time() - t0)

    mean = tr_v.mean(0)
    x = (tr_v - mean).reshape(len(tr_v), -1)
    # PCA through the (N, N) Gram matrix: N << 3V, much cheaper than an SVD of x.
    evals, evecs = np.linalg.eigh(x @ x.T)
    order = np.argsort(evals)[::-1]
    evals, evecs = np.maximum(evals[order], 0), evecs[:, order]
    var = evals / (len(tr_v) - 1)
    vt = (evecs[:, : args.betas].T @ x) / np.sqrt(evals[: args.betas])[:, None]
    nb = args.betas
    kept = float(var[:nb].sum() / var.sum())
    shapedirs = (vt[:nb].T * np.sqrt(var[:nb])).reshape(nv, 3, nb)
    log.info("PCA: %d coefficients keep %.5f%% of the shape variance", nb, 100 * kept)

    basis_v = np.concatenate([model.template_vertices.numpy()[None], model.blendshapes.numpy()])
    basis_j = joint_heads(
        np.concatenate(
            [model.template_bone_heads.numpy()[None], model.bone_heads_blendshapes.numpy()]
        ),
        labels,
    )
    jreg, jres = fit_joint_regressor(basis_v, basis_j, weights)
    train_jerr = np.abs(np.einsum("jv,nvc->njc", jreg, tr_v[::10]) - tr_j[::10]).max()
    log.info(
        "joint regressor: max residual %.2e m over the basis, %.2e m on samples",
        jres.max(),
        train_jerr,
    )

    kr = anny.KeypointsRegressor.coco(model)
    kw = kr.regression_weights.numpy()
    kreg_full = np.stack([kw[kr.labels.index(n)] for n in COCO23_NAMES])
    # anny's regressor spreads tiny weights over thousands of vertices; weights below
    # --prune are dropped and rows renormalised (fewer joints per keypoint, faster
    # Jacobians); the keypoint shift this causes is measured and recorded.
    kreg = np.where(np.abs(kreg_full) >= args.prune, kreg_full, 0.0)
    kreg *= kreg_full.sum(1, keepdims=True) / kreg.sum(1, keepdims=True)
    prune_shift = np.linalg.norm((kreg - kreg_full) @ tr_v[::10], axis=-1)
    log.info(
        "keypoint regressor: %d -> %d weights, max shift %.2e m",
        (kreg_full != 0).sum(),
        (kreg != 0).sum(),
        prune_shift.max(),
    )
    faces = model.get_triangular_faces().numpy().astype(np.int32)

    kt = np.stack([np.array(SMPL_PARENTS), np.arange(len(SMPL_JOINTS))]).astype(np.int64)
    arrays = {
        "v_template": mean,  # float64: the joint regressor has large weights
        "shapedirs": shapedirs.astype(np.float32),
        "J_regressor": jreg,
        "weights": weights.astype(np.float32),
        "kintree_table": kt,
        "f": faces,
        "keypoint_regressor": kreg,
        "joint_names": np.array(SMPL_JOINTS),
        "up_axis": np.array("z"),
    }
    body = build_model(arrays, "export")

    # ---- checks against anny ------------------------------------------------------------
    coeff = np.einsum("nvc,vck->nk", te_v - body.v_template, body.shapedirs) @ np.linalg.inv(
        np.einsum("vcn,vck->nk", body.shapedirs, body.shapedirs)
    )
    rest_fit = body.v_template + np.einsum("vck,nk->nvc", body.shapedirs, coeff)
    rest_err = np.linalg.norm(rest_fit - te_v, axis=-1)
    jfit = np.einsum("jv,nvc->njc", body.J_regressor, rest_fit)
    joint_err = np.linalg.norm(jfit - te_j, axis=-1)
    rng = np.random.default_rng(args.seed + 1)
    posed_err, kp_err = [], []
    for _ in range(args.poses):
        i = int(rng.integers(len(te_v)))
        rv = rng.normal(scale=0.35, size=(len(SMPL_JOINTS), 3))
        rv[0] = rng.normal(scale=1.0, size=3)
        one = {key: val[args.samples + i : args.samples + i + 1] for key, val in phen.items()}
        ref = anny_posed_vertices(
            model, one, rotvec_to_rotmat(rv), b2j, labels, float(shift[args.samples + i])
        )
        ours = body.forward(
            rv.reshape(1, -1), coeff[i : i + 1], np.zeros((1, 3)), np.zeros((1, 3))
        ).vertices[0]
        posed_err.append(np.linalg.norm(ours - ref, axis=-1))
        ours_kp = body.keypoints(
            rv.reshape(1, -1), coeff[i : i + 1], np.zeros((1, 3)), np.zeros((1, 3))
        )[0]
        kp_err.append(np.linalg.norm(ours_kp - kreg_full @ ref, axis=-1))
    posed_err = np.stack(posed_err)
    kp_err = np.stack(kp_err)
    rest_mean = body.rest_mesh()
    stats = {
        "pca_variance_kept": kept,
        "pca_variance_kept_by_k": [float(var[:k].sum() / var.sum()) for k in range(1, 21)],
        "rest_vertex_error_m": {"mean": float(rest_err.mean()), "max": float(rest_err.max())},
        "rest_joint_error_m": {"mean": float(joint_err.mean()), "max": float(joint_err.max())},
        "posed_vertex_error_m": {"mean": float(posed_err.mean()), "max": float(posed_err.max())},
        "posed_keypoint_error_m": {"mean": float(kp_err.mean()), "max": float(kp_err.max())},
        "mean_shape_height_m": float(np.ptp(rest_mean[:, 2])),
        "keypoint_prune_shift_m": {
            "mean": float(prune_shift.mean()),
            "max": float(prune_shift.max()),
        },
        "keypoint_regressor_weights": int((kreg != 0).sum()),
        "test_shapes": args.test_samples,
        "test_poses": args.poses,
    }
    log.info("checks: %s", json.dumps(stats))

    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "source": "anny 0.6.2 (NAVER Corp., Apache-2.0 code; MakeHuman/MPFB2 assets CC0)",
        "rig": "anny default (104 bones) merged onto SMPL's 24-joint tree",
        "joint_bones": {
            SMPL_JOINTS[j]: [labels[i] for i in np.flatnonzero(b2j == j)]
            for j in range(len(SMPL_JOINTS))
        },
        "axes": "Z up, body faces -Y, +X is the subject's left; metres; rest pose A-pose",
        "shape_sampling": "anny SimpleShapeDistribution; morphological age 75% U[18,65], "
        "25% U[1,90] years; lowest vertex moved to z=0 per sample",
        "samples": args.samples,
        "seed": args.seed,
        "num_betas": nb,
        "keypoints": "anny KeypointsRegressor.coco reordered to COCO23",
        "ages_quantiles": np.quantile(ages, [0, 0.1, 0.5, 0.9, 1]).round(1).tolist(),
        "checks": stats,
        "exported_with": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "date": time.strftime("%Y-%m-%d"),
        },
    }
    arrays["meta_json"] = np.array(json.dumps(meta))
    from closecap.body.smpl_io import sparse_to_npz_dict

    save = {k: v for k, v in arrays.items() if k not in ("J_regressor", "keypoint_regressor")}
    save.update(
        {
            k: v.astype(np.float32) if k.endswith("_data") else v
            for k, v in sparse_to_npz_dict("J_regressor", sp.csr_matrix(jreg)).items()
        }
    )
    save.update(
        {
            k: v.astype(np.float32) if k.endswith("_data") else v
            for k, v in sparse_to_npz_dict("keypoint_regressor", sp.csr_matrix(kreg)).items()
        }
    )
    np.savez_compressed(args.out, **save)
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    log.info(
        "wrote %s (%.1f MB) in %.0f s", args.out, args.out.stat().st_size / 1e6, time.time() - t0
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
