"""A long synthetic capture written as OpenPose JSON, streamed chunk by chunk.

Usage::

    python benchmarks/synth_long.py --frames 54000 --views 12 --out /tmp/long

Two procedurally moving people face to face (0.7 m apart, slowly orbiting their midpoint,
swaying), seen by the 12-view ``mhhi`` ring (1296x972), with detector-like 2D noise
(:mod:`closecap.eval.noise`). Unlike ``closecap synth`` (which builds the whole scene, its
detections and mesh z-buffers in memory), the motion is a closed-form function of time
(sums of sinusoids with fixed random frequencies and phases), evaluated ``--chunk`` frames
at a time: memory does not depend on ``--frames``. Visibility: every keypoint inside the
image is visible (no mesh occlusion; the memory benchmark needs length, not occlusion).

Writes ``OUT/keypoints/<cam>/<cam>_<frame:012d>_keypoints.json`` and
``OUT/calib/{intri,extri}.yml``; rerunning with the same arguments skips frames whose
files exist (``OUT/synth_long.json`` records the arguments and the frames written).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from closecap.body import load_body_model
from closecap.cameras import project
from closecap.eval import rigs
from closecap.eval.noise import NoiseConfig, view_detections
from closecap.eval.occlusion import OUTSIDE, VISIBLE
from closecap.eval.synth import write_rig
from closecap.io.openpose import openpose_document, openpose_name


class LongScene:
    """Two people's parameters as closed-form functions of the frame number."""

    def __init__(self, model, seed: int = 0, fps: float = 30.0, distance: float = 0.7):
        rng = np.random.default_rng(seed)
        self.model, self.fps, self.distance = model, fps, distance
        nj = model.num_joints
        self.freq = rng.uniform(0.2, 1.2, (2, nj * 3, 2))  # Hz, 2 sinusoids per coefficient
        self.amp = 0.15 * rng.uniform(0.3, 1.0, (2, nj * 3, 2))  # radians
        self.phase = rng.uniform(0, 2 * np.pi, (2, nj * 3, 2))
        self.amp[:, :3] = 0.0  # the root's rotation comes from the placement
        self.betas = np.clip(rng.normal(0, 0.5, (2, model.num_betas)), -1.5, 1.5)
        self.sway_phase = rng.uniform(0, 2 * np.pi)
        rest = model.forward(
            np.zeros((2, nj * 3)), self.betas, np.zeros((2, 3)), np.zeros((2, 3)), vertices=False
        ).keypoints
        self.floor = rest[:, 15:, 2].min(1) - 0.05  # (2,) below the lowest foot point (z up)

    def keypoints(self, frames: np.ndarray) -> np.ndarray:
        """(F, 2, 23, 3) world keypoints (metres, z up, the floor at z = 0) of ``frames``."""
        t = np.asarray(frames, float) / self.fps
        n = len(t)
        out = np.zeros((n, 2, 23, 3))
        orbit = np.radians(20.0) * t  # the couple orbits its midpoint at 20 deg/s
        sway = 0.1 * np.sin(2 * np.pi * 0.3 * t + self.sway_phase)  # +-10 cm, together
        # The model faces -y: a yaw of +90 deg faces +x (person 0 on the left), -90 deg -x.
        for p, (x, yaw) in enumerate(
            ((-self.distance / 2, np.pi / 2), (self.distance / 2, -np.pi / 2))
        ):
            ang = 2 * np.pi * self.freq[p][None] * t[:, None, None] + self.phase[p][None]
            poses = (self.amp[p][None] * np.sin(ang)).sum(-1)
            Rh = np.c_[np.zeros((n, 2)), orbit + yaw]
            kp = self.model.forward(
                poses, np.repeat(self.betas[p][None], n, 0), Rh, np.zeros((n, 3)), vertices=False
            ).keypoints
            centre = Rotation.from_rotvec(np.c_[np.zeros((n, 2)), orbit]).apply([x + 0.0, 0, 0])
            centre[:, 0] += sway
            hip = 0.5 * (kp[:, 11] + kp[:, 12])
            kp[..., :2] += (centre[:, :2] - hip[:, :2])[:, None]
            kp[..., 2] -= self.floor[p]
            out[:, p] = kp
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=54000, help="frames to write (30 fps)")
    ap.add_argument("--views", type=int, default=12, help="cameras of the mhhi ring (1-12)")
    ap.add_argument("--chunk", type=int, default=500, help="frames computed at a time")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    out: Path = args.out
    cams = rigs.select_views(rigs.mhhi_rig(), args.views, how="spread")
    write_rig(cams, out / "calib")
    record = out / "synth_long.json"
    done = 0
    if record.is_file():
        old = json.loads(record.read_text())
        if old.get("views") == args.views and old.get("seed") == args.seed:
            done = int(old.get("written", 0))
    model = load_body_model("default")
    scene = LongScene(model, seed=args.seed)
    noise = NoiseConfig.preset("default")
    folders = []
    for cam in cams:
        (out / "keypoints" / cam.name).mkdir(parents=True, exist_ok=True)
        folders.append(out / "keypoints" / cam.name)
    t0 = time.perf_counter()
    for start in range(done, args.frames, args.chunk):
        frames = np.arange(start, min(start + args.chunk, args.frames))
        kps = scene.keypoints(frames.astype(float))
        xys, inside = [], []
        for cam in cams:  # every keypoint in front of the camera and inside the image
            xy = project(cam, kps)
            depth = (kps @ np.asarray(cam.R).T + np.asarray(cam.t))[..., 2]
            ok = (depth > 0.1) & (xy >= 0).all(-1)
            ok &= (xy[..., 0] < cam.width) & (xy[..., 1] < cam.height)
            xys.append(xy)
            inside.append(ok)
        xys, inside = np.stack(xys), np.stack(inside)
        for i, f in enumerate(frames):
            for v, cam in enumerate(cams):
                xy = xys[v, i]
                vis = np.where(inside[v, i], VISIBLE, OUTSIDE)
                rng = np.random.default_rng((args.seed, int(f), v))
                people, _ = view_detections(xy, vis, cam.width, cam.height, noise, rng)
                text = json.dumps(openpose_document(people), separators=(",", ":"))
                (folders[v] / openpose_name(cam.name, int(f))).write_text(text)
        record.write_text(
            json.dumps({"views": args.views, "seed": args.seed, "written": int(frames[-1]) + 1})
        )
        rate = (frames[-1] + 1 - done) / (time.perf_counter() - t0)
        print(f"{frames[-1] + 1}/{args.frames} frames, {rate:.0f} frames/s", file=sys.stderr)


if __name__ == "__main__":
    main()
