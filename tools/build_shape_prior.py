"""Build the adult shape prior of the default body model from anny's phenotype distribution.

Writes ``src/closecap/body/assets/shape_prior_adult.npz``: the mean (nb,) and covariance
(nb, nb) of the default model's betas over adults, their standing heights and the
provenance (:mod:`closecap.body.shape_prior` reads it).

Needs anny and torch in their own environment (as ``tools/export_anny.py``; offline,
never at run time)::

    python -m venv /tmp/anny-venv && /tmp/anny-venv/bin/pip install torch==2.13.0
    /tmp/anny-venv/bin/pip install --no-deps anny==0.6.2
    /tmp/anny-venv/bin/pip install roma trimesh safetensors pyyaml pillow requests scipy numpy
    PYTHONPATH=src /tmp/anny-venv/bin/python tools/build_shape_prior.py --samples 2000

What it does: draws ``--samples`` phenotypes from anny's WHO-calibrated
``SimpleShapeDistribution`` with the morphological age uniform in [18, 65] years (adults
only; the default model's PCA also covers children and the elderly), builds each rest
mesh, moves it so its lowest vertex is at z = 0 (as the export did before its PCA),
projects it onto the default model's shape basis (least squares over all vertices,
``betas = argmin |v_template + shapedirs @ betas - mesh|``) and takes the mean and
covariance of those betas. The residual of the projection and the heights (of the anny
meshes and of the projected shapes) are recorded.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
OUT = REPO / "src" / "closecap" / "body" / "assets" / "shape_prior_adult.npz"

log = logging.getLogger("build_shape_prior")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=2000, help="adult phenotype samples")
    ap.add_argument("--min-age", type=float, default=18.0)
    ap.add_argument("--max-age", type=float, default=65.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    from closecap.errors import MissingExtraError

    try:
        import anny
        import torch
    except ImportError as err:
        raise MissingExtraError(err.name or "anny", "export") from err
    from anny.shape_distribution import SimpleShapeDistribution
    from export_anny import _Fixed, rest_meshes  # tools/export_anny.py

    from closecap.body import load_body_model
    from closecap.body.height import HeightModel

    t0 = time.time()
    model = anny.Anny()
    log.info("anny loaded (%.0f s)", time.time() - t0)
    rng = np.random.default_rng(args.seed)
    ages = rng.uniform(args.min_age, args.max_age, args.samples)
    torch.manual_seed(args.seed)
    dist = SimpleShapeDistribution(
        model, morphological_age_distribution=_Fixed(torch.as_tensor(ages, dtype=model.dtype))
    )
    _, kw = dist.sample(args.samples)
    phen = {k: v.clamp(0, 1) for k, v in kw.items()}
    verts, _, _ = rest_meshes(model, phen)
    verts[..., 2] -= verts[..., 2].min(1)[:, None]
    log.info("sampled %d adult rest meshes (%.0f s)", len(verts), time.time() - t0)

    body = load_body_model("default")
    nb = body.num_betas
    A = np.asarray(body.shapedirs, float).reshape(-1, nb)  # (3V, nb)
    d = verts.reshape(len(verts), -1) - np.asarray(body.v_template, float).reshape(-1)
    betas, *_ = np.linalg.lstsq(A, d.T, rcond=None)
    betas = betas.T  # (N, nb)
    resid = np.linalg.norm((d - betas @ A.T).reshape(len(verts), -1, 3), axis=2)
    hm = HeightModel.from_model(body)
    h_fit = hm.height(betas)
    h_anny = np.ptp(verts[..., 2], axis=1)
    mean, cov = betas.mean(0), np.cov(betas, rowvar=False)
    meta = {
        "source": f"anny {getattr(anny, '__version__', '0.6.2')} SimpleShapeDistribution",
        "ages": [args.min_age, args.max_age],
        "samples": int(args.samples),
        "seed": int(args.seed),
        "projection_residual_mm": {
            "mean": float(resid.mean() * 1e3),
            "p99": float(np.percentile(resid, 99) * 1e3),
        },
        "height_m": {
            "anny_mean": float(h_anny.mean()),
            "anny_sd": float(h_anny.std()),
            "model_mean": float(h_fit.mean()),
            "model_sd": float(h_fit.std()),
            "quantiles_1_50_99": [float(q) for q in np.percentile(h_fit, [1, 50, 99])],
        },
        "betas_sd": [float(s) for s in np.sqrt(np.diag(cov))],
        "betas_mean": [float(m) for m in mean],
        "python": platform.python_version(),
        "built_s": round(time.time() - t0, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        args.out,
        mean=mean,
        cov=cov,
        heights=h_fit.astype(np.float32),
        meta=np.array(json.dumps(meta)),
    )
    log.info("wrote %s: %s", args.out, json.dumps(meta, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
