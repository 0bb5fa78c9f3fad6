"""``closecap body info|export-mesh|timing``: inspect a body model, write its mesh, time it.

Examples::

    closecap body info
    closecap body info --model models/SMPL_NEUTRAL.pkl
    closecap body export-mesh --out mean.obj
    closecap body export-mesh --model default --betas 2,0,0,-1 --out tall.obj
    closecap body timing --batch 1,16,256 --precision both
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from closecap.body import load_body_model
from closecap.body.timing import time_model
from closecap.errors import InputError
from closecap.runtime import tune_allocator

_AXES = {"x": 0, "y": 1, "z": 2}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "body",
        help="inspect body models and export their meshes",
        description="Inspect a body model ('default' or an SMPL "
        ".pkl/.npz) and export meshes as OBJ.",
    )
    sub = p.add_subparsers(dest="body_command", metavar="ACTION")
    info = sub.add_parser("info", help="joints, vertices, betas, keypoints, mean height")
    info.add_argument("--model", default="default", help="'default' or an SMPL .pkl/.npz")
    info.set_defaults(func=run_info)
    exp = sub.add_parser("export-mesh", help="write the posed/shaped mesh as OBJ")
    exp.add_argument("--model", default="default", help="'default' or an SMPL .pkl/.npz")
    exp.add_argument("--out", type=Path, required=True, help="output .obj file")
    exp.add_argument("--betas", default="", help="comma-separated shape coefficients")
    exp.add_argument("--poses", default="", help="comma-separated axis-angle values (J*3)")
    exp.set_defaults(func=run_export)
    tim = sub.add_parser(
        "timing",
        help="time keypoints, Jacobians and the mesh here",
        description="Time the body model on this machine: keypoints, "
        "keypoints + Jacobian per batch size and precision, "
        "and the full mesh of one person (CPU time per call "
        "and per person, best of --repeat loops).",
    )
    tim.add_argument("--model", default="default", help="'default' or an SMPL .pkl/.npz")
    tim.add_argument("--batch", default="1,256", help="comma-separated batch sizes (default 1,256)")
    tim.add_argument(
        "--precision",
        choices=("float64", "float32", "both"),
        default="both",
        help="float64 (the fitter's) or float32 (about half the time at "
        "large batches; default both)",
    )
    tim.add_argument("--repeat", type=int, default=5, help="timing loops per case")
    tim.add_argument(
        "--min-time",
        type=float,
        default=0.2,
        help="seconds each timing loop lasts at least (default 0.2)",
    )
    tim.set_defaults(func=run_timing)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _vector(text: str, size: int, name: str) -> np.ndarray:
    out = np.zeros(size)
    if not text:
        return out
    try:
        vals = np.array([float(v) for v in text.split(",") if v.strip()])
    except ValueError as err:
        raise InputError(
            f"--{name} is not a list of numbers: {text!r}",
            fix=f"give up to {size} comma-separated numbers",
        ) from err
    if len(vals) > size:
        raise InputError(
            f"--{name} has {len(vals)} values, the model takes {size}",
            fix=f"give at most {size} values",
        )
    out[: len(vals)] = vals
    return out


def model_summary(model) -> list[tuple[str, str]]:
    """(label, value) rows describing a body model."""
    rest = model.rest_mesh()
    up = _AXES.get(model.up_axis, 1)
    height = float(np.ptp(rest[:, up]))
    kp = model.keypoints(*model.zero_params())[0]
    return [
        ("model", model.name),
        ("joints", str(model.num_joints)),
        ("vertices", str(model.num_vertices)),
        ("faces", str(len(model.faces))),
        ("betas", str(model.num_betas)),
        ("keypoints", f"{kp.shape[0]} (COCO23)"),
        ("pose correctives", "yes" if model.posedirs is not None else "no"),
        ("up axis", model.up_axis),
        ("mean-shape height", f"{height:.3f} m"),
        ("joint names", ", ".join(model.joint_names)),
    ]


def run_info(args) -> int:
    model = load_body_model(args.model)
    for label, value in model_summary(model):
        print(f"{label:18s} {value}")
    return 0


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh (vertices (V, 3) metres, faces (F, 3) 0-based) as OBJ."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# closecap body mesh, metres"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def run_export(args) -> int:
    model = load_body_model(args.model)
    betas = _vector(args.betas, model.num_betas, "betas")
    poses = _vector(args.poses, model.num_joints * 3, "poses")
    out = model.forward(poses, betas, np.zeros(3), np.zeros(3))
    write_obj(args.out, out.vertices[0], model.faces)
    print(f"wrote {args.out} ({model.num_vertices} vertices, {len(model.faces)} faces)")
    return 0


def _batches(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise InputError(
            f"--batch is not a list of whole numbers: {text!r}",
            fix="give batch sizes such as 1,16,256",
        ) from err
    if not vals or min(vals) < 1:
        raise InputError(
            f"--batch needs batch sizes of at least 1: {text!r}",
            fix="give batch sizes such as 1,16,256",
        )
    return vals


def run_timing(args) -> int:
    batches = _batches(args.batch)
    if args.repeat < 1 or not args.min_time > 0:
        raise InputError(
            f"--repeat must be at least 1 and --min-time above 0, got "
            f"{args.repeat} and {args.min_time}",
            fix="--repeat 5 --min-time 0.2",
        )
    tune_allocator()
    model = load_body_model(args.model)
    # the Jacobian of the largest batch, with the kernel's tables and temporaries (~2x)
    need = 3 * max(batches) * 23 * 3 * model.num_params * 8
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        free = None
    if free is not None and need > free:
        raise InputError(
            f"--batch {max(batches)} needs about {need / 2**30:.1f} GB, "
            f"{free / 2**30:.1f} GB are free",
            fix="give smaller batch sizes",
        )
    precisions = ("float64", "float32") if args.precision == "both" else (args.precision,)
    threads = os.environ.get("OMP_NUM_THREADS", "BLAS default")
    print(
        f"model {model.name}: {model.num_joints} joints, {model.num_vertices} vertices; "
        f"BLAS threads: {threads}"
    )
    print(
        f"{'case':22s} {'precision':9s} {'batch':>5s} {'CPU per call':>13s} {'CPU per person':>15s}"
    )
    for t in time_model(model, batches, precisions, repeat=args.repeat, min_time=args.min_time):
        print(
            f"{t.case:22s} {t.precision:9s} {t.batch:5d} {t.cpu_s * 1e3:10.3f} ms "
            f"{t.cpu_per_person_s * 1e6:12.1f} us"
        )
    return 0
