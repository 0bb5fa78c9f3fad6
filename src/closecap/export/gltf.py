"""Animated glTF 2.0 (binary ``.glb``) export of a whole capture.

Every person becomes a skinned mesh with its own armature (the body model's
joints), animated with one rotation per joint per frame plus the global
``Rh``/``Th``; frames where a person is absent scale it to zero (STEP). The
result opens in Blender (File > Import > glTF 2.0) and in browsers (three.js).

Coordinates: glTF is +Y up, metres. The capture's world frame is mapped into it
by one rotation ``world_to_gltf`` (3, 3) applied at a top node, so the numbers
inside stay those of the calibration's world frame.

Skinning identity used (no pose correctives; the default model has none, SMPL's
are dropped): with rest joints ``J`` (shaped), joint node ``i`` has local
translation ``J[i] - J[parent]`` (root: ``J[0]``) and local rotation
``R(poses[i])``; inverse bind matrices are translations by ``-J[i]``; the
person node holds ``R(Rh)`` and ``Th``. That reproduces the model's linear blend
skinning exactly: ``v = R(Rh) sum_i w_i G_i (v_rest - J_i) + Th``.
"""

from __future__ import annotations

import json
import struct
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from scipy.spatial.transform import Rotation

from closecap.export.rotations import make_quat_continuous, rotvec_to_quat_xyzw
from closecap.io.atomic import atomic_writer

_FLOAT, _UINT16, _UINT32 = 5126, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass(frozen=True)
class PersonAnimation:
    """One person's shaped rest body and motion.

    rest_vertices: (V, 3) shaped mesh at zero pose, model frame, metres.
    rest_joints: (J, 3) shaped joints at zero pose, model frame, metres.
    parents: (J,) parent index, -1 for the root.
    faces: (F, 3) triangles.
    weights: (V, J) skinning weights (rows sum to 1).
    poses: (T, J, 3) local axis-angle per joint per frame, radians.
    Rh, Th: (T, 3) global rotation (axis-angle) and translation (metres).
    present: (T,) bool, False where the person was not captured.
    color: RGB in [0, 1].
    motion: None, or the animation's values streamed (a take too long to hold): a function
    yielding, for each joint, its rotations (T, 4) (unit quaternions x, y, z, w, signs
    continuous in time), then the person's rotations (T, 4) and translations (T, 3);
    ``poses``, ``Rh`` and ``Th`` are then not read (only ``present``).
    """

    id: int
    rest_vertices: np.ndarray
    rest_joints: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    poses: np.ndarray
    Rh: np.ndarray
    Th: np.ndarray
    present: np.ndarray
    color: tuple[float, float, float] = (0.9, 0.4, 0.2)
    joint_names: tuple[str, ...] | None = None
    motion: Callable[[], Iterator[np.ndarray]] | None = None


class _Buffer:
    """The GLB's binary buffer: its pieces in memory, or written as they come to ``spool``
    (a temporary file: a long take's buffer is tens of MB) and read back by :meth:`pieces`."""

    def __init__(self, spool: BinaryIO | None = None) -> None:
        self.chunks: list[bytes] = []
        self.spool = spool
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(
        self,
        array: np.ndarray,
        component: int,
        kind: str,
        target: int | None = None,
        minmax: bool = False,
    ) -> int:
        data = np.ascontiguousarray(array).tobytes()
        pad = (-self.size) % 4
        if pad:
            self._put(b"\0" * pad)
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        self._put(data)
        count = array.shape[0]
        acc = {
            "bufferView": len(self.views) - 1,
            "componentType": component,
            "count": int(count),
            "type": kind,
        }
        if minmax:
            flat = array.reshape(count, -1)
            acc["min"] = flat.min(0).astype(float).tolist()
            acc["max"] = flat.max(0).astype(float).tolist()
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def _put(self, data: bytes) -> None:
        if self.spool is not None:
            self.spool.write(data)
        else:
            self.chunks.append(data)
        self.size += len(data)

    def blob(self) -> bytes:
        return b"".join(self.pieces())

    def pieces(self) -> Iterator[bytes]:
        """The binary buffer as its pieces (joined: :meth:`blob`), padded to 4 bytes."""
        if self.spool is not None:
            self.spool.flush()
            self.spool.seek(0)
            while piece := self.spool.read(_PIECE):
                yield piece
        else:
            yield from self.chunks
        yield b"\0" * ((-self.size) % 4)


_PIECE = 4 << 20  # bytes of a spooled buffer read back at a time
_JOINT_GROUP = 6  # joints whose rotations are converted at a time (bounded memory per take)


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-12)


