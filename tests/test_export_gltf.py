"""The glTF scene reproduces linear blend skinning exactly (evaluated independently here)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from closecap.export.gltf import PersonAnimation, build_glb, read_glb_json

_DT = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}
_NC = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _accessor(doc, blob, i):
    a = doc["accessors"][i]
    v = doc["bufferViews"][a["bufferView"]]
    arr = np.frombuffer(
        blob,
        dtype=_DT[a["componentType"]],
        count=a["count"] * _NC[a["type"]],
        offset=v["byteOffset"],
    )
    return arr.reshape(a["count"], _NC[a["type"]]) if _NC[a["type"]] > 1 else arr


def _random_person(rng, pid, T=5, J=6, V=50):
    parents = np.array([-1, 0, 1, 2, 1, 4])[:J]
    joints = rng.normal(size=(J, 3))
    verts = rng.normal(size=(V, 3))
    w = rng.random((V, J)) ** 4
    w /= w.sum(1, keepdims=True)
    faces = rng.integers(0, V, size=(20, 3))
    return PersonAnimation(
        id=pid,
        rest_vertices=verts,
        rest_joints=joints,
        parents=parents,
        faces=faces,
        weights=w,
        poses=rng.normal(scale=0.6, size=(T, J, 3)),
        Rh=rng.normal(size=(T, 3)),
        Th=rng.normal(size=(T, 3)),
        present=np.array([True, True, False, True, True][:T]),
    )


def _lbs(p, t, weights):
    """Independent LBS: v = R(Rh) sum_i w_i G_i (v - J_i) + Th."""
    J = len(p.parents)
    G = np.zeros((J, 4, 4))
    for i in range(J):
        L = np.eye(4)
        L[:3, :3] = Rotation.from_rotvec(p.poses[t, i]).as_matrix()
        par = p.parents[i]
        L[:3, 3] = p.rest_joints[i] - (p.rest_joints[par] if par >= 0 else 0)
        G[i] = L if par < 0 else G[par] @ L
    vh = np.concatenate([p.rest_vertices, np.ones((len(p.rest_vertices), 1))], 1)
    out = np.zeros((len(vh), 3))
    for i in range(J):
        rel = vh.copy()
        rel[:, :3] -= p.rest_joints[i]
        out += weights[:, i : i + 1] * (rel @ G[i].T)[:, :3]
    return out @ Rotation.from_rotvec(p.Rh[t]).as_matrix().T + p.Th[t]


def _evaluate_gltf(doc, blob, t):
    """World-space skinned vertices per mesh node at animation frame t (glTF semantics)."""
    nodes = doc["nodes"]
    local = []
    for n in nodes:
        local.append(
            {
                "t": np.array(n.get("translation", [0, 0, 0]), float),
                "r": np.array(n.get("rotation", [0, 0, 0, 1]), float),
                "s": np.array(n.get("scale", [1, 1, 1]), float),
            }
        )
    anim = doc["animations"][0]
    for ch in anim["channels"]:
        s = anim["samplers"][ch["sampler"]]
        local[ch["target"]["node"]][ch["target"]["path"][0]] = _accessor(doc, blob, s["output"])[t]
    parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}
    world = {}

    def W(i):
        if i not in world:
            M = np.eye(4)
            M[:3, :3] = Rotation.from_quat(local[i]["r"]).as_matrix() * local[i]["s"]
            M[:3, 3] = local[i]["t"]
            world[i] = W(parent[i]) @ M if i in parent else M
        return world[i]

    out = {}
    for n in nodes:
        if "skin" not in n:
            continue
        skin = doc["skins"][n["skin"]]
        prim = doc["meshes"][n["mesh"]]["primitives"][0]
        pos = _accessor(doc, blob, prim["attributes"]["POSITION"]).astype(float)
        sets = sorted(k for k in prim["attributes"] if k.startswith("JOINTS_"))
        jnt = np.concatenate(
            [_accessor(doc, blob, prim["attributes"][k]).astype(int) for k in sets], 1
        )
        wts = np.concatenate(
            [
                _accessor(doc, blob, prim["attributes"]["WEIGHTS" + k[6:]]).astype(float)
                for k in sets
            ],
            1,
        )
        ibm = _accessor(doc, blob, skin["inverseBindMatrices"]).reshape(-1, 4, 4)
        ibm = np.transpose(ibm, (0, 2, 1))  # column-major on disk
        mats = np.stack([W(j) @ ibm[k] for k, j in enumerate(skin["joints"])])
        vh = np.concatenate([pos, np.ones((len(pos), 1))], 1)
        v = np.zeros((len(pos), 3))
        for k in range(jnt.shape[1]):
            v += wts[:, k : k + 1] * np.einsum("vij,vj->vi", mats[jnt[:, k]], vh)[:, :3]
        out[n["name"]] = v
    return out


@pytest.mark.parametrize("influences", [4, 8])
def test_glb_skinning_matches_lbs_and_hides_absent_frames(influences):
    rng = np.random.default_rng(0)
    people = [_random_person(rng, 0), _random_person(rng, 3)]
    up = Rotation.from_rotvec([-np.pi / 2, 0, 0]).as_matrix()  # Z-up world -> Y-up glTF
    doc, blob = read_glb_json(
        build_glb(people, fps=30.0, world_to_gltf=up, max_influences=influences)
    )
    assert len(doc["skins"]) == 2 and doc["animations"][0]["name"] == "capture"
    attrs = doc["meshes"][0]["primitives"][0]["attributes"]
    assert ("JOINTS_1" in attrs) == (influences == 8)  # 6 joints, all weights non-zero
    for t in range(5):
        got = _evaluate_gltf(doc, blob, t)
        for p in people:
            # glTF keeps 4 (or 8) influences: compare against LBS with the same top weights
            # (with 8 and six joints that is the full LBS).
            w = p.weights.copy()
            keep = np.argsort(-w, 1)[:, :influences]
            mask = np.zeros_like(w, bool)
            np.put_along_axis(mask, keep, True, 1)
            w = np.where(mask, w, 0)
            w /= w.sum(1, keepdims=True)
            expect = _lbs(p, t, w) @ up.T
            v = got[f"body_{p.id}"]
            if p.present[t]:
                np.testing.assert_allclose(v, expect, atol=2e-5)
            else:
                assert np.ptp(v, axis=0).max() < 1e-6  # scaled to zero: collapsed, invisible


def test_glb_header_and_alignment():
    rng = np.random.default_rng(1)
    data = build_glb([_random_person(rng, 0, J=3)], fps=25.0)
    assert data[:4] == b"glTF" and len(data) % 4 == 0
    assert int.from_bytes(data[8:12], "little") == len(data)
    doc, blob = read_glb_json(data)
    for a in doc["accessors"]:
        v = doc["bufferViews"][a["bufferView"]]
        assert v["byteOffset"] % 4 == 0
        size = {5126: 4, 5123: 2, 5125: 4}[a["componentType"]] * _NC[a["type"]]
        assert v["byteLength"] == a["count"] * size
        assert v["byteOffset"] + v["byteLength"] <= len(blob)


def test_z_up_world_maps_to_gltf_as_blender_expects():
    """rotation_between(+Z, +Y) is (x, y, z) -> (x, z, -y): the inverse of Blender's glTF/BVH
    import conversion, so a Z-up capture lands in Blender in its own coordinates."""
    from closecap.export.rotations import rotation_between

    W = rotation_between(np.array([0.0, 0, 1]), np.array([0.0, 1, 0]))
    np.testing.assert_allclose(W, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    doc, _ = read_glb_json(build_glb([_random_person(np.random.default_rng(2), 0)], 30.0, W))
    world = doc["nodes"][doc["scenes"][0]["nodes"][0]]
    assert world["name"] == "world"
    np.testing.assert_allclose(Rotation.from_quat(world["rotation"]).as_matrix(), W, atol=1e-12)
    # skinned meshes are scene roots without transforms (their joints carry everything)
    for i in doc["scenes"][0]["nodes"][1:]:
        n = doc["nodes"][i]
        assert "skin" in n and not {"translation", "rotation", "scale", "matrix"} & set(n)
