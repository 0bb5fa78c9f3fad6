"""Blender imports scene.glb and the BVH and evaluates them as closecap's body model does.

Runs ``tools/blender_check.py`` inside Blender (skipped when ``blender`` is not on PATH)
on a toy body with blended skinning weights, random poses, a global rotation and
translation, and a Z-up world mapped to glTF's Y up; compares Blender's evaluated
vertices (glTF) and bone heads (BVH) with ``BodyModel.forward`` in the same Y-up frame.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from closecap.body.model import build_model
from closecap.eval.toybody import _arrays
from closecap.export import PersonAnimation, write_bvh, write_scene_glb
from closecap.export.rotations import rotation_between

TOOL = Path(__file__).resolve().parents[1] / "tools" / "blender_check.py"
FPS = 25.0


def blended_toy_model(seed: int = 1):
    """The toy body, each vertex's weight spread over its joint, parent and grandparent and
    three random joints: up to six influences, so glTF needs its second JOINTS/WEIGHTS set."""
    a = dict(_arrays())
    parents = np.array(a["kintree_table"][0])
    J = len(parents)
    mix = np.zeros((J, J))
    for j in range(J):
        p = parents[j] if parents[j] >= 0 else j
        g = parents[p] if parents[p] >= 0 else p
        mix[j, j] += 0.6
        mix[j, p] += 0.3
        mix[j, g] += 0.1
    w = a["weights"] @ mix
    rng = np.random.default_rng(seed)
    for v in range(len(w)):
        w[v, rng.choice(J, 3, replace=False)] += rng.random(3) * 0.15
    a["weights"] = w / w.sum(1, keepdims=True)
    return build_model(a)


def make_scene(tmp: Path, T: int = 8, seed: int = 0):
    """Write scene.glb (two people) and person_0.bvh; returns (model, params, W)."""
    model = blended_toy_model()
    rng = np.random.default_rng(seed)
    J = model.num_joints
    W = rotation_between(np.array([0.0, 0, 1]), np.array([0.0, 1, 0]))  # Z-up world -> Y up
    params, anims = [], []
    for pid in range(2):
        poses = rng.normal(scale=0.5, size=(T, J, 3))
        Rh = rng.normal(scale=0.8, size=(T, 3))
        Th = rng.normal(scale=1.0, size=(T, 3)) + [pid * 1.5, 0, 0]
        betas = rng.normal(scale=0.5, size=model.num_betas)
        present = np.ones(T, bool)
        if pid == 1:
            present[3] = False
        rest = model.forward(np.zeros((1, J * 3)), betas[None], np.zeros((1, 3)), np.zeros((1, 3)))
        anims.append(
            PersonAnimation(
                id=pid,
                rest_vertices=rest.vertices[0],
                rest_joints=rest.joints[0],
                parents=np.asarray(model.parents),
                faces=np.asarray(model.faces),
                weights=np.asarray(model.weights),
                poses=poses,
                Rh=Rh,
                Th=Th,
                present=present,
                joint_names=tuple(model.joint_names),
            )
        )
        params.append((poses, betas, Rh, Th, present))
    write_scene_glb(tmp / "scene.glb", anims, FPS, W)
    a = anims[0]
    write_bvh(
        tmp / "person_0.bvh",
        a.rest_joints,
        a.parents,
        a.poses,
        a.Rh,
        a.Th,
        FPS,
        a.joint_names,
        world_to_bvh=W,
    )
    return model, params, W


def run_blender(tmp: Path, frames: list[int]) -> dict:
    out = tmp / "check.json"
    cmd = [
        "blender",
        "-b",
        "--factory-startup",
        "--python-exit-code",
        "1",
        "--python",
        str(TOOL),
        "--",
        str(tmp / "scene.glb"),
        str(tmp / "person_0.bvh"),
        str(out),
        "--fps",
        str(FPS),
        "--frames",
        ",".join(map(str, frames)),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return json.loads(out.read_text())


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("blender") is None, reason="blender not on PATH")
def test_blender_evaluates_glb_and_bvh_like_the_body_model(tmp_path):
    frames = [0, 3, 5, 7]
    model, params, W = make_scene(tmp_path)
    assert (np.asarray(model.weights) > 0).sum(1).max() > 4
    got = run_blender(tmp_path, frames)
    assert set(got["frames"]) == set(frames)
    for pid, (poses, betas, Rh, Th, present) in enumerate(params):
        verts = got["glb"][f"body_{pid}"]["vertices"]
        for k in frames:
            v = np.array(verts[str(k)])
            if not present[k]:
                assert np.ptp(v, axis=0).max() < 1e-6  # scaled to zero while absent
                continue
            ref = (
                model.forward(
                    poses[k].reshape(1, -1), betas[None], Rh[k : k + 1], Th[k : k + 1]
                ).vertices[0]
                @ W.T
            )
            assert v.shape == ref.shape  # the importer kept every vertex, in order
            assert np.abs(v - ref).max() < 1e-4, (pid, k, np.abs(v - ref).max())
    # BVH: bone heads are the model's posed joints (Y up)
    bvh = got["bvh"]
    assert bvh["frame_count"] == len(params[0][0])
    poses, betas, Rh, Th, _ = params[0]
    names = list(model.joint_names)
    order = [bvh["bones"].index(n) for n in names]
    for k in frames:
        ref = (
            model.forward(
                poses[k].reshape(1, -1), betas[None], Rh[k : k + 1], Th[k : k + 1], vertices=False
            ).joints[0]
            @ W.T
        )
        h = np.array(bvh["heads"][str(k)])[order]
        assert np.abs(h - ref).max() < 1e-4, (k, np.abs(h - ref).max())
    # and the glTF's global rotation really is about the model origin: a sanity check that
    # the comparison is not vacuous (the bodies move between frames)
    assert Rotation.from_rotvec(Rh).magnitude().max() > 0.1
