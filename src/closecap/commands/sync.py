"""``closecap sync``: time offsets of the views from the people's 2D motion.

Examples::

    closecap sync --videos videos/ --calib Calib.toml --out offsets.json
    closecap sync --keypoints out/keypoints2d --fps 60 --out offsets.json     # no calibration
    closecap run --videos videos/ --calib Calib.toml --offsets offsets.json --out out/

``offsets.json`` is ``{"reference": VIEW, "offsets": {VIEW: FRAMES, ...}}``: frame k of view
v shows the instant of frame k - offsets[v] of the reference view (with other frame rates,
(k - offsets[v]) / fps_v seconds after the reference's frame 0).
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path

from closecap import detect as detect_pkg  # detector chosen at call time (tests swap it)
from closecap.calib import read_calibration
from closecap.calib.sync import synchronise
from closecap.commands.calibrate import match_views, one_blas_thread
from closecap.detect.runner import detect_views
from closecap.errors import InputError
from closecap.io.frames import find_view_paths, open_views
from closecap.pipeline.sync import keypoint_views, motion_of, write_offsets


def register(sub) -> None:
    p = sub.add_parser(
        "sync",
        help="time offsets of the views from the people's motion (no sync trigger needed)",
        description="Find each view's time offset from the people's 2D motion: with a "
        "calibration the offset that minimises the epipolar error of the people seen in "
        "two views, without one the cross-correlation of keypoint speeds; whole and "
        "sub-frame offsets, each view at its own frame rate.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--videos", metavar="DIR", help="a folder with one video per camera")
    src.add_argument(
        "--keypoints",
        metavar="DIR",
        help="2D keypoints, one OpenPose JSON folder per camera (e.g. from closecap detect)",
    )
    p.add_argument("--calib", metavar="FILE", help="calibration (epipolar method; recommended)")
    p.add_argument("--out", required=True, metavar="FILE", help="offsets file to write (.json)")
    p.add_argument(
        "--fps",
        metavar="FPS",
        help="frame rate of --keypoints: one for all views or one per view, comma-separated "
        "(default 30; videos carry their own)",
    )
    p.add_argument("--reference", metavar="VIEW", help="the view with offset 0 (default: first)")
    p.add_argument(
        "--max-offset",
        type=float,
        metavar="FRAMES",
        help="largest offset searched, in frames of the reference (default: any leaving a "
        "third of the frames in common)",
    )
    p.add_argument("--whole-frames", action="store_true", help="whole-frame offsets only")
    p.add_argument(
        "--detections",
        metavar="DIR",
        help="with --videos, keep the detected keypoints here (reused by a rerun)",
    )
    p.set_defaults(func=main)


def _fps_list(text: str | None, n: int) -> list[float]:
    if text is None:
        return [30.0] * n
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    if len(vals) == 1:
        vals = vals * n
    if len(vals) != n or any(not 0 < v <= 10000 for v in vals):
        raise InputError(
            f"bad --fps {text!r} for {n} views",
            fix="give one frame rate, e.g. --fps 60, or one per view, e.g. --fps 60,30,60",
        )
    return vals


def _video_views(args, stack) -> tuple[list[str], list, list[float]]:
    """Detect every frame of each video (views may differ in length): names, frames, fps."""
    root = Path(args.videos)
    if not root.is_dir():
        raise InputError("video folder not found", path=root, fix="check the path")
    names, paths = find_view_paths(root)
    fps = []
    for n, path in zip(names, paths, strict=True):
        with open_views([path], [n]) as r:
            fps.append(float(r.fps or 30.0))
    out = (
        Path(args.detections)
        if args.detections
        else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="closecap-sync-")))
    )
    detector = detect_pkg.create_detector("onnx", None, detect_pkg.DetectConfig())
    print(f"detecting people in {len(paths)} views (keypoints in {out}) ...")
    for n, path in zip(names, paths, strict=True):
        detect_views([path], detector, out, names=[n], progress=False)
    names, frames = keypoint_views(out, names)
    return names, frames, fps


def main(args) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise InputError("the offsets file must be .json", path=out, fix="e.g. --out offsets.json")
    if args.max_offset is not None and args.max_offset <= 0:
        raise InputError("--max-offset must be positive", fix="e.g. --max-offset 60")
    if args.videos and args.fps:
        raise InputError("--fps is for --keypoints: videos carry their frame rate", fix="drop it")
    with contextlib.ExitStack() as stack:
        if args.videos:
            names, frames, fps = _video_views(args, stack)
        else:
            root = Path(args.keypoints)
            if not root.exists():
                raise InputError("keypoint folder not found", path=root, fix="check the path")
            names, frames = keypoint_views(root)
            fps = _fps_list(args.fps, len(names))
    views = [motion_of(n, f, r) for n, f, r in zip(names, frames, fps, strict=True)]
    cams = None
    if args.calib:
        cams = match_views(names, read_calibration(args.calib), args.calib)
    ref = 0
    if args.reference:
        if args.reference not in names:
            raise InputError(
                f"--reference {args.reference} is not a view (views: {', '.join(names)})",
                fix="give one of the views",
            )
        ref = names.index(args.reference)
    t0 = time.perf_counter()
    with one_blas_thread():
        res = synchronise(
            views, cams, reference=ref, max_offset=args.max_offset, subframe=not args.whole_frames
        )
    dt = time.perf_counter() - t0
    doc = res.as_json()
    write_offsets(out, doc)
    how = "epipolar error" if res.method == "epipolar" else "keypoint speeds"
    print(f"{len(names)} views synchronised from the {how} in {dt:.1f} s")
    print("view      offset [frames]  [s]       fps    frames  worst pair residual [frames]")
    for v, n in enumerate(names):
        o = res.offsets[v]
        print(
            f"{n:9} {o:+14.2f}  {o / views[v].fps:+8.3f}  {views[v].fps:6.2f}  "
            f"{views[v].num_frames:6d}  {res.residual[v]:.2f}"
        )
    print(f"wrote {out} (reference {doc['reference']})")
    return 0
