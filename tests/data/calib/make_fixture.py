"""Build tests/data/calib/demo_multiperson_yolo.npz from the detection helper's output."""

import json
from pathlib import Path

import numpy as np

D = Path("/work/tmp/detections/Demo_MultiPerson")
views = ["cam01", "cam02", "cam03", "cam04"]
frames = [10, 45, 80]
P = 3
arr = np.zeros((len(frames), 4, P, 17, 3), np.float32)
for fi, f in enumerate(frames):
    for vi, v in enumerate(views):
        people = json.load(open(D / v / f"{v}_{f:012d}_keypoints.json"))["people"]
        # keep the P largest people (by keypoint extent), order arbitrary
        kps = [np.array(p["pose_keypoints_2d"]).reshape(-1, 3)[:17] for p in people]
        kps.sort(key=lambda k: -np.ptp(k[k[:, 2] > 0.3, 1]) if (k[:, 2] > 0.3).sum() > 1 else 0)
        for pi, k in enumerate(kps[:P]):
            arr[fi, vi, pi] = k
np.savez_compressed(
    "/work/main/tests/data/calib/demo_multiperson_yolo.npz",
    keypoints=arr,
    frames=np.array(frames),
    views=np.array(views),
)
print(arr.shape, Path("/work/main/tests/data/calib/demo_multiperson_yolo.npz").stat().st_size)
