"""Import closecap's exports into Blender and dump what Blender evaluates, as JSON.

Run with Blender's own Python (tested with Debian's Blender 3.4)::

    blender -b --factory-startup --python tools/blender_check.py -- \\
        OUT/scene.glb OUT/bvh/person_0.bvh check.json [--fps 30] [--frames 0,10,20]

Or, from a Python with closecap installed, compare a whole run against the body model
(one Blender process per person; prints a Markdown table of max differences)::

    python tools/blender_check.py compare OUT --model default

Or open both in Blender's window, with the fixes below applied, at the capture's frame
rate (the output ``-``)::

    blender --python tools/blender_check.py -- OUT/scene.glb OUT/bvh/person_0.bvh - --fps 30

Either input may be ``-`` to skip it. ``--frames`` are 0-based animation frames (the
glTF sample at time ``k / fps``, the BVH's ``k``-th motion row); default: 0, the last
and three in between.

What is written (coordinates converted back to **glTF/BVH +Y up**, metres, so they
compare directly with closecap's arrays: Blender's importers turn +Y up into its +Z up
by ``(x, y, z) -> (x, -z, y)``; this script applies the inverse ``(x, y, z) -> (x, z, -y)``)::

    {"blender": "3.4.1", "fps": 30.0, "frames": [0, ...],
     "glb": {"<mesh object>": {"vertices": {"0": [[x, y, z], ...], ...},
                               "rest": [[x, y, z], ...]}},   # before the armature
     "bvh": {"bones": ["Hips", ...], "heads": {"0": [[x, y, z], ...], ...},
             "frame_count": T}}

Timing conventions applied here (those of the importers): the glTF importer keys a
sample at time ``t`` on Blender frame ``t * scene.render.fps`` (integer fps, so the
scene is set to ``round(fps)`` first and a fractional frame is reached by a subframe),
the BVH importer puts motion row ``k`` on frame ``1 + k`` (``frame_start=1``, no fps
scaling).
"""

from __future__ import annotations

import json
import sys

try:  # inside Blender
    import bpy
    from mathutils import Matrix
except ImportError:  # plain Python: the ``compare`` mode below
    bpy = Matrix = None


def _args() -> dict:
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else []
    if len(argv) < 3:
        raise SystemExit(
            "usage: blender -b --python tools/blender_check.py -- "
            "scene.glb|- person.bvh|- out.json [--fps F] [--frames a,b,c]"
        )
    out = {"glb": argv[0], "bvh": argv[1], "json": argv[2], "fps": None, "frames": None}
    rest = argv[3:]
    for i in range(0, len(rest) - 1, 2):
        if rest[i] == "--fps":
            out["fps"] = float(rest[i + 1])
        elif rest[i] == "--frames":
            out["frames"] = [int(x) for x in rest[i + 1].split(",") if x]
    return out


# Blender world (+Z up) -> glTF/BVH (+Y up): the inverse of the importers' conversion.
_TO_Y_UP = (
    None if Matrix is None else Matrix(((1, 0, 0, 0), (0, 0, 1, 0), (0, -1, 0, 0), (0, 0, 0, 1)))
)


def _y_up(M: Matrix, co) -> list[float]:
    v = _TO_Y_UP @ (M @ co)
    return [v.x, v.y, v.z]


def _clear_scene() -> None:
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj, do_unlink=True)


