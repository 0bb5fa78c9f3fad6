"""Retargeting: fit a body model's joints to mocap joint positions, frame by frame.

1. A correspondence table (:mod:`closecap.mocap.correspond`) pairs mocap joints
   with model joints.
2. Shape: the betas are fitted once per clip (one subject) so that the model's
   rest distances between corresponding joints match the mocap's (median over
   frames) bone lengths, with a ridge on the betas.
3. Pose: per frame, least squares over the body pose, ``Rh`` and ``Th`` with the
   analytic joint Jacobian (:mod:`closecap.mocap.kinematics`, :mod:`closecap.mocap.ik`):
   key frames in warm-started chains (each frame started from the previous one),
   then the frames between them in one batch started from the interpolated key
   frames; residuals are
   weighted joint offsets in metres plus a mild ridge ``pose_reg * theta`` on the
   joint rotations (1 rad costs like ``pose_reg`` metres of offset; stiffer on the
   spine, whose length differs between skeletons), which fixes
   rotations the joints cannot see (the head, a foot's roll), and a tie
   ``anchor_reg * (theta - theta_start)`` to the warm start, which keeps weakly seen
   ones (a nearly straight limb's twist) from wandering between frames.

Results are cached as ``.npz`` under ``cache_dir`` keyed by a hash of the clip,
the model's rig and the options, so the synthetic benchmark pays the fit once.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from closecap.body.rotation import kabsch
from closecap.errors import InputError
from closecap.mocap.clip import MocapClip
from closecap.mocap.correspond import TABLES, canonical_name, detect_family
from closecap.mocap.ik import solve_ik_batch, solve_ik_scipy
from closecap.mocap.kinematics import JointRig, joints_forward, rig_from_model
from closecap.mocap.so3 import rotmat_to_rotvec

log = logging.getLogger(__name__)

_CACHE_VERSION = "1"


@dataclass(frozen=True)
class BodyMotion:
    """Body-model parameters over a clip (SMPL/EasyMocap convention, world Z up, metres).

    poses: (F, J*3) axis-angle per joint, the root's three kept zero;
    betas: (nb,) one shape per clip; Rh: (F, 3) global rotation; Th: (F, 3) metres;
    fps: frames per second; name: clip name;
    residual_mm: (F,) mean distance of the fitted model joints to their mocap targets.
    """

    poses: np.ndarray
    betas: np.ndarray
    Rh: np.ndarray
    Th: np.ndarray
    fps: float
    name: str = ""
    residual_mm: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def subsample(self, step: int, start: int = 0) -> BodyMotion:
        res = None if self.residual_mm is None else self.residual_mm[start::step]
        return BodyMotion(
            self.poses[start::step],
            self.betas,
            self.Rh[start::step],
            self.Th[start::step],
            self.fps / step,
            self.name,
            res,
        )


@dataclass(frozen=True)
class Correspondence:
    """Resolved table: model joint indices (M,), weights (M,), and per row either a mocap
    joint index (``src[m] = (i, -1)``) or a direction ``(from, to)``."""

    model_index: np.ndarray
    weight: np.ndarray
    src: np.ndarray  # (M, 2) mocap indices; second -1 for a position row
    family: str


def resolve_correspondence(clip: MocapClip, rig: JointRig) -> Correspondence:
    """Match the clip's skeleton family table onto the model's joints (by canonical name)."""
    family = detect_family(clip.joint_names)
    canon = {canonical_name(n): j for j, n in enumerate(rig.joint_names)}
    canon.pop(None, None)
    midx, w, src = [], [], []
    for model_j, mocap_j, weight in TABLES[family]:
        if model_j not in canon:
            continue
        names = mocap_j if isinstance(mocap_j, tuple) else (mocap_j,)
        if not all(n in clip.joint_names for n in names):
            continue
        ids = [clip.index(n) for n in names]
        if len(ids) == 2 and rig.parents[canon[model_j]] < 0:
            continue  # a direction row needs a parent bone in the model
        midx.append(canon[model_j])
        w.append(weight)
        src.append(ids + [-1] * (2 - len(ids)))
    if len(midx) < 8:
        raise InputError(
            f"only {len(midx)} joints of the {family} table matched the model's joints "
            f"{rig.joint_names}",
            fix="use a body model with SMPL-like joint names",
        )
    return Correspondence(np.array(midx), np.array(w, float), np.array(src), family)


def mocap_targets(
    clip: MocapClip, corr: Correspondence, rig: JointRig, rest: np.ndarray
) -> np.ndarray:
    """(F, M, 3) target positions of the model joints, metres (module docstring)."""
    P = clip.positions
    a = P[:, corr.src[:, 0]]
    tgt = a.copy()
    is_dir = corr.src[:, 1] >= 0
    if is_dir.any():
        b = P[:, corr.src[is_dir, 1]]
        d = b - a[:, is_dir]
        d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        mj = corr.model_index[is_dir]
        length = np.linalg.norm(rest[mj] - rest[rig.parents[mj]], axis=-1)
        tgt[:, is_dir] = a[:, is_dir] + d * length[None, :, None]
    return tgt


def _bone_pairs(corr: Correspondence, rig: JointRig) -> list[tuple[int, int, float]]:
    """Row pairs (a, b, weight): b's nearest matched model ancestor a, plus left/right
    widths. Pairs whose model distance is rigid (a bone, or two children of one joint)
    weigh 1; those across unmatched joints (the spine) 0.3, since their mocap distance
    changes with the pose."""
    pos_rows = [m for m in range(len(corr.model_index)) if corr.src[m, 1] < 0]
    row_of = {int(corr.model_index[m]): m for m in pos_rows}
    par = rig.parents
    pairs = []
    for m in pos_rows:
        jb = int(corr.model_index[m])
        j = par[jb]
        while j >= 0 and j not in row_of:
            j = par[j]
        if j >= 0:
            pairs.append((row_of[j], m, 1.0 if par[jb] == j else 0.3))
    names = {canonical_name(rig.joint_names[j]): m for j, m in row_of.items()}
    for side in ("hip", "shoulder", "knee", "ankle"):
        if f"left_{side}" in names and f"right_{side}" in names:
            a, b = names[f"left_{side}"], names[f"right_{side}"]
            rigid = par[corr.model_index[a]] == par[corr.model_index[b]] and side == "hip"
            pairs.append((a, b, 1.0 if rigid else 0.3))
    return pairs


def fit_betas(
    clip: MocapClip, rig: JointRig, corr: Correspondence, shape_reg: float = 0.02
) -> np.ndarray:
    """Betas (nb,) whose rest joint distances match the clip's median bone lengths.

    Residuals in metres: ``w_ab (|J_a - J_b|(betas) - L_ab)`` per pair (see
    ``_bone_pairs``), plus ``shape_reg * betas``.
    """
    pairs = _bone_pairs(corr, rig)
    P = clip.positions[:, corr.src[:, 0]]
    ia = np.array([a for a, _, _ in pairs])
    ib = np.array([b for _, b, _ in pairs])
    wt = np.array([w for _, _, w in pairs])
    L = np.median(np.linalg.norm(P[:, ia] - P[:, ib], axis=-1), axis=0)
    ja, jb = corr.model_index[ia], corr.model_index[ib]

    def fun(beta):
        rest = rig.rest_joints(beta)
        return np.concatenate(
            [wt * (np.linalg.norm(rest[ja] - rest[jb], axis=-1) - L), shape_reg * beta]
        )

    res = least_squares(fun, np.zeros(rig.num_betas), method="lm")
    return res.x


def _rigid_start(
    rig: JointRig, rest: np.ndarray, rows: np.ndarray, w: np.ndarray, target: np.ndarray
) -> np.ndarray:
    """(n + 6,) zero body pose and the Rh, Th rigidly aligning the rest joints to target."""
    n = 3 * (rig.num_joints - 1)
    x = np.zeros(n + 6)
    R, t = kabsch(rest[rows], target, w)
    c = rest[0] if rig.rotate_about_root else np.zeros(3)
    x[n : n + 3] = rotmat_to_rotvec(R)
    x[n + 3 :] = t - c + R @ c
    return x


def retarget(
    clip: MocapClip,
    model,
    betas: np.ndarray | None = None,
    cache_dir: str | Path | None = None,
    pose_reg: float | np.ndarray = 0.02,
    spine_reg: float | None = 0.1,
    anchor_reg: float = 0.02,
    shape_reg: float = 0.02,
    key_step: int = 4,
    chain: int = 16,
    method: str = "batch",
) -> BodyMotion:
    """Fit ``model`` to every frame of ``clip``; see the module docstring.

    clip: mocap in metres, Z up; model: a body model (docs/ARCHITECTURE.md);
    betas: (nb,) to skip the shape fit (e.g. one subject over several clips);
    cache_dir: folder for the ``.npz`` result cache (None: no cache);
    pose_reg: ridge on joint rotations, metres per radian (scalar or ((J-1)*3,));
    spine_reg: the ridge for spine1-3 and the neck instead (None: pose_reg). Mocap
    spines and the model's differ in length, and a soft spine folds into a zig-zag to
    make up the difference; a stiffer one bends only where the data demand it;
    anchor_reg: tie to the warm start, metres per radian; shape_reg: ridge on betas;
    key_step: every ``key_step``-th frame is a key frame; key frames are solved in
    chains of ``chain`` consecutive ones, each warm-started from the previous key
    frame (the chains run side by side, the first of each from a rigid alignment);
    the frames between are then solved together, started from the interpolated
    key frames;
    method: "batch" (that scheme) or "scipy" (one ``least_squares`` per frame, warm
    started from the previous frame; the slow reference).
    """
    rig = rig_from_model(model)
    corr = resolve_correspondence(clip, rig)
    pose_reg = joint_ridge(rig, pose_reg, spine_reg)
    cache = None
    if cache_dir is not None:
        key = _cache_key(
            clip,
            rig,
            betas,
            np.asarray(pose_reg).tolist(),
            anchor_reg,
            shape_reg,
            key_step,
            chain,
            method,
        )
        cache = Path(cache_dir) / f"{clip.name}-{key}.npz"
        if cache.exists():
            return load_motion(cache)
    if betas is None:
        betas = fit_betas(clip, rig, corr, shape_reg)
    betas = np.asarray(betas, dtype=float)
    rest = rig.rest_joints(betas)
    targets = mocap_targets(clip, corr, rig, rest)
    rows, w = corr.model_index, corr.weight
    n = 3 * (rig.num_joints - 1)
    F = clip.num_frames
    if method == "scipy":
        out = _solve_sequential(rig, rest, rows, w, targets, pose_reg, anchor_reg)
    elif method == "batch":
        out = _solve_keys_then_between(
            rig, rest, rows, w, targets, pose_reg, anchor_reg, key_step, chain
        )
    else:
        raise ValueError(f"unknown method {method!r}")
    resid = joint_residual_mm(rig, rest, out, rows, targets)
    poses = np.concatenate([np.zeros((F, 3)), out[:, :n]], axis=1)
    motion = BodyMotion(
        poses, betas, out[:, n : n + 3], out[:, n + 3 :], clip.fps, clip.name, resid
    )
    log.info(
        "retargeted %s (%s, %d frames): mean joint residual %.1f mm",
        clip.name,
        corr.family,
        F,
        resid.mean(),
    )
    if cache is not None:
        save_motion(motion, cache)
    return motion


def joint_ridge(rig: JointRig, pose_reg: float | np.ndarray, spine_reg: float | None) -> np.ndarray:
    """((J-1)*3,) ridge weights: ``pose_reg``, with ``spine_reg`` on spine1-3 and neck."""
    n = 3 * (rig.num_joints - 1)
    reg = np.broadcast_to(np.asarray(pose_reg, dtype=float), (n,)).copy()
    if spine_reg is not None:
        for j, name in enumerate(rig.joint_names):
            if j > 0 and canonical_name(name) in ("spine1", "spine2", "spine3", "neck"):
                reg[3 * (j - 1) : 3 * j] = spine_reg
    return reg


def _solve_sequential(rig, rest, rows, w, targets, pose_reg, anchor_reg) -> np.ndarray:
    """(F, n + 6): one ``least_squares`` per frame, warm-started from the previous one."""
    F = targets.shape[0]
    out = np.zeros((F, 3 * (rig.num_joints - 1) + 6))
    x = _rigid_start(rig, rest, rows, w, targets[0])
    for f in range(F):
        x, _ = solve_ik_scipy(
            rig,
            rest,
            x,
            rows,
            w,
            targets[f],
            pose_reg,
            anchor_reg if f else 0.0,
            max_nfev=400 if f == 0 else 100,
        )
        out[f] = x
    return out


def _solve_keys_then_between(
    rig, rest, rows, w, targets, pose_reg, anchor_reg, key_step, chain
) -> np.ndarray:
    """(F, n + 6): key frames in warm-started chains, then the rest in batches."""
    F = targets.shape[0]
    n = 3 * (rig.num_joints - 1)
    out = np.zeros((F, n + 6))
    keys = np.unique(np.r_[np.arange(0, F, max(1, key_step)), F - 1])
    # Key frames run as parallel warm-started chains of ``chain`` frames each.
    chains = np.array_split(keys, max(1, int(np.ceil(len(keys) / chain))))
    x = np.stack([_rigid_start(rig, rest, rows, w, targets[c[0]]) for c in chains])
    for t in range(max(len(c) for c in chains)):
        live = [i for i, c in enumerate(chains) if t < len(c)]
        fr = np.array([chains[i][t] for i in live])
        xs, _ = solve_ik_batch(
            rig,
            rest,
            x[live],
            rows,
            w,
            targets[fr],
            pose_reg,
            anchor_reg if t else 0.0,
            max_iter=100 if t == 0 else 20,
        )
        x[live] = xs
        out[fr] = xs
    out[keys] = _unwrap_rotvecs(out[keys], n)
    others = np.setdiff1d(np.arange(F), keys)
    if others.size:
        x0 = np.stack([np.interp(others, keys, out[keys, k]) for k in range(n + 6)], 1)
        for part in np.array_split(np.arange(others.size), max(1, others.size // 512)):
            out[others[part]], _ = solve_ik_batch(
                rig, rest, x0[part], rows, w, targets[others[part]], pose_reg, anchor_reg
            )
    return out


def _unwrap_rotvecs(x: np.ndarray, n: int) -> np.ndarray:
    """Make the axis-angles of consecutive key frames (K, n + 6) continuous.

    ``r`` and ``r (1 - 2 pi / |r|)`` are the same rotation; chains started from a
    rigid alignment may pick the other one than their neighbour, and interpolating
    between the two would start the frames between from nonsense.
    """
    x = x.copy()
    K = x.shape[0]
    rv = np.concatenate([x[:, :n], x[:, n : n + 3]], 1).reshape(K, -1, 3)
    for i in range(1, K):
        r = rv[i]
        norm = np.linalg.norm(r, axis=1, keepdims=True)
        unit = r / np.maximum(norm, 1e-12)
        cands = np.stack([r, r - 2 * np.pi * unit, r + 2 * np.pi * unit])  # (3, J, 3)
        best = np.linalg.norm(cands - rv[i - 1][None], axis=2).argmin(0)
        rv[i] = cands[best, np.arange(r.shape[0])]
    rv = rv.reshape(K, -1)
    x[:, :n], x[:, n : n + 3] = rv[:, :n], rv[:, n:]
    return x


def joint_residual_mm(
    rig: JointRig, rest: np.ndarray, x: np.ndarray, rows: np.ndarray, targets: np.ndarray
) -> np.ndarray:
    """(F,) mean distance in mm of the model joints ``rows`` to ``targets (F, M, 3)``."""
    B = x.shape[0]
    n = 3 * (rig.num_joints - 1)
    pose = np.concatenate([np.zeros((B, 1, 3)), x[:, :n].reshape(B, -1, 3)], axis=1)
    p, _ = joints_forward(rig, rest, pose, x[:, n : n + 3], x[:, n + 3 :], with_jacobian=False)
    return 1000 * np.linalg.norm(p[:, rows] - targets, axis=-1).mean(1)


def save_motion(motion: BodyMotion, path: str | Path) -> None:
    """Write a :class:`BodyMotion` to ``.npz`` (atomically: temp file then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(
        tmp,
        poses=motion.poses,
        betas=motion.betas,
        Rh=motion.Rh,
        Th=motion.Th,
        fps=motion.fps,
        name=motion.name,
        residual_mm=motion.residual_mm if motion.residual_mm is not None else np.zeros(0),
    )
    tmp.replace(path)


def load_motion(path: str | Path) -> BodyMotion:
    """Read a :class:`BodyMotion` written by :func:`save_motion`."""
    with np.load(path, allow_pickle=False) as d:
        res = d["residual_mm"]
        return BodyMotion(
            d["poses"],
            d["betas"],
            d["Rh"],
            d["Th"],
            float(d["fps"]),
            str(d["name"]),
            res if res.size else None,
        )


def _cache_key(clip, rig, betas, *opts) -> str:
    h = hashlib.sha1(_CACHE_VERSION.encode())
    h.update(np.ascontiguousarray(clip.positions).tobytes())
    h.update(repr((clip.joint_names, clip.fps, opts)).encode())
    h.update(repr(TABLES[detect_family(clip.joint_names)]).encode())
    for a in (rig.parents, rig.J0, rig.Jdirs, np.array([rig.rotate_about_root])):
        h.update(np.ascontiguousarray(a).tobytes())
    if betas is not None:
        h.update(np.ascontiguousarray(betas, dtype=float).tobytes())
    return h.hexdigest()[:12]
