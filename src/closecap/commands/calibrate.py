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
import contextlib
import logging
import os
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from closecap import detect as detect_pkg  # detector chosen at call time (tests swap it)
from closecap.body import load_body_model
from closecap.calib import format_for_output, read_calibration, write_calibration
from closecap.calib.intrinsics import IntrinsicsResult, calibrate_views, parse_board
from closecap.calib.selfcal import (
    Observations,
    default_threshold,
    refine_calibration,
    self_calibrate,
)
from closecap.calib.worldframe import LIMBS, BodyProportions, to_world
from closecap.cameras import Camera
from closecap.commands.detect import _input_views
from closecap.commands.options import frame_range
from closecap.detect.runner import detect_views
from closecap.errors import CalibrationError, CloseCapError, InputError
from closecap.io.atomic import atomic_write_bytes
from closecap.io.frames import IMAGE_SUFFIXES
from closecap.io.keypoints import read_keypoints_dir
from closecap.io.naming import natural_sorted
from closecap.runtime import one_blas_thread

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

    e = sub.add_parser(
        "extrinsics",
        help="camera poses from the people moving in the scene (no board)",
        description="Find the same people across views without a calibration, place the "
        "cameras from them and adjust everything in one bundle adjustment; the world "
        "frame has the floor at z = 0 (z up), the origin under the people, metres.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    _people_input(e)
    e.add_argument(
        "--intrinsics",
        required=True,
        metavar="FILE",
        help="calibration file with the intrinsics of every camera (e.g. from "
        "'closecap calib intrinsics'; its poses are ignored)",
    )
    e.add_argument(
        "--person-height",
        metavar="M",
        default=None,
        type=_heights,
        help="the people's height in metres: one for everyone, or comma-separated, one "
        "per person (default: the body model's mean height)",
    )
    e.add_argument(
        "--refine-intrinsics",
        action="store_true",
        help="also adjust each camera's focal length and k1, k2",
    )
    e.add_argument(
        "--drop-unmatched",
        action="store_true",
        help="leave out, with a warning, a camera that shares no people with the others "
        "(default: an error)",
    )
    e.set_defaults(func=run_extrinsics)

    r = sub.add_parser(
        "refine",
        help="adjust an existing calibration to the people in new videos or keypoints",
        description="The bundle adjustment of 'extrinsics' started from an existing "
        "calibration (a camera that moved a little, a calibration from another day); "
        "reports what changed per camera. The world frame of the input is kept.",
    )
    r.add_argument("--calib", required=True, metavar="FILE", help="the calibration to refine")
    _people_input(r)
    r.add_argument(
        "--refine-intrinsics",
        action="store_true",
        help="also adjust each camera's focal length and k1, k2",
    )
    r.set_defaults(func=run_refine)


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


def _people_input(p) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--videos", metavar="DIR", help="a folder with one video per camera")
    src.add_argument("--images", metavar="DIR", help="a folder with one image folder per camera")
    src.add_argument(
        "--keypoints",
        metavar="DIR",
        help="2D keypoints, one OpenPose JSON folder per camera (e.g. from closecap detect)",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="calibration file to write")
    p.add_argument(
        "--frames", metavar="A:B", default=None, help="only frames A <= i < B (default: all)"
    )
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        metavar="PX",
        help="epipolar / reprojection inlier threshold in pixels (default: 1.2 %% of the "
        "image diagonal)",
    )
    p.add_argument(
        "--detections",
        metavar="DIR",
        default=None,
        help="with --videos/--images, keep the detected keypoints here (reused by a rerun)",
    )