def _set_frame(scene, frame: float) -> None:
    whole = int(frame // 1)
    scene.frame_set(whole, subframe=frame - whole)


def _glb_frame_count() -> int:
    end = 0
    for act in bpy.data.actions:
        end = max(end, int(round(act.frame_range[1])))
    return end + 1


def _numpy_compat() -> None:
    """Debian's Blender 3.4 runs on the system numpy (1.24+), which removed ``np.bool``; its
    glTF importer still uses it (for smooth shading). Blender's own builds bundle an older
    numpy and need nothing. Restoring the alias touches no numbers."""
    try:
        import numpy as np
    except ImportError:
        return
    if "bool" not in np.__dict__:
        np.bool = bool


def check_glb(path: str, fps: float, frames: list[int] | None) -> tuple[dict, list[int]]:
    _numpy_compat()
    scene = bpy.context.scene
    scene.render.fps = max(1, round(fps))
    scene.render.fps_base = 1.0
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=path)
    meshes = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if frames is None:
        n = _glb_frame_count()
        frames = sorted({0, n - 1, n // 4, n // 2, (3 * n) // 4})
    out: dict = {}
    for obj in meshes:
        out[obj.name] = {
            "vertices": {},
            "rest": [_y_up(obj.matrix_world, v.co) for v in obj.data.vertices],
        }
    for k in frames:
        _set_frame(scene, k * scene.render.fps / fps)
        dg = bpy.context.evaluated_depsgraph_get()
        for obj in meshes:
            ev = obj.evaluated_get(dg)
            mesh = ev.to_mesh()
            M = ev.matrix_world.copy()
            out[obj.name]["vertices"][str(k)] = [_y_up(M, v.co) for v in mesh.vertices]
            ev.to_mesh_clear()
    return out, frames


def _bvh_compat() -> None:
    """Blender 3.4's BVH importer opens files with mode ``'rU'``, which Python 3.11 removed
    (Debian runs Blender on the system Python 3.11); map it to ``'r'`` for that module only."""
    import builtins

    try:
        from io_anim_bvh import import_bvh
    except ImportError:
        return

    def _open(file, mode="r", *args, **kwargs):
        return builtins.open(file, mode.replace("U", ""), *args, **kwargs)

    import_bvh.open = _open


def check_bvh(path: str, frames: list[int] | None) -> tuple[dict, list[int]]:
    _bvh_compat()
    scene = bpy.context.scene
    before = set(bpy.data.objects)
    bpy.ops.import_anim.bvh(
        filepath=path,
        frame_start=1,
        use_fps_scale=False,
        update_scene_fps=False,
        update_scene_duration=False,
        rotate_mode="NATIVE",
        global_scale=1.0,
    )
    arm = next(o for o in bpy.data.objects if o not in before and o.type == "ARMATURE")
    act = arm.animation_data.action
    count = int(round(act.frame_range[1]))  # rows 0..T-1 sit on frames 1..T
    if frames is None:
        frames = sorted({0, count - 1, count // 4, count // 2, (3 * count) // 4})
    names = [b.name for b in arm.pose.bones]
    heads = {}
    for k in frames:
        scene.frame_set(1 + k)
        bpy.context.view_layer.update()
        heads[str(k)] = [_y_up(arm.matrix_world, pb.head) for pb in arm.pose.bones]
    return {"bones": names, "heads": heads, "frame_count": count}, frames


def open_for_viewing(glb: str, bvh: str, fps: float) -> None:
    """Import both files into the open (GUI) session, with the compat fixes, and set the
    scene's frame rate and range to the capture's."""
    _numpy_compat()
    _bvh_compat()
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = max(1, round(fps)), 1.0
    if glb != "-":
        bpy.ops.import_scene.gltf(filepath=glb)
    if bvh != "-":
        bpy.ops.import_anim.bvh(
            filepath=bvh,
            frame_start=1,
            use_fps_scale=False,
            update_scene_fps=False,
            update_scene_duration=True,
        )
    end = max((int(round(act.frame_range[1])) for act in bpy.data.actions), default=1)
    scene.frame_start, scene.frame_end = 0, end


def main() -> None:
    a = _args()
    if a["json"] == "-":  # just open them (run without -b for the GUI)
        open_for_viewing(a["glb"], a["bvh"], a["fps"] or 30.0)
        return
    _clear_scene()
    result: dict = {"blender": bpy.app.version_string, "fps": a["fps"] or 30.0}
    frames = a["frames"]
    if a["glb"] != "-":
        result["glb"], frames = check_glb(a["glb"], result["fps"], frames)
    if a["bvh"] != "-":
        _clear_scene()
        result["bvh"], frames = check_bvh(a["bvh"], frames)
    result["frames"] = frames
    with open(a["json"], "w") as fh:
        json.dump(result, fh)


# ---- compare mode (plain Python with closecap installed; runs Blender itself) -------------
def compare(out_dir: str, model_path: str, blender: str = "blender", max_frames: int = 8) -> list:
    """Blender's evaluation of ``OUT/scene.glb`` and ``OUT/bvh/*.bvh`` vs closecap's model.

    For each ``OUT/people/person_<id>.npz``: forward the model at up to ``max_frames``
    present frames, map into glTF's Y up with the scene's top "world" rotation, and return
    rows (id, frames compared, max |vertex diff| glb, max |joint diff| bvh), metres.
    """
    import subprocess
    import tempfile
    from pathlib import Path

    import numpy as np
    from scipy.spatial.transform import Rotation

    from closecap.body import load_body_model
    from closecap.export.gltf import read_glb_json

    out = Path(out_dir)
    model = load_body_model(model_path)
    doc, _ = read_glb_json((out / "scene.glb").read_bytes())
    world = next(n for n in doc["nodes"] if n.get("name") == "world")
    W = Rotation.from_quat(world.get("rotation", [0, 0, 0, 1])).as_matrix()
    rows = []
    for npz in sorted((out / "people").glob("person_*.npz")):
        pid = int(npz.stem.split("_")[1])
        d = np.load(npz)
        fps = float(d["fps"])
        idx = np.flatnonzero(d["present"])
        idx = idx[np.linspace(0, len(idx) - 1, min(max_frames, len(idx))).round().astype(int)]
        with tempfile.TemporaryDirectory() as tmp:
            res = Path(tmp) / "check.json"
            cmd = [
                blender,
                "-b",
                "--factory-startup",
                "--python-exit-code",
                "1",
                "--python",
                __file__,
                "--",
                str(out / "scene.glb"),
                str(out / "bvh" / f"{npz.stem}.bvh"),
                str(res),
                "--fps",
                repr(fps),
                "--frames",
                ",".join(map(str, idx)),
            ]
            subprocess.run(cmd, check=True, capture_output=True, timeout=600)
            got = json.loads(res.read_text())
        n = len(idx)
        body = model.forward(
            d["poses"][idx], np.repeat(d["betas"][None], n, 0), d["Rh"][idx], d["Th"][idx]
        )
        ref_v, ref_j = body.vertices @ W.T, body.joints @ W.T
        verts = got["glb"][f"body_{pid}"]["vertices"]
        dv = max(float(np.abs(np.array(verts[str(k)]) - ref_v[i]).max()) for i, k in enumerate(idx))
        order = [got["bvh"]["bones"].index(nm) for nm in _bvh_tokens(model.joint_names)]
        dj = max(
            float(np.abs(np.array(got["bvh"]["heads"][str(k)])[order] - ref_j[i]).max())
            for i, k in enumerate(idx)
        )
        rows.append((pid, n, dv, dj))
    return rows


def _bvh_tokens(names) -> list[str]:
    from closecap.export.bvh import _bvh_names

    return _bvh_names(names, len(names))


def _compare_cli(argv: list[str]) -> None:
    import argparse

    ap = argparse.ArgumentParser(prog="python tools/blender_check.py compare")
    ap.add_argument("out", help="a closecap run's output folder")
    ap.add_argument("--model", default="default", help="the run's body model")
    ap.add_argument("--blender", default="blender")
    ap.add_argument("--frames", type=int, default=8, help="frames compared per person")
    a = ap.parse_args(argv)
    rows = compare(a.out, a.model, a.blender, a.frames)
    print("| person | frames | glb max vertex diff (m) | bvh max joint diff (m) |")
    print("|---|---|---|---|")
    for pid, n, dv, dj in rows:
        print(f"| {pid} | {n} | {dv:.2e} | {dj:.2e} |")


if __name__ == "__main__":
    if bpy is None:
        if sys.argv[1:2] != ["compare"]:
            raise SystemExit(
                "outside Blender: python tools/blender_check.py compare OUT "
                "[--model M]; inside: blender -b --python tools/blender_check.py "
                "-- scene.glb person.bvh out.json"
            )
        _compare_cli(sys.argv[2:])
    else:
        main()
