"""``closecap eval OUT --gt FILE``: score a run against ground truth.

Examples::

    closecap eval out/scene --gt scene/gt.npz
    closecap eval out/shelf --gt actorsGT.mat --frames 300:600 --out shelf_eval.json
    closecap eval out/band1 --gt 160906_band1/hdPose3d_stage1_coco19 --frame-offset -168
    closecap eval out/demo --gt pose-3d/ --pck 25,50,150        # Pose2Sim .trc files

Prints one row per true person and the mean (MPJPE, PA-MPJPE, PCK, PCP, PVE, identity
switches) and writes the whole result as JSON with ``--out``. See docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from closecap.commands.options import frame_range
from closecap.errors import InputError
from closecap.eval.evaluate import (
    evaluate_run,
    json_safe,
    read_prediction,
    result_table,
    run_model_name,
)
from closecap.eval.groundtruth import read_ground_truth
from closecap.eval.toybody import load_model
from closecap.io.atomic import atomic_write_json

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="score a run against ground truth (MPJPE, PCK, PCP, PVE, identity switches)",
        description="Compare OUT/keypoints3d (or OUT/people) with ground truth: closecap "
        "synth gt.npz, Shelf/Campus actorsGT.mat, CMU Panoptic hdPose3d JSON or Pose2Sim .trc.",
    )
    p.add_argument("run", type=Path, metavar="OUT", help="output folder of closecap run")
    p.add_argument(
        "--gt", type=Path, required=True, metavar="FILE", help="ground-truth file or folder"
    )
    p.add_argument(
        "--format",
        choices=("auto", "synth", "shelf", "panoptic", "trc"),
        default="auto",
        help="ground-truth format (auto: by extension, then content)",
    )
    p.add_argument(
        "--out", type=Path, metavar="FILE.json", help="also write the result as JSON to this file"
    )
    p.add_argument(
        "--pck",
        default="50,150",
        metavar="MM,MM",
        help="PCK thresholds in mm, comma-separated (default 50,150)",
    )
    p.add_argument(
        "--id-gate",
        type=float,
        metavar="M",
        default=0.5,
        help="metres: a prediction farther than this is another person (default 0.5)",
    )
    p.add_argument(
        "--frame-offset",
        type=int,
        metavar="N",
        default=0,
        help="added to the ground truth's frame numbers to get the run's (default 0)",
    )
    p.add_argument(
        "--frames", metavar="START:STOP", help="score only run frames START:STOP (STOP exclusive)"
    )
    p.add_argument(
        "--trc-axes",
        choices=("pose2sim", "none"),
        default="pose2sim",
        help="pose2sim: undo Pose2Sim's Z-up to Y-up turn of .trc files; none: keep",
    )
    p.add_argument(
        "--model",
        metavar="PATH",
        help="body model of the run, for PVE (default: the one in OUT/manifest.json)",
    )
    p.set_defaults(func=main)


def _thresholds(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        values = ()
    if not values or min(values) <= 0:
        raise InputError(f"bad --pck {text!r}", fix="give millimetres, e.g. --pck 50,150")
    return values


def main(args: argparse.Namespace) -> int:
    thresholds = _thresholds(args.pck)
    frames = frame_range(args.frames)
    if not args.run.is_dir():
        raise InputError("run folder not found", path=args.run, fix="give closecap run's --out")
    gt = read_ground_truth(args.gt, args.format, args.trc_axes)
    pred = read_prediction(args.run)
    model = None
    if gt.vertices is not None and pred.params:
        name = args.model or run_model_name(args.run)
        if name:
            model = load_model(name)
        else:
            log.warning("no body model known for this run: PVE skipped (give --model)")
    result = evaluate_run(
        pred, gt, thresholds, args.id_gate, args.frame_offset, frames=frames, model=model
    )
    result["ground_truth"]["path"] = str(args.gt)
    result["prediction"]["path"] = str(args.run)
    fr = result["frames"]
    print(
        f"{args.run} vs {args.gt} ({gt.format}, {gt.space}): {fr['scored']} frames "
        f"({fr['first']}..{fr['last']}), {len(result['people'])} true people, "
        f"{len(pred.ids)} predicted"
    )
    print(result_table(result))
    ident = result["identity"]
    print(f"identity: {ident['switches']} switches (CLEAR-MOT), IDF1 {ident['idf1']:.3f}")
    if result["unmatched_predictions"]:
        print(f"predicted ids matched to nobody: {result['unmatched_predictions']}")
    if args.out:
        atomic_write_json(args.out, json_safe(result), indent=1)
        print(f"wrote {args.out}")
    return 0
