#!/usr/bin/env python
"""Train the 8-component GMM pose prior on CMU mocap retargeted onto a body model.

    .venv/bin/python tools/train_pose_prior.py --data ../shared/data/mocap \\
        --model default --out src/closecap/body/assets/pose_prior_gmm8.npz

Data (every ``--step``-th frame, default 4, i.e. 30 fps): the CMU expmap clips
(``train/`` for training, ``test/`` held out, whole clips), the ASF/AMC samples
(09_06 run held out), BVH 131 (131_02 held out) and both salsa dancers (trial 10
held out). Each clip is retargeted with :func:`closecap.mocap.retarget` (results
cached under ``--cache-dir``); the body rotations ``poses[:, 3:]`` are the samples.

Fit: EM for a full-covariance Gaussian mixture in NumPy (k-means++ start, best of
``--inits`` runs by training log-likelihood, ``--reg`` added to every covariance's
diagonal, at most 120 iterations or until the mean log-likelihood gains less than
1e-5 relative). Rotations the retargeting cannot see (leaf joints such as the head,
feet and hands: their data spread is below ``--unseen-std``) get a fixed
independent spread of ``--unseen-floor`` radians in every component instead of
the near-zero spread of the fit, so the prior does not pin them.

Writes the ``.npz`` (weights, means, precisions_cholesky, meta) and a ``.json``
beside it with the provenance and held-out evaluation.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import logging
import os
import platform
import sys
import time
from pathlib import Path

# Many small matrix products: multi-threaded BLAS only contends (EM ran 6x slower with
# it on a loaded 2-core machine). Must be set before NumPy loads.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from closecap.body import load_body_model  # noqa: E402
from closecap.body.prior import GMMPosePrior, JointLimitPrior  # noqa: E402
from closecap.mocap import load_clip, retarget, salsa_clips  # noqa: E402
from closecap.mocap.kinematics import rig_from_model  # noqa: E402
from closecap.mocap.so3 import rotmat_to_rotvec, rotvec_to_rotmat  # noqa: E402

log = logging.getLogger("train_pose_prior")

HELD_OUT_ASF = {"09_06-run"}
HELD_OUT_BVH = {"131_02"}
HELD_OUT_SALSA = {10}


# ------------------------------------------------------------------------------ data


def clip_specs(root: Path):
    """(dataset, split, loader) for every clip under the mocap root."""
    specs = []
    em = root / "cmu_expmap_li2018_chaneyddtt" / "cmu_mocap"
    for split in ("train", "test"):
        for p in sorted(em.glob(f"{split}/*/*.txt")):
            specs.append(
                (
                    "cmu_expmap",
                    "train" if split == "train" else "heldout",
                    f"{p.parent.name}/{p.stem}",
                    lambda p=p: load_clip(p),
                )
            )
    asf = root / "cmu_asfamc_usc_csci520_samples"
    for p in sorted(asf.glob("*.amc")):
        specs.append(
            (
                "cmu_asfamc",
                "heldout" if p.stem in HELD_OUT_ASF else "train",
                p.stem,
                lambda p=p: load_clip(p),
            )
        )
    bvh = root / "cmu_bvh_131_bvh11"
    for p in sorted(bvh.glob("*.bvh")):
        specs.append(
            (
                "cmu_bvh_131",
                "heldout" if p.stem in HELD_OUT_BVH else "train",
                p.stem,
                lambda p=p: load_clip(p),
            )
        )
    salsa = root / "cmu_salsa_60_61"
    if salsa.exists():
        from closecap.mocap.sources import SALSA_TRIALS

        for t in SALSA_TRIALS:
            split = "heldout" if t in HELD_OUT_SALSA else "train"
            for who in (0, 1):
                specs.append(
                    (
                        "cmu_salsa",
                        split,
                        f"{60 + who}_{t:02d}",
                        lambda t=t, who=who: salsa_clips(t, salsa)[who],
                    )
                )
    return specs


def collect(model, root: Path, step: int, cache_dir: Path, limit: int | None = None):
    """Retarget every clip; returns per-clip records with body poses (F, D)."""
    records = []
    specs = clip_specs(root)
    if limit:
        seen: dict = {}
        keep = []
        for sp in specs:
            key = sp[:2]
            seen[key] = seen.get(key, 0) + 1
            if seen[key] <= limit:
                keep.append(sp)
        specs = keep
    for i, (ds, split, name, loader) in enumerate(specs):
        t0 = time.time()
        clip = loader().subsample(step)
        motion = retarget(clip, model, cache_dir=cache_dir, key_step=2)
        body = motion.poses[:, 3:].reshape(clip.num_frames, -1, 3)
        body = rotmat_to_rotvec(rotvec_to_rotmat(body))  # angles in [0, pi]
        records.append(
            dict(
                dataset=ds,
                split=split,
                clip=name,
                frames=clip.num_frames,
                poses=body.reshape(clip.num_frames, -1),
                residual_mm=float(motion.residual_mm.mean()),
            )
        )
        log.info(
            "[%d/%d] %s %s %s: %d frames, residual %.1f mm, %.1f s",
            i + 1,
            len(specs),
            ds,
            split,
            name,
            clip.num_frames,
            records[-1]["residual_mm"],
            time.time() - t0,
        )
    return records


# ------------------------------------------------------------------------------ EM


def _kmeans_pp(X, K, rng):
    centers = [X[rng.integers(len(X))]]
    d2 = ((X - centers[0]) ** 2).sum(1)
    for _ in range(1, K):
        c = X[rng.choice(len(X), p=d2 / d2.sum())]
        centers.append(c)
        d2 = np.minimum(d2, ((X - c) ** 2).sum(1))
    return np.array(centers)


def fit_gmm(
    X: np.ndarray,
    K: int,
    seed: int = 0,
    n_iter: int = 120,
    tol: float = 1e-5,
    reg: float = 1e-4,
    inits: int = 2,
):
    """EM for a full-covariance GMM; returns (weights (K,), means (K, D), covs (K, D, D),
    mean train log-likelihood)."""
    N, D = X.shape
    best = None
    for run in range(inits):
        rng = np.random.default_rng(seed + run)
        mu = _kmeans_pp(X, K, rng)
        lab = ((X[:, None] - mu[None]) ** 2).sum(-1).argmin(1)
        resp = np.eye(K)[lab]
        prev = -np.inf
        for it in range(n_iter):  # noqa: B007 - reported after the loop
            Nk = resp.sum(0) + 1e-10
            w = Nk / N
            mu = (resp.T @ X) / Nk[:, None]
            cov = np.empty((K, D, D))
            for k in range(K):
                d = X - mu[k]
                cov[k] = (resp[:, k, None] * d).T @ d / Nk[k] + reg * np.eye(D)
            prior = GMMPosePrior.from_covariances(w, mu, cov)
            nll, _ = prior._component_nll(X)
            m = (-nll).max(1, keepdims=True)
            lse = m + np.log(np.exp(-nll - m).sum(1, keepdims=True))
            ll = float(lse.mean())
            resp = np.exp(-nll - lse)
            if it % 25 == 0:
                log.info("EM run %d, iteration %d: mean log-likelihood %.3f", run, it, ll)
            if ll - prev < tol * abs(ll):
                break
            prev = ll
        log.info("EM run %d: %d iterations, mean log-likelihood %.3f", run, it + 1, ll)
        if best is None or ll > best[3]:
            best = (w, mu, cov, ll)
    return best


def floor_unseen(means, covs, X, unseen_std: float, floor: float):
    """Give dimensions the data barely moves an independent spread ``floor`` (radians)."""
    unseen = X.std(0) < unseen_std
    covs = covs.copy()
    means = means.copy()
    covs[:, unseen, :] = 0.0
    covs[:, :, unseen] = 0.0
    idx = np.flatnonzero(unseen)
    covs[:, idx, idx] = floor**2
    means[:, unseen] = X[:, unseen].mean(0)
    return means, covs, unseen


# ------------------------------------------------------------------------------ main


def impossible_poses(X: np.ndarray, limits: JointLimitPrior, angle: float = 1.0):
    """Copies of poses (N, D) with both knees bent backwards by ``angle`` radians."""
    P = np.concatenate([np.zeros((len(X), 3)), X], 1).reshape(len(X), -1, 3)
    for j, a, name in zip(limits.joints, limits.axes, limits.names, strict=True):
        if "knee" in name:
            s = P[:, j] @ a
            P[:, j] += (-angle - s)[:, None] * a
    return P.reshape(len(X), -1)[:, 3:]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=Path("../shared/data/mocap"))
    ap.add_argument("--model", default="default")
    ap.add_argument(
        "--out", type=Path, default=Path("src/closecap/body/assets/pose_prior_gmm8.npz")
    )
    ap.add_argument("--cache-dir", type=Path, default=Path("out/cache/retarget"))
    ap.add_argument("--step", type=int, default=4)
    ap.add_argument("--components", type=int, default=8)
    ap.add_argument("--inits", type=int, default=1)
    ap.add_argument("--reg", type=float, default=1e-4)
    ap.add_argument("--unseen-std", type=float, default=0.02)
    ap.add_argument("--unseen-floor", type=float, default=0.3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--limit",
        type=int,
        default=None,
        help="first N clips of each dataset and split only (testing)",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)

    model = load_body_model(args.model)
    rig = rig_from_model(model)
    t0 = time.time()
    records = collect(model, args.data, args.step, args.cache_dir, args.limit)
    t_retarget = time.time() - t0
    train = [r for r in records if r["split"] == "train"]
    held = [r for r in records if r["split"] == "heldout"]
    X = np.concatenate([r["poses"] for r in train])
    Xh = np.concatenate([r["poses"] for r in held]) if held else X[:0]
    log.info("training on %d poses, %d held out", len(X), len(Xh))
    t0 = time.time()
    w, mu, cov, _ = fit_gmm(X, args.components, args.seed, reg=args.reg, inits=args.inits)
    mu, cov, unseen = floor_unseen(mu, cov, X, args.unseen_std, args.unseen_floor)
    t_em = time.time() - t0
    prior = GMMPosePrior.from_covariances(w, mu, cov)

    rng = np.random.default_rng(1)
    limits = JointLimitPrior.from_model(model)
    evalset = Xh if len(Xh) else X
    rand_normal = rng.normal(scale=0.5, size=(2000, X.shape[1]))
    rand_uniform = rng.uniform(-np.pi / 2, np.pi / 2, size=(2000, X.shape[1]))
    stats = {
        "train_mean_loglik": float(prior.log_likelihood(X).mean()),
        "heldout_mean_loglik": float(prior.log_likelihood(evalset).mean()),
        "heldout_median_loglik": float(np.median(prior.log_likelihood(evalset))),
        "random_normal_0.5rad_mean_loglik": float(prior.log_likelihood(rand_normal).mean()),
        "random_uniform_halfpi_mean_loglik": float(prior.log_likelihood(rand_uniform).mean()),
        "heldout_knees_backwards_1rad_mean_loglik": float(
            prior.log_likelihood(impossible_poses(evalset, limits)).mean()
        ),
    }
    per_set = {}
    for r in held:
        per_set.setdefault(r["dataset"], []).append(prior.log_likelihood(r["poses"]))
    stats["heldout_mean_loglik_by_dataset"] = {
        k: float(np.concatenate(v).mean()) for k, v in per_set.items()
    }
    resid = {}
    for r in records:
        resid.setdefault(r["dataset"], []).append((r["residual_mm"], r["frames"]))
    meta = {
        "what": f"{args.components}-component full-covariance GMM over body-joint axis-angles "
        f"(poses[3:], {X.shape[1]}-D), closecap default-model pose prior",
        "model": str(args.model),
        "model_num_joints": int(model.num_joints),
        "model_joint_names": list(model.joint_names),
        "model_rest_joints_sha1": hashlib.sha1(rig.J0.tobytes()).hexdigest(),
        "data": "CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu), via "
        "../shared/data/mocap (expmap clips of Li et al. 2018, ASF/AMC samples, "
        "BVH 131, salsa 60/61); the database was created with funding from "
        "NSF EIA-0196217",
        "frame_step": args.step,
        "train_clips": [f"{r['dataset']}:train:{r['clip']}" for r in train],
        "heldout_clips": [f"{r['dataset']}:heldout:{r['clip']}" for r in held],
        "train_frames": int(len(X)),
        "heldout_frames": int(len(Xh)),
        "frames_by_dataset": {k: int(sum(f for _, f in v)) for k, v in resid.items()},
        "retarget_mean_residual_mm_by_clip": {
            f"{r['dataset']}:{r['split']}:{r['clip']}": round(r["residual_mm"], 2) for r in records
        },
        "retarget_mean_residual_mm_by_dataset": {
            k: float(sum(a * f for a, f in v) / sum(f for _, f in v)) for k, v in resid.items()
        },
        "em": {"reg_covar": args.reg, "inits": args.inits, "seed": args.seed},
        "unseen_dims": [int(i) for i in np.flatnonzero(unseen)],
        "unseen_floor_rad": args.unseen_floor,
        "evaluation": stats,
        "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.platform()} {platform.processor()}",
        "seconds": {"retarget": round(t_retarget, 1), "em": round(t_em, 1)},
        "tool": "tools/train_pose_prior.py",
    }
    prior = GMMPosePrior(prior.weights, prior.means, prior.precisions_cholesky, meta)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    prior.save(args.out)
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    print(markdown_tables(meta))
    return 0


def markdown_tables(meta: dict) -> str:
    """The residual and evidence tables of docs/priors.md, from the provenance meta."""
    ev = meta["evaluation"]
    lines = [
        "| dataset | clips | frames (every 4th) | mean joint residual (mm) |",
        "|---|---|---|---|",
    ]
    by_clip = meta["retarget_mean_residual_mm_by_clip"]
    for ds, res in sorted(meta["retarget_mean_residual_mm_by_dataset"].items()):
        n = sum(1 for k in by_clip if k.startswith(ds + ":"))
        lines.append(f"| {ds} | {n} | {meta['frames_by_dataset'][ds]} | {res:.1f} |")
    lines += [
        "",
        "| poses | mean log-likelihood |",
        "|---|---|",
        f"| training poses ({meta['train_frames']}) | {ev['train_mean_loglik']:.1f} |",
        f"| held-out clips ({meta['heldout_frames']} poses) | "
        f"{ev['heldout_mean_loglik']:.1f} (median {ev['heldout_median_loglik']:.1f}) |",
    ]
    for ds, v in sorted(ev["heldout_mean_loglik_by_dataset"].items()):
        lines.append(f"| held-out, {ds} | {v:.1f} |")
    lines += [
        f"| held-out with both knees bent backwards 1 rad | "
        f"{ev['heldout_knees_backwards_1rad_mean_loglik']:.1f} |",
        f"| random, N(0, 0.5 rad) per component | {ev['random_normal_0.5rad_mean_loglik']:.1f} |",
        f"| random, uniform in [-pi/2, pi/2] | {ev['random_uniform_halfpi_mean_loglik']:.1f} |",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
