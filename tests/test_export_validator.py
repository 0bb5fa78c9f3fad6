"""The Khronos glTF validator finds no error, warning or info in closecap's scene.glb.

Needs ``node``; the npm package ``gltf-validator`` is looked for in
``$CLOSECAP_GLTF_VALIDATOR`` (a folder holding ``node_modules/gltf-validator``), else in
``~/.cache/closecap/gltf-validator`` (``$XDG_CACHE_HOME`` respected), and installed there
with npm on first use. Skipped when node, or npm with the registry, is unavailable.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from closecap.eval.toybody import toy_body_model
from closecap.export import PersonAnimation, write_scene_glb
from closecap.export.rotations import rotation_between

VERSION = "2.0.0-dev.3.10"
_SCRIPT = """
const fs = require('fs');
const validator = require(process.argv[2]);
validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[3])), {maxIssues: 100})
  .then(r => { console.log(JSON.stringify(r)); })
  .catch(e => { console.error(String(e)); process.exit(1); });
"""


def _validator_dir() -> Path | None:
    if shutil.which("node") is None:
        return None
    env = os.environ.get("CLOSECAP_GLTF_VALIDATOR")
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    folder = Path(env) if env else cache / "closecap" / "gltf-validator"
    pkg = folder / "node_modules" / "gltf-validator"
    if (pkg / "package.json").exists():
        return pkg
    if env or shutil.which("npm") is None:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    try:
        subprocess.run(
            [
                "npm",
                "install",
                "--prefix",
                str(folder),
                "--no-audit",
                "--no-fund",
                f"gltf-validator@{VERSION}",
            ],
            capture_output=True,
            timeout=180,
            check=True,
        )
    except (subprocess.SubprocessError, OSError):
        return None
    return pkg if (pkg / "package.json").exists() else None


@pytest.fixture(scope="module")
def validator(tmp_path_factory):
    pkg = _validator_dir()
    if pkg is None:
        pytest.skip("node or the npm package gltf-validator is not available")
    script = tmp_path_factory.mktemp("validator") / "validate.js"
    script.write_text(_SCRIPT)

    def run(glb: Path) -> dict:
        proc = subprocess.run(
            ["node", str(script), str(pkg), str(glb)], capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    return run


def _scene(tmp_path: Path, T: int = 6, influences: int = 1) -> Path:
    """Two people, one absent at frame 1, one ending early; ``influences`` weights/vertex."""
    model = toy_body_model()
    J = model.num_joints
    rng = np.random.default_rng(5)
    weights = np.asarray(model.weights)
    if influences > 1:  # spread each vertex over its joint and random others
        extra = rng.random(weights.shape) * (rng.random(weights.shape) < influences / J)
        weights = weights + 0.3 * extra
        weights /= weights.sum(1, keepdims=True)
    anims = []
    for pid, length in ((0, T), (4, T - 2)):  # the second person's track ends early
        betas = rng.normal(scale=0.3, size=model.num_betas)
        rest = model.forward(np.zeros((1, J * 3)), betas[None], np.zeros((1, 3)), np.zeros((1, 3)))
        present = np.ones(length, bool)
        present[1] = False
        anims.append(
            PersonAnimation(
                id=pid,
                rest_vertices=rest.vertices[0],
                rest_joints=rest.joints[0],
                parents=np.asarray(model.parents),
                faces=np.asarray(model.faces),
                weights=weights,
                poses=rng.normal(scale=0.4, size=(length, J, 3)),
                Rh=rng.normal(scale=0.5, size=(length, 3)),
                Th=rng.normal(size=(length, 3)),
                present=present,
                joint_names=tuple(model.joint_names),
            )
        )
    path = tmp_path / "scene.glb"
    W = rotation_between(np.array([0.0, 0, 1]), np.array([0.0, 1, 0]))
    write_scene_glb(path, anims, 30.0, W)
    return path


@pytest.mark.parametrize("influences", [1, 9])
def test_scene_glb_passes_the_khronos_validator(tmp_path, validator, influences):
    report = validator(_scene(tmp_path, influences=influences))
    issues = report["issues"]
    msgs = [f"{m['code']} at {m.get('pointer')}: {m['message']}" for m in issues["messages"]]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, msgs
    assert issues["numInfos"] == 0, msgs
    info = report["info"]
    assert info["hasSkins"] and info["animationCount"] == 1 and info["drawCallCount"] == 2
    assert info["maxInfluences"] == (4 if influences == 1 else 8)


def test_validator_catches_a_broken_file(tmp_path, validator):
    """The check is live: a glb whose JSON points past its buffer is reported as an error."""
    from closecap.export.gltf import read_glb_json

    good = _scene(tmp_path).read_bytes()
    doc, blob = read_glb_json(good)
    doc["bufferViews"][0]["byteOffset"] = len(blob) + 64
    js = json.dumps(doc).encode()
    js += b" " * ((-len(js)) % 4)
    import struct

    data = b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, 28 + len(js) + len(blob)),
            struct.pack("<I4s", len(js), b"JSON"),
            js,
            struct.pack("<I4s", len(blob), b"BIN\0"),
            blob,
        ]
    )
    bad = tmp_path / "bad.glb"
    bad.write_bytes(data)
    assert validator(bad)["issues"]["numErrors"] > 0
