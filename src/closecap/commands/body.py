"""``closecap body info|export-mesh``: inspect a body model and write its mesh.

Examples::

    closecap body info
    closecap body info --model models/SMPL_NEUTRAL.pkl
    closecap body export-mesh --out mean.obj
    closecap body export-mesh --model default --betas 2,0,0,-1 --out tall.obj
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from closecap.errors import InputError

_AXES = {"x": 0, "y": 1, "z": 2}


def register(subparsers) -> None:
    p = subparsers.add_parser("body", help="inspect body models and export their meshes",
                              description="Inspect a body model ('default' or an SMPL "
                                          ".pkl/.npz) and export meshes as OBJ.")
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
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _vector(text: str, size: int, name: str) -> np.ndarray:
    out = np.zeros(size)
    if not text:
        return out
    try:
        vals = np.array([float(v) for v in text.split(",") if v.strip()])
    except ValueError as err:
        raise InputError(f"--{name} is not a list of numbers: {text!r}",
                         fix=f"give up to {size} comma-separated numbers") from err
    if len(vals) > size:
        raise InputError(f"--{name} has {len(vals)} values, the model takes {size}",
                         fix=f"give at most {size} values")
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
    from closecap.body import load_body_model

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
    from closecap.body import load_body_model

    model = load_body_model(args.model)
    betas = _vector(args.betas, model.num_betas, "betas")
    poses = _vector(args.poses, model.num_joints * 3, "poses")
    out = model.forward(poses, betas, np.zeros(3), np.zeros(3))
    write_obj(args.out, out.vertices[0], model.faces)
    print(f"wrote {args.out} ({model.num_vertices} vertices, {len(model.faces)} faces)")
    return 0
