"""Exports of fitted sequences: animated glTF scene, BVH, per-person npz, meshes."""

from closecap.export.bvh import write_bvh
from closecap.export.gltf import PersonAnimation, build_glb, write_scene_glb
from closecap.export.mesh import write_obj, write_ply

__all__ = ["PersonAnimation", "build_glb", "write_bvh", "write_obj", "write_ply", "write_scene_glb"]
