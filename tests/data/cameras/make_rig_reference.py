"""Write rig_reference.npz: cameras, observations and the results of the triangulation
and projection functions as they were before ``closecap.cameras.Rig`` (commit c8699a9:
``project_rig``, ``undistort_rig``, ``triangulate``, ``triangulate_robust`` and the tracker's
``trimmed_points``). Run from a checkout of that revision:

    PYTHONPATH=src python tests/data/cameras/make_rig_reference.py OUT.npz
"""

import sys

import numpy as np

from closecap.cameras import Camera, project_rig, triangulate, triangulate_robust, undistort_rig
from closecap.cameras.rig import _normalized, _rig
from closecap.eval import rigs
from closecap.track.geometric import RigGeometry
from closecap.track.skeleton import trimmed_points

base = rigs.ring_rig(6)
dists = [[], [-0.1, 0.05, 0.001, -0.001, 0.0], [], [0.01, 0.02, 0.03, 0.01], [-0.2, 0.1, 0, 0], []]
models = ["pinhole", "pinhole", "pinhole", "fisheye", "pinhole", "pinhole"]
cams = []
for i, c in enumerate(base):
    K = c.K.copy()
    K[0, 1] = 1.5 * (i == 2)  # one camera with skew
    cams.append(Camera(c.name, K, dists[i], c.R, c.t, c.width, c.height, models[i]))
rng = np.random.default_rng(1)
X = rng.uniform([-1, -1, 0.2], [1, 1, 1.8], (60, 3))
uv = project_rig(cams, X) + rng.normal(scale=1.0, size=(6, 60, 2))
uv[2] += rng.uniform(80, 200, (60, 2))  # one view wrong everywhere
uv[5, :15] = rng.uniform(0, 1000, (15, 2))  # and some points in another
conf = rng.uniform(0.2, 1, (6, 60))
conf[:, :3] = 0  # unseen
conf[1:, 3:6] = 0  # seen by one view
p2d = np.concatenate([uv, conf[..., None]], -1)
nxy = np.ascontiguousarray(_normalized(cams, _rig(cams), uv).transpose(1, 0, 2))
trim, trim_inl = trimmed_points(RigGeometry.from_cameras(cams).trimmed, nxy, conf.T, 25.0, 2)
ransac, ransac_inl = triangulate_robust(cams, p2d, threshold_px=15.0)
np.savez_compressed(
    sys.argv[1],
    K=np.stack([c.K for c in cams]),
    dist=np.array([np.pad(c.dist, (0, 5 - c.dist.size)) for c in cams]),
    ndist=np.array([c.dist.size for c in cams]),
    R=np.stack([c.R for c in cams]),
    t=np.stack([c.t for c in cams]),
    size=np.array([[c.width, c.height] for c in cams]),
    fisheye=np.array([c.model == "fisheye" for c in cams]),
    X=X,
    p2d=p2d,
    project=project_rig(cams, X),
    undistort=undistort_rig(cams, uv),
    dlt=triangulate(cams, p2d),
    ransac=ransac,
    ransac_inliers=ransac_inl,
    trimmed=trim,
    trimmed_inliers=trim_inl.T,
)