def _heights(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        vals = []
    if not vals or any(not 0.5 < v < 2.8 for v in vals):
        raise argparse.ArgumentTypeError(
            f"expected heights in metres such as 1.75 or 1.80,1.62, got {text!r}"
        )
    return vals


def match_views(views: Sequence[str], cams: Sequence[Camera], path) -> list[Camera]:
    """The camera of each view name (exact name, then case and separators ignored, then
    the same number); raises CalibrationError naming views without a camera."""
    by_name = {c.name: c for c in cams}

    def norm(x: str) -> str:
        return "".join(ch for ch in x.lower() if ch.isalnum())

    def number(x: str) -> str:
        digits = "".join(ch if ch.isdigit() else " " for ch in x).split()
        return str(int(digits[-1])) if digits else ""

    out, missing = [], []
    for v in views:
        cam = by_name.get(v)
        for key in (norm, number):
            if cam is not None:
                break
            hits = [c for c in cams if key(c.name) and key(c.name) == key(v)]
            cam = hits[0] if len(hits) == 1 else None
        if cam is None:
            missing.append(v)
        else:
            out.append(cam)
    if missing:
        raise CalibrationError(
            f"no camera for view(s) {', '.join(missing)} "
            f"(cameras in the file: {', '.join(c.name for c in cams)})",
            path=path,
            fix="calibrate their intrinsics first (closecap calib intrinsics) or name the "
            "video / keypoint folders after the cameras",
        )
    if len({c.name for c in out}) != len(out):
        raise CalibrationError(
            "two views match the same camera", path=path, fix="name each view after its camera"
        )
    return out


def _keypoint_folder(args, stack) -> Path:
    """The keypoint folder: --keypoints, or detections of --videos/--images."""
    if args.keypoints:
        return Path(args.keypoints)

    out = (
        Path(args.detections)
        if args.detections
        else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="closecap-kp-")))
    )
    ns = argparse.Namespace(videos=[args.videos] if args.videos else None, images=args.images)
    names, paths = _input_views(ns)
    detector = detect_pkg.create_detector("onnx", None, detect_pkg.DetectConfig())
    frames = frame_range(args.frames)
    print(f"detecting people in {len(paths)} views (keypoints in {out}) ...")
    detect_views(paths, detector, out, names=names, progress=False, frames=frames)
    return out


def load_observations(root: Path, frames: range | None):
    """Keypoints of a folder as :class:`~closecap.calib.selfcal.Observations`, all
    views (natural order) and the frames asked for."""

    src = read_keypoints_dir(root, allow_uneven=True)
    F = len(src)
    idx = list(range(F)) if frames is None else [f for f in frames if f < F]
    if frames is not None and not idx:
        raise InputError(
            f"--frames {frames.start}:{frames.stop} is past the {F} frames here",
            path=root,
            fix=f"give a range within 0:{F}",
        )
    dets = [src[f] for f in idx]
    V = len(src.view_names)
    P = max([len(v) for d in dets for v in d.views] + [1])
    K = max([p.keypoints.shape[0] for d in dets for v in d.views for p in v] + [17])
    xy = np.zeros((V, len(idx), P, K, 2))
    conf = np.zeros((V, len(idx), P, K))
    for f, d in enumerate(dets):
        for v, people in enumerate(d.views):
            for p, person in enumerate(people):
                kp = np.nan_to_num(person.keypoints)
                xy[v, f, p, : len(kp)] = kp[:, :2]
                conf[v, f, p, : len(kp)] = np.clip(kp[:, 2], 0, 1)
    return Observations(tuple(src.view_names), xy, conf)


def body_proportions():
    """Limb-length and ankle-height ratios of the default body model (its rest pose)."""

    model = load_body_model("default")
    kp = model.keypoints(*model.zero_params(1))[0]
    rest = model.rest_mesh()
    up = {"x": 0, "y": 1, "z": 2}.get(getattr(model, "up_axis", "z"), 2)
    height = float(np.ptp(rest[:, up]))
    limbs = tuple((a, b, float(np.linalg.norm(kp[a] - kp[b]) / height)) for a, b in LIMBS)
    ankle = float((0.5 * (kp[15, up] + kp[16, up]) - rest[:, up].min()) / height)
    return BodyProportions(height, limbs, ankle)


