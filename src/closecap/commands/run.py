"""``closecap run``: the whole job from videos/images/keypoints and a calibration."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from closecap.commands.detect import add_stream_options, stream_options
from closecap.commands.options import frame_range
from closecap.detect.weights import PRECISIONS
from closecap.errors import CloseCapError, InputError
from closecap.fit.config import FitConfig
from closecap.pipeline.chunks import CHUNK_FRAMES, CHUNK_OVERLAP
from closecap.pipeline.config import (
    STAGES,
    CalibOptions,
    DetectOptions,
    ExportOptions,
    RunConfig,
    SilhouetteOptions,
    apply_fit_section,
    apply_section,
    check_input_section,
    read_toml,
)
from closecap.pipeline.distributed import run_distributed
from closecap.pipeline.inputs import run_fps
from closecap.pipeline.people import parse_ids, parse_merges
from closecap.pipeline.recording import write_run_recording
from closecap.pipeline.run import run_pipeline
from closecap.pipeline.timing import process_start
from closecap.track.config import TrackConfig
from closecap.viz.report import timing_table_text
from closecap.viz.rerun import check_rerun_path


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
    p.add_argument(
        "--frames",
        help="frame numbers START:STOP (STOP exclusive); outputs keep these numbers",
    )
    p.add_argument(
        "--cameras",
        nargs="+",
        metavar="NAME",
        help="use only these cameras of the calibration (e.g. 5 of Panoptic's 31 HD cameras)",
    )
    p.add_argument(
        "--fps",
        type=float,
        help="frame rate of image or keypoint input, for the exports (default 30; "
        "videos carry their own)",
    )
    p.add_argument(
        "--offsets",
        metavar="FILE|auto",
        help="time offsets of the views: an offsets.json from 'closecap sync', or auto "
        "(synchronised from the detections first); default: the views are synchronised",
    )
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
    p.add_argument(
        "--detector-precision",
        metavar="fp32|int8",
        help="onnx detector graph: fp32 (default) or int8 (quantized; docs/detection.md)",
    )
    add_stream_options(p)
    p.add_argument("--meshes", choices=("none", "obj", "ply"), help="write per-frame meshes")
    p.add_argument(
        "--rerun",
        type=Path,
        metavar="FILE.rrd",
        help="also write a Rerun recording (cameras, images, 2D keypoints, 3D skeletons and "
        "meshes over time; needs the rerun extra)",
    )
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
    p.add_argument(
        "--refine-calib",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="refine the cameras' extrinsics on the tracked people's keypoints before the "
        "fit (default; kept where it pays; also [calib] refine in --config; writes "
        "calibration_refined.*); --no-refine-calib uses the calibration as given",
    )
    p.add_argument(
        "--refine-focal",
        action="store_true",
        help="with --refine-calib: also refine each camera's focal length and k1, k2",
    )
    p.add_argument(
        "--silhouettes",
        choices=("off", "auto", "shape", "report"),
        help="foreground masks refine the sequence shape, or only feed the report; auto "
        "(default): refine with --masks/--background, report with the model's/take's masks",
    )
    p.add_argument("--masks", type=Path, help="user masks DIR/<view>/<frame:06d>.png")
    p.add_argument("--background", type=Path, help="frames without people DIR/<view>.png")
    p.add_argument("--write-masks", action="store_true", help="write masks/<view>/*.png")
    p.add_argument(
        "--limb-silhouettes",
        type=float,
        metavar="W",
        help="pull every frame's shins, feet, forearms and hands onto the masks at weight W "
        "(1 = a view's limb outline weighs as 23 keypoints; 0 = off, the default)",
    )
    p.add_argument(
        "--mask-source",
        choices=("auto", "segment", "take"),
        help="masks without --masks/--background: the person-segmentation model "
        "(`closecap masks install`), the take's median background, or auto: the model "
        "where installed (default)",
    )
    tr = p.add_argument_group("tracking (also [track] in --config)")
    tr.add_argument(
        "--min-views", type=int, metavar="N", help="views a known person needs in a frame (2)"
    )
    tr.add_argument("--min-views-new", type=int, metavar="N", help="views a new person needs (3)")
    tr.add_argument(
        "--confirm-frames",
        type=int,
        metavar="N",
        help="frames a new person must be seen in before getting an identity (2)",
    )
    tr.add_argument(
        "--volume",
        type=float,
        nargs=6,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="capture volume in metres; people outside are left out (default: no limit)",
    )
    tr.add_argument(
        "--num-people",
        type=int,
        metavar="N",
        help="paper/temporal tracking: number of people (default: from the start frame)",
    )
    pe = p.add_argument_group(
        "people, chosen after the fit (also [export] in --config; --from export re-exports)"
    )
    pe.add_argument(
        "--keep-people", type=int, metavar="N", help="export the N people seen in most frames"
    )
    pe.add_argument("--drop-ids", metavar="ID,...", help="leave these people out, e.g. 3,5")
    pe.add_argument(
        "--merge-ids",
        metavar="FROM:INTO,...",
        help="one person under two ids: 4:1 makes person 4 part of person 1 (refused when "
        "both are seen in more than 2 frames and 10%% of the shorter one's)",
    )
    pe.add_argument("--export-ids", metavar="ID,...", help="export only these people, e.g. 0,1")
    dist = p.add_argument_group("distributed (on Ray, extra closecap[ray]; docs/distributed.md)")
    dist.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="run on N local worker processes (starts a local Ray instance; default: one "
        "process, no Ray)",
    )
    dist.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run on the Ray cluster at ADDRESS (host:port of its head, or auto)",
    )
    dist.add_argument(
        "--chunk-frames",
        type=int,
        default=CHUNK_FRAMES,
        metavar="N",
        help="frames per chunk (one task per chunk and stage; per view for detection)",
    )
    dist.add_argument(
        "--chunk-overlap",
        type=int,
        default=CHUNK_OVERLAP,
        metavar="N",
        help="frames before a chunk that its tracker and fitter warm up on",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=main)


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


def _checked_precision(detect: DetectOptions, path) -> DetectOptions:
    if detect.precision not in PRECISIONS:
        raise InputError(
            f"detector precision must be one of {', '.join(PRECISIONS)}, got {detect.precision!r}",
            path=path,
            fix='--detector-precision fp32 (or [detect] precision = "int8")',
        )
    return detect


def build_config(args, doc: dict | None = None, where: Path | None = None) -> RunConfig:
    """RunConfig from the TOML file (if any) and the command line (which wins).

    doc, where: settings already read (a take of ``closecap batch``: the run TOML's
    sections) and the file they come from (relative paths are relative to its folder)."""

    if doc is None:
        doc, where = (read_toml(args.config) if args.config else {}), args.config
    cfg_path = where or "<command line>"
    known = {"input", "calib", "detect", "track", "fit", "export"}
    unknown = sorted(set(doc) - known)
    if unknown:
        raise InputError(
            f"unknown section(s) {', '.join(unknown)}",
            path=cfg_path,
            fix=f"sections are {', '.join(sorted(known))}",
        )
    inp = check_input_section(doc.get("input", {}), cfg_path)
    base = Path(where).parent if where else Path(".")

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
        given = frame_range(args.frames)
        frames = None if given is None else (given.start, given.stop)
    elif "frames" in inp:
        value = inp.pop("frames")
        if not (isinstance(value, list) and len(value) == 2):
            raise InputError(
                "[input] frames must be [START, STOP]",
                path=cfg_path,
                fix="write e.g. frames = [0, 100]",
            )
        given = frame_range(f"{value[0]}:{value[1]}")
        frames = None if given is None else (given.start, given.stop)
    allow_truncate = args.allow_truncate or bool(inp.pop("allow_truncate", False))
    cameras = getattr(args, "cameras", None) or inp.pop("cameras", None) or ()
    inp.pop("cameras", None)
    fps = getattr(args, "fps", None)
    if fps is None:
        fps = inp.pop("fps", None)
    inp.pop("fps", None)
    if fps is not None and not 0 < fps <= 10000:
        raise InputError(f"bad --fps {fps:g}", fix="give the frame rate, e.g. --fps 30")
    if fps is not None and videos:
        raise InputError(
            "--fps is for image and keypoint input: videos carry their own frame rate",
            fix="leave --fps out",
        )
    if inp:
        raise InputError(
            f"unknown key(s) {', '.join(sorted(inp))} in [input]",
            path=cfg_path,
            fix="valid keys: videos, images, keypoints, calib, out, model, frames, "
            "allow_truncate, cameras, fps",
        )
    detect = apply_section(DetectOptions(), doc.get("detect", {}), cfg_path, "detect")
    if args.detector:
        detect = dataclasses.replace(detect, weights=args.detector)
    if args.backend:
        detect = dataclasses.replace(detect, backend=args.backend)
    if getattr(args, "detector_precision", None):
        detect = dataclasses.replace(detect, precision=args.detector_precision)
    detect = _checked_precision(detect, cfg_path)
    stream = stream_options(args, detect.stream())
    detect = dataclasses.replace(
        detect,
        every=stream.every,
        crops=stream.crops,
        crop_size=stream.crop_size,
        flip=stream.flip,
        windows=stream.windows,
        window_height=stream.window_height,
        window_margin=stream.window_margin,
        window_step=stream.window_step,
        keyframes=stream.keyframes,
        keyframe_move=stream.keyframe_move,
    )
    track_doc = dict(doc.get("track", {}))
    if args.track_mode:
        track_doc["mode"] = args.track_mode
    for key in ("min_views", "min_views_new", "confirm_frames", "num_people"):
        if getattr(args, key, None) is not None:
            track_doc[key] = getattr(args, key)
    if getattr(args, "volume", None) is not None:
        track_doc["volume"] = list(args.volume)
    track = apply_section(TrackConfig(), track_doc, cfg_path, "track")
    for key in ("confirm_frames", "num_people"):
        value = getattr(track, key)
        if value is not None and value < 1:
            raise InputError(
                f"{key.replace('_', '-')} must be at least 1, got {value}",
                path=cfg_path,
                fix=f"give --{key.replace('_', '-')} 1 or more",
            )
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
    export = _people_options(args, export)
    if calib is None or out is None:
        raise InputError("--calib and --out are required", fix="see closecap run --help")
    if not (videos or images or keypoints):
        raise InputError("no input given", fix="give --videos, --images or --keypoints")
    if videos and images:
        raise InputError("give --videos or --images, not both", fix="pick one")
    refine = apply_section(CalibOptions(), doc.get("calib", {}), cfg_path, "calib")
    if getattr(args, "refine_calib", None) is not None:
        refine = dataclasses.replace(refine, refine=args.refine_calib)
    if getattr(args, "refine_focal", False):
        refine = dataclasses.replace(refine, refine=True, refine_focal=True)
    sil = SilhouetteOptions()
    sil = dataclasses.replace(
        sil,
        mode=getattr(args, "silhouettes", None) or sil.mode,
        masks=getattr(args, "masks", None),
        background=getattr(args, "background", None),
        write=bool(getattr(args, "write_masks", False)),
        source=getattr(args, "mask_source", None) or sil.source,
    )
    limbs = getattr(args, "limb_silhouettes", None)
    if limbs is not None:
        if not limbs >= 0:
            raise InputError(f"--limb-silhouettes {limbs}", fix="give a weight >= 0 (0 = off)")
        sil = dataclasses.replace(sil, limbs=float(limbs))
    offsets = getattr(args, "offsets", None)
    if offsets is not None and offsets != "auto" and not Path(offsets).is_file():
        raise InputError("offsets file not found", path=offsets, fix="give a file or auto")
    if offsets is not None and track.mode == "paper":
        raise InputError(
            "--track-mode paper reads the images of a frame: not with --offsets",
            fix="use the default geometric tracking with --offsets",
        )
    return RunConfig(
        offsets=offsets,
        silhouettes=sil,
        refine=refine,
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
        cameras=tuple(cameras),
        fps=None if fps is None else float(fps),
        detect=detect,
        track=track,
        fit=fit,
        export=export,
    )


def _people_options(args, export: ExportOptions) -> ExportOptions:
    """``--keep-people``, ``--drop-ids``, ``--merge-ids``, ``--export-ids`` onto ``export``
    (checked here: a bad value is one line before any work)."""

    changes: dict = {}
    keep = getattr(args, "keep_people", None)
    if keep is not None:
        if keep < 1:
            raise InputError(f"--keep-people must be 1 or more, got {keep}", fix="e.g. 2")
        changes["keep_people"] = keep
    for name in ("drop_ids", "export_ids"):
        text = getattr(args, name, None)
        if text is not None:
            changes[name] = parse_ids(text, "--" + name.replace("_", "-"))
    merges = getattr(args, "merge_ids", None)
    if merges is not None:
        parse_merges(merges)
        changes["merge_ids"] = merges.replace(" ", "")
    else:
        parse_merges(export.merge_ids, "[export] merge_ids")
    return dataclasses.replace(export, **changes) if changes else export


def main(args) -> int:
    cfg = build_config(args)
    if args.rerun is not None:  # refused before any work, not after a long run
        check_rerun_path(args.rerun)
    progress = not args.no_progress and sys.stderr.isatty()
    workers, address = getattr(args, "workers", None), getattr(args, "ray", None)
    if workers is not None and address:
        raise InputError(
            "give --workers or --ray, not both", fix="--workers N runs locally, --ray joins"
        )
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be 1 or more, got {workers}", fix="e.g. --workers 2")
    if (workers is not None or address) and cfg.offsets is not None:
        raise InputError(
            "--offsets runs in one process only (the chunks of a distributed run are not "
            "shifted per view)",
            fix="leave out --workers/--ray, or synchronise the videos first (closecap sync)",
        )
    if workers is not None or address:
        result = run_distributed(
            cfg, workers, address, args.chunk_frames, args.chunk_overlap, progress
        )
    else:
        result = run_pipeline(cfg, progress=progress, started=process_start())
    if args.rerun is not None and result.frames:
        fps = run_fps(cfg, result.cameras)
        result.outputs["rerun"] = str(
            write_run_recording(cfg, result.cameras, result.frames, fps, args.rerun)
        )
    print(f"frames: {result.num_frames}   people: {', '.join(map(str, result.people)) or 'none'}")
    if result.note:
        print(f"why: {result.note}")
    print(timing_table_text(result.timings))
    for name, path in sorted(result.outputs.items()):
        print(f"{name:>8}: {path}")
    if result.report is not None:
        print(f"report: {result.report}")
        print(f"view it: closecap view {cfg.out}")
    return 0
