"""``closecap run``: the whole job from videos/images/keypoints and a calibration."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from closecap.errors import CloseCapError, InputError
from closecap.pipeline.config import (
    STAGES,
    DetectOptions,
    ExportOptions,
    RunConfig,
    apply_fit_section,
    apply_section,
    check_input_section,
    read_toml,
)


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="detect, track, fit and export: the whole capture job",
        description="Run the capture job into --out. Rerunning the same command resumes: "
        "finished frames are kept. Settings may also come from --config FILE.toml "
        "(see examples/config.toml); options given here override the file.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    src = p.add_argument_group("input (one of --videos, --images, --keypoints)")
    src.add_argument(
        "--videos",
        nargs="+",
        type=Path,
        help="a folder with one video per camera, or one video file per camera",
    )
    src.add_argument(
        "--images",
        nargs="+",
        type=Path,
        help="a folder with one image folder per camera, or one folder per camera",
    )
    src.add_argument(
        "--keypoints",
        type=Path,
        help="2D keypoints: a folder with one OpenPose JSON folder per camera "
        "(skips detection; --videos/--images then only feed the overlays)",
    )
    p.add_argument("--calib", type=Path, help="calibration file (any supported format)")
    p.add_argument("--out", type=Path, help="output folder")
    p.add_argument(
        "--model",
        default=None,
        help="body model: 'default' (embedded, open) or an SMPL .pkl/.npz file",
    )
    p.add_argument("--config", type=Path, help="TOML file with the same settings")
    p.add_argument(
        "--from",
        dest="from_stage",
        choices=STAGES,
        help="recompute from this stage on (earlier stages are read back)",
    )
    p.add_argument("--until", dest="until_stage", choices=STAGES, help="stop after this stage")
    p.add_argument("--frames", help="frame range START:STOP (STOP exclusive)")
    p.add_argument(
        "--track-mode",
        choices=("geometric", "paper", "temporal", "none"),
        help="association method (default geometric)",
    )
    p.add_argument(
        "--fit-mode",
        choices=("default", "paper"),
        help="fitting energy/schedule (default: beyond-the-paper default)",
    )
    p.add_argument(
        "--person-height",
        metavar="HEIGHTS",
        help="standing heights in metres the fitted shapes keep: H0,H1,... for person ids "
        "0, 1, ... or ID:M pairs (e.g. 0:1.67,2:1.80)",
    )
    p.add_argument("--detector", help="detector weights (.pt/.onnx); default YOLO11n-pose")
    p.add_argument("--backend", choices=("onnx", "torch"), help="detector back-end")
    p.add_argument("--meshes", choices=("none", "obj", "ply"), help="write per-frame meshes")
    p.add_argument(
        "--overlays",
        choices=("none", "thumbs", "all"),
        help="mesh overlays on the images: a few per view, or every frame + video",
    )
    p.add_argument(
        "--allow-truncate",
        action="store_true",
        help="cut views of different lengths to the shortest instead of failing",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=main)


def _frames(text: str | None):
    if text is None:
        return None
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise InputError(f"bad --frames {text!r}", fix="write START:STOP, e.g. 0:100") from None
    if not 0 <= a < b:
        raise InputError(
            f"bad --frames {text!r}: START must be >= 0 and below STOP",
            fix="write START:STOP, e.g. 0:100",
        )
    return (a, b)


def _person_heights(text: str) -> tuple[tuple[int, float], ...]:
    """``--person-height``: "1.67,1.80" (ids 0, 1, ...) or "0:1.67,2:1.80" -> pairs."""
    fix = "write heights in metres by person id, e.g. 1.67,1.80 or 0:1.67,1:1.80"
    out = []
    for i, item in enumerate(x.strip() for x in text.split(",")):
        try:
            pid, h = item.split(":") if ":" in item else (i, item)
            pair = (int(pid), float(h))
        except ValueError:
            raise InputError(f"bad --person-height {text!r}", fix=fix) from None
        if not 0.5 <= pair[1] <= 2.6 or pair[0] < 0:
            raise InputError(f"bad --person-height {item!r}: not a person's height", fix=fix)
        out.append(pair)
    if len({p for p, _ in out}) != len(out):
        raise InputError(f"bad --person-height {text!r}: a person twice", fix=fix)
    return tuple(sorted(out))


def _as_tuple(v) -> tuple:
    return tuple(v) if isinstance(v, (list, tuple)) else (v,)


def build_config(args) -> RunConfig:
    """RunConfig from the TOML file (if any) and the command line (which wins)."""
    from closecap.fit.config import FitConfig
    from closecap.track.config import TrackConfig

    doc = read_toml(args.config) if args.config else {}
    cfg_path = args.config or "<command line>"
    known = {"input", "detect", "track", "fit", "export"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise InputError(
            f"unknown section(s) {', '.join(unknown)}",
            path=cfg_path,
            fix=f"sections are {', '.join(sorted(known))}",
        )
    inp = check_input_section(doc.get("input", {}), cfg_path)
    base = Path(args.config).parent if args.config else Path(".")

    def pick(name, cast=None):
        v = getattr(args, name, None)
        if v is None and name in inp:
            v = inp.pop(name)
            if cast is Path:
                v = [base / x for x in v] if isinstance(v, list) else base / v
        else:
            inp.pop(name, None)
        return v

    videos, images, keypoints = pick("videos", Path), pick("images", Path), pick("keypoints", Path)
    calib, out, model = pick("calib", Path), pick("out", Path), pick("model")
    frames = None
    if args.frames:
        frames = _frames(args.frames)
    elif "frames" in inp:
        value = inp.pop("frames")
        if not (isinstance(value, list) and len(value) == 2):
            raise InputError(
                "[input] frames must be [START, STOP]",
                path=cfg_path,
                fix="write e.g. frames = [0, 100]",
            )
        frames = _frames(f"{value[0]}:{value[1]}")
    allow_truncate = args.allow_truncate or bool(inp.pop("allow_truncate", False))
    if inp:
        raise InputError(
            f"unknown key(s) {', '.join(sorted(inp))} in [input]",
            path=cfg_path,
            fix="valid keys: videos, images, keypoints, calib, out, model, frames, allow_truncate",
        )
    detect = apply_section(DetectOptions(), doc.get("detect", {}), cfg_path, "detect")
    if args.detector:
        detect = dataclasses.replace(detect, weights=args.detector)
    if args.backend:
        detect = dataclasses.replace(detect, backend=args.backend)
    track_doc = dict(doc.get("track", {}))
    if args.track_mode:
        track_doc["mode"] = args.track_mode
    track = apply_section(TrackConfig(), track_doc, cfg_path, "track")
    fit_doc = dict(doc.get("fit", {}))
    fit_mode = args.fit_mode or fit_doc.pop("mode", "default")
    try:
        fit_base = FitConfig.for_mode(fit_mode)
    except CloseCapError as err:  # a [fit] mode the file names
        raise InputError(f"[fit] {err}", path=cfg_path) from None
    fit = apply_fit_section(fit_base, fit_doc, cfg_path)
    if getattr(args, "person_height", None):
        fit = fit.updated(person_heights=_person_heights(args.person_height))
    export = apply_section(ExportOptions(), doc.get("export", {}), cfg_path, "export")
    if args.meshes:
        export = dataclasses.replace(export, meshes=args.meshes)
    if args.overlays:
        export = dataclasses.replace(export, overlays=args.overlays)
    if calib is None or out is None:
        raise InputError("--calib and --out are required", fix="see closecap run --help")
    if not (videos or images or keypoints):
        raise InputError("no input given", fix="give --videos, --images or --keypoints")
    if videos and images:
        raise InputError("give --videos or --images, not both", fix="pick one")
    return RunConfig(
        out=Path(out),
        calib=Path(calib),
        videos=_as_tuple(videos) if videos else (),
        images=_as_tuple(images) if images else (),
        keypoints=Path(keypoints) if keypoints else None,
        model=str(model or "default"),
        from_stage=args.from_stage or "detect",
        until_stage=args.until_stage or "export",
        redo=args.from_stage is not None,
        frames=frames,
        allow_truncate=allow_truncate,
        detect=detect,
        track=track,
        fit=fit,
        export=export,
    )


def main(args) -> int:
    from closecap.pipeline.run import run_pipeline
    from closecap.viz.report import timing_table_text

    cfg = build_config(args)
    result = run_pipeline(cfg, progress=not args.no_progress and sys.stderr.isatty())
    print(f"frames: {result.num_frames}   people: {', '.join(map(str, result.people)) or 'none'}")
    print(timing_table_text(result.timings))
    for name, path in sorted(result.outputs.items()):
        print(f"{name:>8}: {path}")
    if result.report is not None:
        print(f"report: {result.report}")
        print(f"view it: closecap view {cfg.out}")
    return 0
