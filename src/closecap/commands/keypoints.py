"""``closecap keypoints show|convert``: inspect and convert 2D keypoint folders.

Examples::

    closecap keypoints show out/keypoints
    closecap keypoints show out/keypoints --calib calibration/Calib.qca.txt
    closecap keypoints convert alphapose/ openpose/ --to openpose
    closecap keypoints convert alphapose-results.json op/ --to openpose --layout coco17
    closecap keypoints convert openpose/ coco/ --to coco
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from closecap.calib import read_calibration
from closecap.io.keypoints import read_keypoints_dir
from closecap.io.layouts import layout_names
from closecap.io.naming import path_component
from closecap.io.openpose import openpose_name, write_openpose_frame
from closecap.io.results import write_results_json
from closecap.pipeline.outdir import OutputLock, job_record

log = logging.getLogger(__name__)

_DEFAULT_OUT_LAYOUT = {"openpose": "body25", "coco": "coco17", "alphapose": "halpe26"}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "keypoints",
        help="inspect or convert 2D keypoint folders (OpenPose, AlphaPose, COCO results)",
        description="Summarise or convert a folder of per-view 2D keypoints. Views are "
        "sub-folders of OpenPose *_keypoints.json files, or AlphaPose/COCO results files.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    sub = p.add_subparsers(dest="keypoints_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    s = sub.add_parser("show", help="views, frames, people per frame and layouts found")
    _source_args(s)
    s.add_argument(
        "--frames",
        type=_frame_count,
        default=None,
        metavar="N",
        help="scan only the first N frames (default: all)",
    )
    s.set_defaults(func=run_show)

    c = sub.add_parser("convert", help="convert to OpenPose folders or COCO/AlphaPose results")
    _source_args(c)
    c.add_argument("out", metavar="OUT", help="output folder")
    c.add_argument(
        "--to",
        choices=tuple(_DEFAULT_OUT_LAYOUT),
        default="openpose",
        help="output format (default openpose: OUT/<view>/<view>_<frame>_keypoints.json;"
        " coco / alphapose: OUT/<view>.json)",
    )
    c.add_argument(
        "--layout",
        default=None,
        choices=("body25", "coco17", "coco18", "coco23", "halpe26"),
        help="output keypoint layout (default: body25 for openpose, coco17 for coco, "
        "halpe26 for alphapose)",
    )
    c.set_defaults(func=run_convert)


def _frame_count(text: str) -> int:
    """``--frames N``: a number of frames, 0 or more (frames start at 0)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of frames") from None
    if n < 0:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give a number of frames, 0 or more (frames start at 0)"
        )
    return n


def _source_args(p) -> None:
    p.add_argument(
        "input",
        metavar="IN",
        help="keypoint folder (one sub-folder or results file per view), or one "
        "AlphaPose/COCO results .json",
    )
    p.add_argument(
        "--calib",
        metavar="FILE",
        default=None,
        help="calibration whose camera names select and order the views",
    )
    p.add_argument(
        "--cameras", nargs="+", metavar="NAME", default=None, help="camera names instead of --calib"
    )
    p.add_argument(
        "--input-layout",
        default=None,
        metavar="NAME",
        help=f"force the input layout ({', '.join(layout_names())}); "
        "default: detected from each person's length",
    )
    p.add_argument(
        "--allow-uneven",
        action="store_true",
        help="accept views with different frame counts (missing frames are empty)",
    )


def _open(args):
    names = args.cameras
    if args.calib:
        names = [cam.name for cam in read_calibration(args.calib)]
    return read_keypoints_dir(
        args.input, names, layout=args.input_layout, allow_uneven=args.allow_uneven
    )


def run_show(args) -> int:
    src = _open(args)
    n = src.num_frames if args.frames is None else min(args.frames, src.num_frames)
    counts = np.zeros((n, len(src.view_names)), dtype=int)
    confident = np.zeros(len(src.view_names))
    boxes = np.zeros(len(src.view_names), dtype=int)
    for f in range(n):
        fd = src[f]
        for v, people in enumerate(fd.views):
            counts[f, v] = len(people)
            confident[v] += sum(float((p.keypoints[:, 2] > 0).sum()) for p in people)
            boxes[v] += sum(p.box is not None for p in people)
    print(
        f"{src.root}: {len(src.view_names)} views, {src.num_frames} frames"
        + (f" (scanned {n})" if n < src.num_frames else "")
    )
    header = (
        "view",
        "source",
        "format",
        "frames",
        "layout",
        "people min/mean/max",
        "empty",
        "kps/person",
        "boxes",
    )
    rows = [header]
    for v, info in enumerate(src.views):
        c = counts[:, v] if n else np.zeros(1, dtype=int)
        people = int(c.sum())
        rows.append(
            (
                info.name,
                info.path.name,
                info.format,
                str(info.num_frames),
                ",".join(sorted(src.layouts_found[v])) or "-",
                f"{c.min()}/{c.mean():.2f}/{c.max()}",
                str(int((c == 0).sum())),
                f"{confident[v] / people:.1f}" if people else "-",
                str(int(boxes[v])),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    for r in rows:
        print("  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)).rstrip())
    return 0


def run_convert(args) -> int:
    src = _open(args)
    out = Path(args.out)
    layout = args.layout or _DEFAULT_OUT_LAYOUT[args.to]
    # Every file is rewritten: any conversion may replace one, no other command's folder.
    with OutputLock(out, "keypoints convert", job_record("keypoints convert")):
        if args.to == "openpose":
            for f in range(src.num_frames):
                fd = src[f]
                for name, people in zip(src.view_names, fd.views, strict=True):
                    folder = out / path_component(name, "view name")
                    write_openpose_frame(folder / openpose_name(name, f), people, layout)
        else:
            # A results file is one JSON document per view, so it is gathered in memory.
            per_view: list[list] = [[] for _ in src.view_names]
            for fd in src:
                image_id = fd.frame if args.to == "coco" else f"{fd.frame:06d}.jpg"
                for v, people in enumerate(fd.views):
                    per_view[v].append((image_id, people))
            for name, frames in zip(src.view_names, per_view, strict=True):
                path = out / f"{path_component(name, 'view name')}.json"
                write_results_json(path, frames, layout=layout, style=args.to)
    print(
        f"wrote {len(src.view_names)} views x {src.num_frames} frames ({args.to}, {layout}) "
        f"to {out}"
    )
    return 0
