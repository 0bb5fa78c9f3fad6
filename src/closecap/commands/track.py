"""``closecap track``: identities across views and frames, and 3D skeletons.

Example::

    closecap track --keypoints detections/ --calib Calib.qca.txt --out tracks/
    closecap track --keypoints detections/ --calib Calib.qca.txt --out tracks/ \\
        --mode paper --videos videos/
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path

import cv2

from closecap.calib import read_calibration
from closecap.errors import InputError
from closecap.io import find_view_paths, open_views, read_keypoints_dir
from closecap.io.naming import path_component
from closecap.pipeline.inputs import select_cameras
from closecap.pipeline.outdir import OutputLock, job_record
from closecap.track import TrackConfig, track_sequence
from closecap.track.records import write_tracks_frame
from closecap.viz.overlay2d import draw_tracks

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "track",
        help="label every 2D person consistently across views and frames; triangulate them",
        description="Associate 2D detections into people with stable identities and write "
        "one JSON file per frame (id, per-view detection index, 3D skeleton).",
    )
    p.add_argument(
        "--keypoints",
        required=True,
        type=Path,
        help="folder of per-view 2D keypoints (OpenPose JSON folders, ...)",
    )
    p.add_argument("--calib", required=True, type=Path, help="calibration file or folder")
    p.add_argument("--out", required=True, type=Path, help="output folder for tracks_*.json")
    p.add_argument(
        "--cameras",
        nargs="+",
        metavar="NAME",
        default=None,
        help="use only these cameras of the calibration (default: all)",
    )
    p.add_argument(
        "--mode",
        default="geometric",
        choices=["geometric", "paper", "temporal", "none"],
        help="association method (default: geometric)",
    )
    p.add_argument(
        "--videos",
        type=Path,
        default=None,
        help="folder of per-view videos or image folders (needed by --mode paper)",
    )
    p.add_argument(
        "--min-views",
        type=int,
        default=None,
        help="views a known person needs in a frame (default 2)",
    )
    p.add_argument(
        "--min-views-new",
        type=int,
        default=None,
        help="views a new person needs to get an identity (default 3)",
    )
    p.add_argument(
        "--volume",
        type=float,
        nargs=6,
        default=None,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="capture volume in metres; people outside are left out",
    )
    p.add_argument(
        "--num-people",
        type=int,
        default=None,
        help="paper/temporal modes: number of people (default: from the start frame)",
    )
    p.add_argument(
        "--overlays",
        type=Path,
        default=None,
        help="also write overlay images (needs --videos) into this folder",
    )
    p.add_argument(
        "--overlay-every",
        type=int,
        default=10,
        help="write an overlay for every n-th frame (default 10)",
    )
    p.set_defaults(func=run)


def _config(args):
    kw = {"mode": args.mode}
    if args.min_views is not None:
        kw["min_views"] = args.min_views
    if args.min_views_new is not None:
        kw["min_views_new"] = args.min_views_new
    if args.volume is not None:
        kw["volume"] = tuple(args.volume)
    if args.num_people is not None:
        kw["num_people"] = args.num_people
    return TrackConfig(**kw)


def run(args: argparse.Namespace) -> int:
    config = _config(args)
    cams = select_cameras(read_calibration(args.calib), args.cameras or (), args.calib)
    names = [c.name for c in cams]
    source = read_keypoints_dir(args.keypoints, names)
    if args.overlays is not None and args.videos is None:
        raise InputError("overlays are drawn on the videos", fix="add --videos DIR")
    reader = None
    images = None
    if args.videos is not None:
        _, paths = find_view_paths(args.videos, names)
        reader = open_views(paths, names)
        if len(reader) < len(source):
            raise InputError(
                f"the videos have {len(reader)} frames but the keypoints {len(source)}",
                path=args.videos,
                fix="give videos and keypoints of the same frames",
            )
        images = (imgs for _, imgs in reader.frames(0, len(source)))
    job = job_record(
        "track",
        keypoints=args.keypoints,
        calib=args.calib,
        videos=args.videos,
        config={k: v for k, v in dataclasses.asdict(config).items() if not callable(v)},
        **({"cameras": list(args.cameras)} if args.cameras else {}),
    )
    overlay_imgs: list = []

    def image_stream():
        for imgs in images:
            overlay_imgs[:] = imgs
            yield imgs

    t0 = time.perf_counter()
    ids: set[int] = set()
    n = 0
    try:
        with OutputLock(args.out, "track", job):
            if args.overlays is not None:
                args.overlays.mkdir(parents=True, exist_ok=True)
            stream = track_sequence(
                iter(source), cams, config, image_stream() if images is not None else None
            )
            for ft in stream:
                write_tracks_frame(args.out, ft, names)
                ids.update(p.id for p in ft.people)
                if args.overlays is not None and ft.frame % max(args.overlay_every, 1) == 0:
                    fd = source[ft.frame]
                    for v, img in enumerate(overlay_imgs):
                        if img is not None:
                            cv2.imwrite(
                                str(
                                    args.overlays / f"{path_component(names[v])}_{ft.frame:06d}.jpg"
                                ),
                                draw_tracks(img, v, ft, fd),
                            )
                n += 1
    finally:
        if reader is not None:
            reader.close()
    dt = time.perf_counter() - t0
    print(
        f"tracked {n} frames ({config.mode}): {len(ids)} identities {sorted(ids)}, "
        f"{1000 * dt / max(n, 1):.1f} ms/frame -> {args.out}"
    )
    return 0
