"""``closecap calib show|convert``: inspect and convert camera calibrations.

Examples::

    closecap calib show Demo_MultiPerson/calibration/Calib.qca.txt --out out/
    closecap calib show panoptic/calibration_160906_band1.json --cameras 00_03,00_06
    closecap calib show calibration_shelf.json --image-size 1032x776
    closecap calib convert Calib.qca.txt out/Calib.toml          # Pose2Sim / AniPose
    closecap calib convert Calib.qca.txt out/easymocap/          # intri.yml + extri.yml
    closecap calib convert calibration_shelf.json out/shelf.toml --image-size 1032x776

Formats are recognised by content: EasyMocap intri.yml/extri.yml (or their folder),
Pose2Sim/AniPose .toml, Qualisys .qca.txt, CMU Panoptic calibration_*.json (HD
cameras by default), VoxelPose (Shelf/Campus) JSON and 4D-Association calibration.json.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import cv2
import numpy as np

from closecap.calib import load_calibration, write_calibration
from closecap.calib.plot import draw_rig
from closecap.commands.calibrate import add_calibrate_commands
from closecap.errors import InputError

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calib",
        help="show or convert camera calibrations (EasyMocap, Pose2Sim, Qualisys, Panoptic, ...)",
        description="Print a table of the cameras of a calibration and draw the rig from "
        "above, or convert a calibration to Pose2Sim .toml or EasyMocap intri/extri.yml.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    sub = p.add_subparsers(dest="calib_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    add_calibrate_commands(sub)  # intrinsics, extrinsics, refine (commands/calibrate.py)

    s = sub.add_parser("show", help="table of cameras (and a top-down PNG of the rig: --out)")
    s.add_argument("file", metavar="FILE", help="calibration file (or EasyMocap folder)")
    s.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="also write a top-down picture of the rig, DIR/<name>_rig.png (default: none)",
    )
    s.add_argument(
        "--no-png", action="store_true", help="no picture even with --out (the table only)"
    )
    _common_args(s)
    s.set_defaults(func=run_show)

    c = sub.add_parser("convert", help="convert to Pose2Sim .toml or EasyMocap yml")
    c.add_argument("input", metavar="IN", help="calibration file (or EasyMocap folder)")
    c.add_argument(
        "out",
        metavar="OUT",
        help="a .toml file (Pose2Sim) or a folder / intri.yml / extri.yml (EasyMocap)",
    )
    c.add_argument(
        "--to",
        choices=("pose2sim", "easymocap"),
        default=None,
        help="output format (default: from OUT's name)",
    )
    _common_args(c)
    c.set_defaults(func=run_convert)


def _common_args(p) -> None:
    p.add_argument(
        "--cameras",
        default=None,
        metavar="NAMES",
        help="comma-separated camera names to keep, in that order (Panoptic: also "
        "a camera type such as hd or vga; default hd)",
    )
    p.add_argument(
        "--image-size",
        default=None,
        metavar="WxH",
        type=_size,
        help="image size for formats that do not store it (VoxelPose)",
    )


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected WxH such as 1920x1080, got {text!r}") from err
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"image size must be positive, got {text!r}")
    return w, h


def _read(path: str, args):
    cameras = args.cameras
    if cameras is not None and "," in cameras:
        cameras = [c.strip() for c in cameras.split(",") if c.strip()]
    return load_calibration(path, cameras=cameras, image_size=args.image_size)


def _dist_text(cam) -> str:
    if cam.dist.size == 0 or not cam.dist.any():
        return f"{cam.model}, none"
    return f"{cam.model}, " + " ".join(f"{v:.4g}" for v in cam.dist)


def camera_table(cams) -> str:
    """Fixed-width table: name, position (m), viewing direction, focal, size, distortion."""
    rows = [
        ("camera", "position x y z [m]", "viewing direction", "fx fy [px]", "size", "distortion")
    ]
    for c in cams:
        pos = " ".join(f"{v:7.3f}" for v in c.center)
        view = " ".join(f"{v:6.3f}" for v in c.viewing_direction)
        rows.append(
            (
                c.name,
                pos,
                view,
                f"{c.K[0, 0]:.1f} {c.K[1, 1]:.1f}",
                f"{c.width}x{c.height}",
                _dist_text(c),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def run_show(args) -> int:
    fmt, cams = _read(args.file, args)
    centres = np.array([c.center for c in cams])
    print(f"{args.file}: {fmt}, {len(cams)} cameras")
    print(camera_table(cams))
    if len(cams) > 1:
        d = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
        d = d[np.triu_indices(len(cams), 1)]
        print(f"camera spacing: {d.min():.3f} .. {d.max():.3f} m")
    if args.out is not None and not args.no_png:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        stem = Path(args.file).name.split(".")[0] or "calibration"
        png = out / f"{stem}_rig.png"
        if not cv2.imwrite(str(png), draw_rig(cams, title=Path(args.file).name)):
            raise InputError("cannot write the picture", path=png, fix="check the folder")
        print(f"wrote {png}")
    return 0


def run_convert(args) -> int:
    cams = _read(args.input, args)[1]
    written = write_calibration(cams, args.out, args.to)
    for path in written:
        print(f"wrote {path} ({len(cams)} cameras)")
    return 0