def _threshold(args, cams) -> float:
    if args.threshold is not None:
        if args.threshold <= 0:
            raise InputError("--threshold must be positive", fix="e.g. --threshold 25")
        return args.threshold
    return default_threshold(cams)


def rig_report(cams, bundle, views) -> str:
    """Per camera: centre, viewing direction, median / 90th percentile reprojection."""
    lines = [
        "camera  centre x y z [m]          viewing direction      reprojection median/p90 [px]"
    ]
    vid = np.asarray(views)
    for k, c in enumerate(cams):
        e = bundle.errors_after[vid == k]
        med = f"{np.median(e):.1f} / {np.percentile(e, 90):.1f}" if e.size else "-"
        pos = " ".join(f"{v:7.3f}" for v in c.center)
        d = " ".join(f"{v:6.3f}" for v in c.viewing_direction)
        lines.append(f"{c.name:7} {pos}   {d}   {med}")
    return "\n".join(lines)


def run_extrinsics(args) -> int:
    out = Path(args.out)
    format_for_output(out)
    intr = read_calibration(args.intrinsics)
    with contextlib.ExitStack() as stack:
        root = _keypoint_folder(args, stack)
        frames = None if (args.videos or args.images) else frame_range(args.frames)
        obs = load_observations(root, frames)
    cams = match_views(obs.names, intr, args.intrinsics)
    body = body_proportions()
    t0 = time.perf_counter()
    with one_blas_thread():
        res = self_calibrate(
            cams,
            obs,
            thr_px=_threshold(args, cams),
            refine_intrinsics=args.refine_intrinsics,
            drop_unmatched=args.drop_unmatched,
        )
    world, _, frame = to_world(
        res.cameras, res.points, body, args.person_height, support=res.support
    )
    written = write_calibration_atomic(world, out)
    F = obs.conf.shape[1]
    print(
        f"{len(world)} cameras from {F} frames in {time.perf_counter() - t0:.1f} s; "
        f"{frame.scale_from}"
    )
    if frame.heights:
        print("people's heights: " + ", ".join(f"{h:.2f} m" for h in frame.heights[:6]))
    print(rig_report(world, res.bundle, res.bundle.view))
    print(f"wrote {', '.join(map(str, written))}")
    return 0


def run_refine(args) -> int:
    out = Path(args.out)
    format_for_output(out)
    calib = read_calibration(args.calib)
    with contextlib.ExitStack() as stack:
        root = _keypoint_folder(args, stack)
        frames = None if (args.videos or args.images) else frame_range(args.frames)
        obs = load_observations(root, frames)
    cams = match_views(obs.names, calib, args.calib)
    t0 = time.perf_counter()
    with one_blas_thread():
        res = refine_calibration(
            cams, obs, thr_px=_threshold(args, cams), refine_intrinsics=args.refine_intrinsics
        )
    written = write_calibration_atomic(list(res.cameras), out)
    print(f"refined {len(cams)} cameras in {time.perf_counter() - t0:.1f} s")
    print(
        "camera  centre shift [cm]  rotation [deg]  focal [%]  "
        "reprojection median before -> after [px]"
    )
    before, after, vid = res.bundle.errors_before, res.bundle.errors_after, res.bundle.view
    for k, (old, new) in enumerate(zip(cams, res.cameras, strict=True)):
        shift = 100 * float(np.linalg.norm(new.center - old.center))
        cosang = (np.trace(new.R @ old.R.T) - 1) / 2
        ang = float(np.degrees(np.arccos(np.clip(cosang, -1, 1))))
        focal = 100 * (new.K[0, 0] / old.K[0, 0] - 1)
        sel = vid == k
        b = f"{np.median(before[sel]):.1f}" if sel.any() else "-"
        a = f"{np.median(after[sel]):.1f}" if sel.any() else "-"
        print(f"{new.name:7} {shift:17.1f}  {ang:14.2f}  {focal:9.2f}  {b} -> {a}")
    print(f"wrote {', '.join(map(str, written))}")
    return 0