def _top_influences(weights: np.ndarray, max_influences: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(V, J) weights -> (V, 4 * S) uint16 joint indices and float32 weights, S sets of four.

    Keeps each vertex's ``max_influences`` largest weights (4 or 8) in decreasing order,
    renormalised to sum to 1. S is 2 only when some vertex has more than four non-zero
    weights (the default model has up to nine). Set 0 then holds the four largest: viewers
    that read one set (three.js) renormalise it, which is the best four-influence fit.
    """
    if max_influences not in (4, 8):
        raise ValueError("max_influences must be 4 or 8")
    need = int((weights > 0).sum(1).max()) if weights.size else 0
    k = 8 if max_influences == 8 and need > 4 else 4
    if weights.shape[1] < k:  # glTF wants exactly four influences per set
        weights = np.pad(weights, ((0, 0), (0, k - weights.shape[1])))
    idx = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, idx, axis=1)
    idx = np.where(w > 0, idx, 0)  # unused columns point at joint 0 with weight 0
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-12)
    return idx.astype(np.uint16), w.astype(np.float32)


def _matrix_to_quat_xyzw(R: np.ndarray) -> list[float]:
    return Rotation.from_matrix(R).as_quat().tolist()


def build_glb(
    people: list[PersonAnimation],
    fps: float,
    world_to_gltf: np.ndarray | None = None,
    max_influences: int = 8,
) -> bytes:
    """Serialise the people and their animation into GLB bytes.

    fps: frames per second (sample ``t`` sits at time ``t / fps`` s); world_to_gltf: (3, 3)
    rotation at the top node (module docstring); max_influences: skinning weights kept per
    vertex, 4 or 8 (a second JOINTS_1/WEIGHTS_1 set only where a vertex has more than 4).
    """
    return b"".join(_glb_pieces(people, fps, world_to_gltf, max_influences))


def _glb_pieces(
    people: list[PersonAnimation],
    fps: float,
    world_to_gltf: np.ndarray | None,
    max_influences: int,
    spool: BinaryIO | None = None,
) -> Iterator[bytes]:
    """The bytes of :func:`build_glb` as pieces (joined, they are the file). spool: a
    temporary file holding the binary buffer while the JSON is built (a long take's
    scene is then never in memory whole)."""
    if world_to_gltf is None:
        world_to_gltf = np.eye(3)
    buf = _Buffer(spool)
    nodes: list[dict] = [
        {"name": "world", "children": [], "rotation": _matrix_to_quat_xyzw(world_to_gltf)}
    ]
    meshes, skins, materials, samplers, channels = [], [], [], [], []
    mesh_nodes: list[int] = []
    num_frames = max((len(p.present) for p in people), default=0)
    times = np.arange(num_frames, dtype=np.float32) / float(fps)
    t_acc = buf.add(times, _FLOAT, "SCALAR", minmax=True) if num_frames else None

    def channel(node: int, path: str, values: np.ndarray, interp: str = "LINEAR") -> None:
        kind = {"rotation": "VEC4", "translation": "VEC3", "scale": "VEC3"}[path]
        out = buf.add(values.astype(np.float32), _FLOAT, kind)
        samplers.append({"input": t_acc, "output": out, "interpolation": interp})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    for p in people:
        J = p.rest_joints.shape[0]
        person_node = len(nodes)
        nodes.append({"name": f"person_{p.id}", "children": []})
        nodes[0]["children"].append(person_node)
        joint_nodes = list(range(len(nodes), len(nodes) + J))
        for i in range(J):
            par = int(p.parents[i])
            offset = p.rest_joints[i] - (p.rest_joints[par] if par >= 0 else 0.0)
            name = p.joint_names[i] if p.joint_names else f"joint_{i}"
            nodes.append(
                {"name": f"p{p.id}_{name}", "translation": offset.tolist(), "children": []}
            )
        for i in range(J):
            par = int(p.parents[i])
            parent_node = joint_nodes[par] if par >= 0 else person_node
            nodes[parent_node]["children"].append(joint_nodes[i])
        for n in nodes[person_node:]:
            if not n["children"]:
                n.pop("children")
        nodes[person_node].setdefault("children", [])

        v = p.rest_vertices.astype(np.float32)
        f = p.faces.astype(np.uint32).reshape(-1)
        jidx, w = _top_influences(np.asarray(p.weights, dtype=float), max_influences)
        attrs = {
            "POSITION": buf.add(v, _FLOAT, "VEC3", _ARRAY_BUFFER, minmax=True),
            "NORMAL": buf.add(
                _vertex_normals(v.astype(float), p.faces).astype(np.float32),
                _FLOAT,
                "VEC3",
                _ARRAY_BUFFER,
            ),
        }
        for s in range(jidx.shape[1] // 4):
            attrs[f"JOINTS_{s}"] = buf.add(
                jidx[:, 4 * s : 4 * s + 4], _UINT16, "VEC4", _ARRAY_BUFFER
            )
            attrs[f"WEIGHTS_{s}"] = buf.add(w[:, 4 * s : 4 * s + 4], _FLOAT, "VEC4", _ARRAY_BUFFER)
        ind = buf.add(f, _UINT32, "SCALAR", _ELEMENT_ARRAY_BUFFER)
        materials.append(
            {
                "name": f"person_{p.id}",
                "doubleSided": True,
                "pbrMetallicRoughness": {
                    "baseColorFactor": [*p.color, 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.7,
                },
            }
        )
        meshes.append(
            {
                "name": f"body_{p.id}",
                "primitives": [
                    {"attributes": attrs, "indices": ind, "material": len(materials) - 1}
                ],
            }
        )
        ibm = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
        ibm[:, :3, 3] = -p.rest_joints
        ibm_acc = buf.add(np.transpose(ibm, (0, 2, 1)).reshape(J, 16), _FLOAT, "MAT4")
        root = int(np.flatnonzero(np.asarray(p.parents) < 0)[0])
        skins.append(
            {
                "name": f"skin_{p.id}",
                "joints": joint_nodes,
                "inverseBindMatrices": ibm_acc,
                "skeleton": joint_nodes[root],
            }
        )
        # A skinned mesh ignores its own node's transform and its parents' (the joints carry
        # everything), so it sits at the scene root with no transform (validator rule
        # NODE_SKINNED_MESH_NON_ROOT).
        mesh_nodes.append(len(nodes))
        nodes.append({"name": f"body_{p.id}", "mesh": len(meshes) - 1, "skin": len(skins) - 1})

        if num_frames:
            T = len(p.present)
            pad = num_frames - T
            present = np.concatenate([p.present, np.zeros(pad, bool)]) if pad else p.present
            values = p.motion() if p.motion is not None else _motion(p, num_frames)
            for i in range(J):
                channel(joint_nodes[i], "rotation", next(values))
            channel(person_node, "rotation", next(values))
            channel(person_node, "translation", next(values))
            scale = np.repeat(present.astype(np.float32)[:, None], 3, 1)
            channel(person_node, "scale", scale, "STEP")

    gltf: dict = {
        "asset": {"version": "2.0", "generator": "closecap"},
        "scene": 0,
        "scenes": [{"nodes": [0, *mesh_nodes]}],
        "nodes": nodes,
        "meshes": meshes,
        "skins": skins,
        "materials": materials,
        "accessors": buf.accessors,
        "bufferViews": buf.views,
    }
    size = buf.size + (-buf.size) % 4
    gltf["buffers"] = [{"byteLength": size}]
    if channels:
        gltf["animations"] = [{"name": "capture", "samplers": samplers, "channels": channels}]
    js = json.dumps(gltf, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + size
    yield struct.pack("<4sII", b"glTF", 2, total)
    yield struct.pack("<I4s", len(js), b"JSON")
    yield js
    yield struct.pack("<I4s", size, b"BIN\0")
    yield from buf.pieces()


def _motion(p: PersonAnimation, num_frames: int) -> Iterator[np.ndarray]:
    """The animation values of ``p`` (see :attr:`PersonAnimation.motion`) from its poses,
    held after its last frame up to ``num_frames``."""
    J = p.rest_joints.shape[0]
    pad = num_frames - p.poses.shape[0]
    poses = np.concatenate([p.poses, np.repeat(p.poses[-1:], pad, 0)]) if pad else p.poses
    Rh = np.concatenate([p.Rh, np.repeat(p.Rh[-1:], pad, 0)]) if pad else p.Rh
    Th = np.concatenate([p.Th, np.repeat(p.Th[-1:], pad, 0)]) if pad else p.Th
    for g in range(0, J, _JOINT_GROUP):  # (T, group, 4): per joint, the same numbers
        quats = make_quat_continuous(rotvec_to_quat_xyzw(poses[:, g : g + _JOINT_GROUP]))
        for i in range(g, min(g + _JOINT_GROUP, J)):
            yield quats[:, i - g]
    yield make_quat_continuous(rotvec_to_quat_xyzw(Rh))
    yield Th


def write_scene_glb(
    path: str | Path,
    people: list[PersonAnimation],
    fps: float,
    world_to_gltf: np.ndarray | None = None,
    max_influences: int = 8,
) -> None:
    """Write the animated scene atomically to ``path`` (``.glb``); arguments as build_glb.
    The bytes of :func:`build_glb`, written piece by piece (no joined copy in memory)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_writer(path) as fh, tempfile.TemporaryFile(dir=path.parent) as spool:
        for piece in _glb_pieces(people, fps, world_to_gltf, max_influences, spool):
            fh.write(piece)


def read_glb_json(data: bytes) -> tuple[dict, bytes]:
    """Split GLB bytes into its JSON document and binary chunk (for tests and tools)."""
    magic, version, _ = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2:
        raise ValueError("not a glTF 2.0 binary")
    jlen, _ = struct.unpack_from("<I4s", data, 12)
    doc = json.loads(data[20 : 20 + jlen])
    blen, _ = struct.unpack_from("<I4s", data, 20 + jlen)
    return doc, data[28 + jlen : 28 + jlen + blen]
