"""``closecap calib intrinsics|extrinsics|refine``: calibrate your own cameras.

Examples::

    closecap calib intrinsics --images calibration/intrinsics --board checkerboard:4x7:60 \\
        --out out/intrinsics.toml                       # one sub-folder of images per camera
    closecap calib intrinsics --video cam01_board.mp4 --board checkerboard:9x6:25 \\
        --camera cam01 --out out/intrinsics.toml        # adds / replaces cam01 in the file
    closecap calib extrinsics --keypoints out/keypoints --intrinsics out/intrinsics.toml \\
        --out out/Calib.toml --person-height 1.75
    closecap calib extrinsics --videos videos/ --intrinsics out/intrinsics.toml --out out/Calib.toml
    closecap calib refine --calib Calib.toml --keypoints out/keypoints --out out/Calib_refined.toml

Calibration files are written in the format given by the name (``.toml``: Pose2Sim;
a folder or ``intri.yml``: EasyMocap), atomically: an error leaves no partial file.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from closecap.calib import format_for_output, read_calibration, write_calibration
from closecap.calib.intrinsics import IntrinsicsResult, calibrate_views, parse_board
from closecap.cameras import Camera
from closecap.errors import CalibrationError, CloseCapError, InputError
from closecap.io.atomic import atomic_write_bytes
from closecap.io.frames import IMAGE_SUFFIXES
from closecap.io.naming import natural_sorted

log = logging.getLogger(__name__)

# At most this many frames of a board video are searched for the board.
_VIDEO_CANDIDATES = 120


def add_calibrate_commands(sub) -> None:
    """Add ``intrinsics``, ``extrinsics`` and ``refine`` to the ``calib`` sub-parsers."""
    i = sub.add_parser(
        "intrinsics",
        help="intrinsics (focal, centre, distortion) from images or a video of a board",
        description="Find a checkerboard or ChArUco board in images or a video of each camera "
        "and fit its intrinsics (pinhole k1 k2 p1 p2 k3, or fisheye); prints the RMS "
        "reprojection error per camera and every image left out, with the reason.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    src = i.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--images",
        metavar="DIR",
        help="a folder of board images (one camera), or one sub-folder per camera",
    )
    src.add_argument("--video", metavar="FILE", help="a video of the board (one camera)")
    i.add_argument(
        "--board",
        required=True,
        type=_board,
        metavar="SPEC",
        help="checkerboard:COLSxROWS:SQUARE_MM (INNER corners, e.g. checkerboard:4x7:60) or "
        "charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT] (squares)",
    )
    i.add_argument(
        "--camera",
        metavar="NAME",
        default=None,
        help="camera name (one camera; default: the folder or video name); with one "
        "sub-folder per camera, comma-separated names to keep",
    )
    i.add_argument("--model", choices=("pinhole", "fisheye"), default="pinhole")
    i.add_argument(
        "--max-views",
        type=int,
        default=40,
        metavar="N",
        help="at most N board views per camera, chosen for coverage of the image (default 40)",
    )
    i.add_argument(
        "--out",
        required=True,
        metavar="FILE",
        help="calibration file (.toml, or a folder / intri.yml); cameras already in it "
        "are kept, those calibrated now replaced",
    )
    i.set_defaults(func=run_intrinsics)


def _board(text: str):
    try:
        return parse_board(text)
    except InputError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def write_calibration_atomic(cams: Sequence[Camera], out: str | Path) -> list[Path]:
    """Write cameras to ``out`` (format from its name) so that an interrupted or failed
    write leaves the previous files untouched. Returns the files written."""
    out = Path(out)
    format_for_output(out)  # fails early on a name with no format
    as_folder = out.suffix == "" or out.is_dir()
    dest_root = out if as_folder else out.parent
    dest_root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".tmp-calib-", dir=dest_root) as tmp:
        tmp_out = Path(tmp) if as_folder else Path(tmp) / out.name
        written = write_calibration(cams, tmp_out, format_for_output(out))
        final = []
        for path in written:
            dest = dest_root / Path(path).relative_to(tmp)
            atomic_write_bytes(dest, Path(path).read_bytes())
            final.append(dest)
    return final


def _strip_common(names: list[str]) -> list[str]:
    """Folder names minus their common prefix and suffix cut at a separator
    (``int_cam01_img`` .. ``int_cam04_img`` -> ``cam01`` .. ``cam04``)."""
    if len(names) < 2:
        return names
    pre = os.path.commonprefix(names)
    suf = os.path.commonprefix([n[::-1] for n in names])[::-1]
    cut = max((pre.rfind(c) for c in "_-. "), default=-1) + 1
    end = max((suf.find(c) for c in "_-. " if c in suf), default=-1)
    tail = len(suf) - end if end >= 0 and suf else 0
    short = [n[cut : len(n) - tail if tail else None] for n in names]
    return short if all(short) and len(set(short)) == len(short) else names


def _images(folder: Path) -> list[Path]:
    return natural_sorted(
        [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES],
        key=lambda p: p.name,
    )


def _read_images(files: list[Path]) -> Iterator[tuple[str, np.ndarray]]:
    for f in files:
        img = cv2.imread(str(f))
        if img is None:
            raise InputError("cannot read this image", path=f, fix="remove or replace the file")
        yield f.name, img


def _read_video(path: Path) -> Iterator[tuple[str, np.ndarray]]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError("cannot open the video", path=path, fix="check the file and its codec")
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        step = max(1, n // _VIDEO_CANDIDATES) if n > 0 else 1
        index = 0
        while True:
            ok = cap.grab()
            if not ok:
                break
            if index % step == 0:
                ok, img = cap.retrieve()
                if ok:
                    yield f"frame {index}", img
            index += 1
    finally:
        cap.release()


def _camera_sources(args) -> list[tuple[str, Path, object]]:
    """(name, source path, iterator of (label, image)) per camera."""
    if args.video:
        path = Path(args.video)
        if not path.is_file():
            raise InputError("video not found", path=path, fix="check the path")
        return [(args.camera or path.stem, path, _read_video(path))]
    root = Path(args.images)
    if not root.is_dir():
        raise InputError("image folder not found", path=root, fix="check the path")
    own = _images(root)
    if own:
        return [(args.camera or root.name, root, _read_images(own))]
    folders = natural_sorted(
        [p for p in root.iterdir() if p.is_dir() and _images(p)], key=lambda p: p.name
    )
    if not folders:
        raise InputError(
            "no images found",
            path=root,
            fix="give a folder of board images, or one sub-folder of images per camera",
        )
    names = _strip_common([p.name for p in folders])
    pairs = list(zip(names, folders, strict=True))
    if args.camera:
        wanted = [c.strip() for c in args.camera.split(",") if c.strip()]
        missing = [w for w in wanted if w not in names]
        if missing:
            raise InputError(
                f"no folder for camera(s) {', '.join(missing)}",
                path=root,
                fix=f"the camera folders here are: {', '.join(names)}",
            )
        pairs = [p for p in pairs if p[0] in wanted]
    return [(n, f, _read_images(_images(f))) for n, f in pairs]


def _existing(out: Path) -> list[Camera]:
    if not (out.is_file() or (out.is_dir() and any(out.iterdir()))):
        return []
    try:
        return read_calibration(out)
    except CloseCapError as err:
        raise InputError(
            f"the output exists and is not a calibration ({err})",
            path=out,
            fix="choose a new --out, or remove the file",
        ) from None


def intrinsics_report(res: IntrinsicsResult) -> str:
    """Lines about one camera's intrinsic calibration."""
    c = res.camera
    K = c.K
    lines = [
        f"{c.name}: RMS {res.rms:.3f} px over {len(res.view_rms)} views; "
        f"fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} cx {K[0, 2]:.1f} cy {K[1, 2]:.1f} px; "
        f"{c.model} distortion " + " ".join(f"{v:.4g}" for v in c.dist)
    ]
    for label, reason in res.rejected:
        lines.append(f"  left out {label}: {reason}")
    return "\n".join(lines)


def run_intrinsics(args) -> int:
    out = Path(args.out)
    format_for_output(out)
    if args.max_views < 3:
        raise InputError(f"--max-views must be >= 3, got {args.max_views}", fix="e.g. 40")
    previous = _existing(out)
    results = []
    for name, path, images in _camera_sources(args):
        res = calibrate_views(
            images, args.board, name, args.model, max_views=args.max_views, source=str(path)
        )
        print(intrinsics_report(res))
        results.append(res)
    new = {r.camera.name: r.camera for r in results}
    size = {(c.width, c.height) for c in new.values()}
    cams = [new.pop(c.name) if c.name in new else c for c in previous] + list(new.values())
    if not cams:
        raise CalibrationError("no camera calibrated", fix="check the input")
    written = write_calibration_atomic(cams, out)
    kept = len(cams) - len(results)
    extra = f" ({kept} kept from the existing file)" if kept else ""
    worst = max(r.rms for r in results)
    print(
        f"wrote {', '.join(map(str, written))}: {len(cams)} cameras{extra}; worst RMS "
        f"{worst:.3f} px; image size {', '.join(f'{w}x{h}' for w, h in sorted(size))}"
    )
    return 0
