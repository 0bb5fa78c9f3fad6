"""``closecap bench``: the paper's Table 1, Table 2 and timings on synthetic scenes.

Examples::

    closecap bench --quick --model toy
    closecap bench --out benchmarks/results/paper_tables.md
"""

from __future__ import annotations

from pathlib import Path

from closecap.errors import InputError
from closecap.eval.bench import BenchConfig, run_bench
from closecap.io import atomic_write_text


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench",
        help="run the paper-style benchmark tables on synthetic scenes",
        description="Track and fit generated close-interaction scenes and print Markdown "
        "tables in the paper's layout (error vs views, tracking ablation, "
        "time per stage).",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="12 frames, 1/2/3/4 views, Table 2 on 4 views (a smoke run)",
    )
    p.add_argument(
        "--views",
        type=int,
        nargs="+",
        default=None,
        metavar="N",
        help="Table 1's numbers of views, of the 12-camera ring (default 1 2 3 4 8)",
    )
    p.add_argument(
        "--scene",
        choices=("auto", "salsa", "procedural"),
        default="auto",
        help="auto: the salsa pair when mocap is available, else procedural",
    )
    p.add_argument("--model", default="default", help="'default', 'toy' or a model file")
    p.add_argument("--frames", type=int, default=None, help="frames (default 60, quick 12)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", choices=("clean", "default", "hard"), default="default")
    p.add_argument("--trial", default="01", help="salsa trial")
    p.add_argument("--data-root", default="../shared/data")
    p.add_argument("--no-fit", action="store_true", help="tracking and triangulation only")
    p.add_argument(
        "--no-panoptic",
        action="store_true",
        help="skip Table 3 (CMU Panoptic real skeletons and rig)",
    )
    p.add_argument(
        "--images",
        action="store_true",
        help="render synthetic images for Table 2 (adds the paper's image-based tracker; slow)",
    )
    p.add_argument("--out", type=Path, default=None, help="also write the Markdown here")
    p.set_defaults(func=run)


def config_from_args(args):
    kw = dict(
        scene=args.scene,
        model=args.model,
        seed=args.seed,
        noise=args.noise,
        trial=args.trial,
        data_root=str(args.data_root),
        fit=not args.no_fit,
        images=getattr(args, "images", False),
        panoptic=not getattr(args, "no_panoptic", False),
    )
    if args.frames is not None:
        kw["frames"] = args.frames
    if getattr(args, "views", None):
        if any(not 1 <= n <= 12 for n in args.views):
            raise InputError("--views takes numbers of views from 1 to 12", fix="e.g. --views 2 3")
        kw["views"] = tuple(args.views)
    return BenchConfig.quick(**kw) if args.quick else BenchConfig(**kw)


def run(args) -> int:
    report = run_bench(config_from_args(args))
    print(report, end="")
    if args.out is not None:
        atomic_write_text(args.out, report)
    return 0
