"""``closecap fit``: fit the body model to tracked people, write EasyMocap JSON.

Example::

    closecap fit --tracks out/tracks --calib Calib.qca.txt --out out/fit
    closecap fit --tracks out/tracks --calib calib/ --out out/fit_paper --mode paper
    closecap fit --tracks out/tracks --calib calib/ --out out/fit --model SMPL_NEUTRAL.pkl

Writes ``OUT/smpl/%06d.json`` (id, Rh, Th, poses, shapes), ``OUT/keypoints3d/%06d.json``
(25 BODY_25 rows x, y, z, conf from the fitted model, metres) and
``OUT/diagnostics/%06d.json`` (per person reprojection error, iterations, time).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from closecap.body import load_body_model
from closecap.calib import read_calibration
from closecap.errors import CalibrationError, InputError
from closecap.fit import FitConfig, fit_sequence
from closecap.fit.outputs import write_fit_frame
from closecap.pipeline.inputs import select_cameras
from closecap.pipeline.outdir import OutputLock, job_record
from closecap.track.records import read_tracks_dir

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "fit",
        help="fit the body model to every tracked person (multi-view, robust, staged)",
        description="Fit SMPL-format bodies to the tracks of 'closecap track' and write "
        "EasyMocap-compatible smpl/ and keypoints3d/ JSON per frame.",
    )
    p.add_argument(
        "--tracks",
        required=True,
        type=Path,
        help="folder of tracks_*.json written by 'closecap track'",
    )
    p.add_argument("--calib", required=True, type=Path, help="calibration file or folder")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument(
        "--cameras",
        nargs="+",
        metavar="NAME",
        default=None,
        help="use only these cameras of the calibration (default: all)",
    )
    p.add_argument(
        "--model", default="default", help="'default' (embedded model) or an SMPL .pkl/.npz file"
    )
    p.add_argument(
        "--mode",
        default="default",
        choices=["default", "paper"],
        help="default: sequence shape, warm start, smoothness, collisions; "
        "paper: Eq. 8-11 per frame from scratch (default: default)",
    )
    p.add_argument(
        "--num-betas",
        type=int,
        default=None,
        help="shape coefficients to fit (default: the model's, at most 10)",
    )
    p.add_argument(
        "--sigma",
        type=float,
        default=None,
        help="Geman-McClure sigma in pixels (paper: 100; default mode scales it "
        "with the person's 2D size)",
    )
    p.add_argument(
        "--no-collision",
        action="store_true",
        help="default mode: turn the interpenetration penalty off",
    )
    p.add_argument(
        "--prior",
        default=None,
        help="pose prior: auto (the shipped GMM for the default model, a Gaussian "
        "for others), gmm, gaussian, or a GMM file such as SMPLify's gmm_08.pkl "
        "(default: gaussian in the default mode, auto in the paper mode)",
    )
    p.set_defaults(func=run)


def _ordered_cameras(cams, tracks_dir: Path):
    """Cameras in the order of the track files' views."""
    first = next(iter(sorted(tracks_dir.glob("tracks_*.json"))), None)
    if first is None:
        raise InputError(
            "no tracks_*.json files here",
            path=tracks_dir,
            fix="run 'closecap track' first and point --tracks at its output",
        )
    try:
        views = json.loads(first.read_text()).get("views")
    except (OSError, json.JSONDecodeError, AttributeError) as err:
        raise InputError(
            f"unreadable track file ({err})", path=first, fix="rerun 'closecap track'"
        ) from err
    if not views:
        return list(cams)
    by_name = {c.name: c for c in cams}
    missing = [v for v in views if v not in by_name]
    if missing:
        raise CalibrationError(
            f"views {missing} of the tracks have no camera (calibration has {sorted(by_name)})",
            path=first,
            fix="use the calibration the tracks were made with",
        )
    return [by_name[v] for v in views]


def run(args: argparse.Namespace) -> int:
    if not args.tracks.is_dir():
        raise InputError(
            "track folder not found",
            path=args.tracks,
            fix="run 'closecap track' first and point --tracks at its output",
        )
    cams = select_cameras(read_calibration(args.calib), args.cameras or (), args.calib)
    cams = _ordered_cameras(cams, args.tracks)
    model = load_body_model(args.model, num_betas=args.num_betas)
    if args.num_betas is None and model.num_betas > 10:
        model = load_body_model(args.model, num_betas=10)
    overrides = {} if args.prior is None else {"pose_prior": args.prior}
    if args.sigma is not None:
        overrides.update(sigma_px=args.sigma, sigma_rel=None)
    if args.no_collision:
        overrides["collision_weight"] = 0.0
    config = FitConfig.for_mode(args.mode, **overrides)
    job = job_record(
        "fit",
        tracks=args.tracks,
        calib=args.calib,
        model=args.model,
        mode=args.mode,
        num_betas=args.num_betas,
        sigma=args.sigma,
        no_collision=args.no_collision,
        prior=args.prior,
        **({"cameras": list(args.cameras)} if args.cameras else {}),
    )
    t0 = time.perf_counter()
    frames = people = 0
    errs = []
    with OutputLock(args.out, "fit", job):
        for bodies in fit_sequence(read_tracks_dir(args.tracks), cams, model, config):
            write_fit_frame(args.out, model, bodies)
            frames += 1
            people += len(bodies.people)
            errs += [b.extra.get("reprojection_px", np.nan) for b in bodies.people]
    dt = time.perf_counter() - t0
    med = float(np.nanmedian(errs)) if errs else float("nan")
    print(
        f"fitted {people} person-frames in {frames} frames ({args.mode} mode) in {dt:.1f} s "
        f"({1e3 * dt / max(people, 1):.1f} ms per person-frame); median reprojection "
        f"error {med:.1f} px -> {args.out}"
    )
    return 0
