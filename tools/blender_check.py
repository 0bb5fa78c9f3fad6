"""Import closecap's exports into Blender and dump what Blender evaluates, as JSON.

Run with Blender's own Python (tested with Debian's Blender 3.4)::

    blender -b --factory-startup --python tools/blender_check.py -- \\
        OUT/scene.glb OUT/bvh/person_0.bvh check.json [--fps 30] [--frames 0,10,20]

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

import bpy
from mathutils import Matrix


def _args() -> dict:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    if len(argv) < 3:
        raise SystemExit("usage: blender -b --python tools/blender_check.py -- "
                         "scene.glb|- person.bvh|- out.json [--fps F] [--frames a,b,c]")
    out = {"glb": argv[0], "bvh": argv[1], "json": argv[2], "fps": None, "frames": None}
    rest = argv[3:]
    for i in range(0, len(rest) - 1, 2):
        if rest[i] == "--fps":
            out["fps"] = float(rest[i + 1])
        elif rest[i] == "--frames":
            out["frames"] = [int(x) for x in rest[i + 1].split(",") if x]
    return out


# Blender world (+Z up) -> glTF/BVH (+Y up): the inverse of the importers' conversion.
_TO_Y_UP = Matrix(((1, 0, 0, 0), (0, 0, 1, 0), (0, -1, 0, 0), (0, 0, 0, 1)))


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
        out[obj.name] = {"vertices": {},
                         "rest": [_y_up(obj.matrix_world, v.co) for v in obj.data.vertices]}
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
    bpy.ops.import_anim.bvh(filepath=path, frame_start=1, use_fps_scale=False,
                            update_scene_fps=False, update_scene_duration=False,
                            rotate_mode="NATIVE", global_scale=1.0)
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


def main() -> None:
    a = _args()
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


if __name__ == "__main__":
    main()
