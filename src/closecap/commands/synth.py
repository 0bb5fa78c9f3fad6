"""``closecap synth``: write a synthetic close-interaction scene (2D detections + truth).

Examples::

    closecap synth --scene procedural --model toy --views 8 --frames 30 --out /tmp/s
    closecap synth --scene salsa --trial 01 --views 12 --frames 120 --seed 1 --out salsa01
    closecap synth --scene pair --clips a.bvh b.bvh --distance 0.5 --out hug
    closecap synth --scene panoptic --sequence 160906_band1 --views 8 --out band1
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
from pathlib import Path

import cv2

from closecap.errors import InputError
from closecap.eval import rigs, synth
from closecap.eval.images import scene_images
from closecap.eval.markers import model_marker_vertices
from closecap.eval.noise import NoiseConfig
from closecap.eval.panoptic import panoptic_scene, panoptic_visibility
from closecap.eval.toybody import load_model
from closecap.pipeline.inputs import bare_message
from closecap.pipeline.outdir import OutputLock, job_record

log = logging.getLogger(__name__)

DEFAULT_DATA = Path("../shared/data")


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments shared by ``synth`` and ``bench`` (scene, rig, model, noise)."""
    p.add_argument(
        "--scene",
        choices=("procedural", "salsa", "pair", "panoptic"),
        default="procedural",
        help="scene source (default: procedural)",
    )
    p.add_argument(
        "--model",
        default="default",
        help="body model: 'default', 'toy' (tiny procedural) or a .npz/.pkl path",
    )
    p.add_argument(
        "--rig",
        default="mhhi",
        help="'mhhi' (12 views 1296x972), 'ring', 'sparse' or a calibration file",
    )
    p.add_argument("--seed", type=int, default=0, help="noise and motion seed")
    p.add_argument("--noise", choices=("clean", "default", "hard"), default="default")
    p.add_argument("--trial", default="01", help="salsa trial (01-07, 09, 10)")
    p.add_argument("--clips", nargs=2, metavar="CLIP", help="two mocap clips for --scene pair")
    p.add_argument(
        "--distance", type=float, default=0.8, help="pair distance in m (0.5 hugging, 1.0 fighting)"
    )
    p.add_argument("--sequence", default="160906_band1", help="Panoptic sequence")
    p.add_argument(
        "--start",
        type=int,
        default=None,
        help="first (subsampled) mocap frame; salsa default: where the pair is closest",
    )
    p.add_argument("--step", type=int, default=4, help="mocap frame step (120 fps / 4 = 30)")
    p.add_argument(
        "--data-root",
        type=Path,
        default=DEFAULT_DATA,
        help="shared data folder (default ../shared/data)",
    )
    p.add_argument("--cache-dir", type=Path, default=None, help="retargeting cache folder")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="generate a synthetic multi-view scene with ground truth",
        description="Write OpenPose JSON per view, an EasyMocap calibration and gt.npz.",
    )
    add_scene_arguments(p)
    p.add_argument("--views", type=int, default=8, help="number of cameras (1-12 on mhhi)")
    p.add_argument("--frames", type=int, default=60, help="number of frames")
    p.add_argument("--vertices", action="store_true", help="also store true meshes in gt.npz")
    p.add_argument(
        "--images",
        action="store_true",
        help="also render textured images/<cam>/<frame:06d>.jpg (model scenes)",
    )
    p.add_argument(
        "--time-shift",
        metavar="F0,F1,...",
        help="per view, frames (sub-frame allowed): frame k of view v shows the scene at "
        "k - F_v (the offsets.json convention of closecap sync); default all 0",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=run)


def build_rig(rig: str, views: int):
    if rig == "mhhi":
        full = rigs.mhhi_rig()
    elif rig == "ring":
        full = rigs.ring_rig(max(views, 1))
    elif rig == "sparse":
        full = rigs.sparse_rig(views)
    else:
        path = Path(rig)
        if not path.exists():
            raise InputError(
                "rig is neither mhhi/ring/sparse nor an existing file",
                path=path,
                fix="give a calibration file or one of mhhi, ring, sparse",
            )
        full = rigs.rig_from_calibration(path)
    if not 1 <= views <= len(full):
        raise InputError(
            f"--views {views} but the rig has {len(full)} cameras",
            fix=f"use --views 1..{len(full)}",
        )
    return full


def build_scene(args, views: int, frames: int):
    """(scene, full rig indices of its cameras, model or None) for the parsed arguments.

    A data scene (salsa, panoptic) whose data is not under ``--data-root`` is an InputError
    whose fix names ``--data-root``."""
    if args.scene not in ("salsa", "panoptic"):
        return _build_scene(args, views, frames)
    try:
        return _build_scene(args, views, frames)
    except InputError as err:
        if err.fix and "--data-root" in err.fix:
            raise
        what = "cmu_salsa_60_61" if args.scene == "salsa" else f"panoptic/{args.sequence}"
        raise InputError(
            bare_message(err),
            path=err.path,
            fix=f"--scene {args.scene} reads {what} from the data folder: give "
            f"--data-root DIR (the folder holding {what}; default {DEFAULT_DATA})",
        ) from None


def _build_scene(args, views: int, frames: int):
    if args.scene == "panoptic":
        sc = panoptic_scene(args.data_root, args.sequence, None, frames)
        full = list(sc.cams)
        sel = rigs.select_views(full, views, how="spread")
        return sc.with_cams(sel), [full.index(c) for c in sel], None
    full = build_rig(args.rig, views)
    model = load_model(args.model)
    if args.scene == "procedural":
        sc = synth.procedural_scene(
            model, full, frames=frames, seed=args.seed, distance=args.distance
        )
    elif args.scene == "salsa":
        sc = synth.salsa_scene(
            model,
            full,
            trial=args.trial,
            frames=frames,
            start=args.start,
            step=args.step,
            data_root=args.data_root,
            cache_dir=args.cache_dir,
        )
    else:
        if not args.clips:
            raise InputError("--scene pair needs --clips A B", fix="name two mocap clip files")
        sc = synth.pair_scene(
            model,
            full,
            args.clips[0],
            args.clips[1],
            args.distance,
            frames=frames,
            start=args.start or 0,
            step=args.step,
            cache_dir=args.cache_dir,
        )
    sel = rigs.select_views(full, views, how="spread")
    return sc.with_cams(sel), [full.index(c) for c in sel], model


def _time_shift(text: str | None, views: int) -> list[float] | None:
    if text is None:
        return None
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    if len(vals) != views or not all(math.isfinite(v) for v in vals):
        raise InputError(
            f"--time-shift needs {views} numbers (one per view), got {text!r}",
            fix="e.g. --time-shift " + ",".join(["0"] + ["0.5"] * (views - 1)),
        )
    return vals


def run(args) -> int:
    scene, cam_idx, model = build_scene(args, args.views, args.frames)
    vis_fn = None
    if args.scene == "panoptic":
        vis_fn = panoptic_visibility
    shift = _time_shift(getattr(args, "time_shift", None), len(scene.cams))
    dets = synth.render_detections(
        scene,
        NoiseConfig.preset(args.noise),
        seed=args.seed,
        camera_index=cam_idx,
        visibility_fn=vis_fn,
        time_shift=shift,
    )
    if shift is not None:
        scene = dataclasses.replace(scene, meta={**scene.meta, "time_shift": list(shift)})
    markers = model_marker_vertices(model) if model is not None else None
    if args.images and model is None:
        raise InputError("--images needs a body-model scene", fix="drop --images")
    # A scene is rewritten whole: any synth job may replace one, no other command's folder.
    with OutputLock(args.out, "synth", job_record("synth")):
        synth.write_scene(scene, dets, args.out, vertices=args.vertices, markers=markers)
        if args.images:
            for f, views in enumerate(scene_images(scene, seed=args.seed, camera_index=cam_idx)):
                for cam, img in zip(scene.cams, views, strict=True):
                    d = args.out / "images" / cam.name
                    d.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(d / f"{f:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    n_det = sum(len(v) for fr in dets.frames for v in fr.views)
    print(
        f"wrote {args.out}: {scene.name}, {scene.num_people} people, {scene.num_frames} frames, "
        f"{len(scene.cams)} views ({', '.join(c.name for c in scene.cams)}), "
        f"{n_det} detections"
    )
    return 0
