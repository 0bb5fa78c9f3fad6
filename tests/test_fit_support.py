"""Shared fixtures for the fitting tests (no tests here).

``StickModel`` is a tiny stand-in for :class:`closecap.body.BodyModel`: a
24-joint SMPL-like kinematic tree whose 23 COCO keypoints are rigidly attached
to joints, with a linear shape space over the rest joint positions. Its
``keypoints_jacobian`` uses central differences, so it checks the fitter
independently of the body module's analytic Jacobians.
"""

from __future__ import annotations

import numpy as np

from closecap.cameras import Camera

PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
)
# SMPL-like rest joints (metres, Z up, facing -Y): pelvis, l/r hip, spine1, l/r knee, spine2,
# l/r ankle, spine3, l/r foot, neck, l/r collar, head, l/r shoulder, l/r elbow, l/r wrist, l/r hand
REST = np.array(
    [
        [0, 0, 0.95],
        [0.09, 0, 0.88],
        [-0.09, 0, 0.88],
        [0, 0, 1.05],
        [0.10, 0, 0.50],
        [-0.10, 0, 0.50],
        [0, 0, 1.18],
        [0.10, 0.02, 0.09],
        [-0.10, 0.02, 0.09],
        [0, 0, 1.25],
        [0.11, -0.10, 0.02],
        [-0.11, -0.10, 0.02],
        [0, 0, 1.45],
        [0.07, 0, 1.40],
        [-0.07, 0, 1.40],
        [0, -0.02, 1.58],
        [0.18, 0, 1.42],
        [-0.18, 0, 1.42],
        [0.45, 0, 1.42],
        [-0.45, 0, 1.42],
        [0.70, 0, 1.42],
        [-0.70, 0, 1.42],
        [0.78, 0, 1.42],
        [-0.78, 0, 1.42],
    ]
)
# keypoint -> (joint, offset in rest frame)
KP_ATTACH = [
    (15, (0, -0.10, 0.05)),
    (15, (0.03, -0.08, 0.08)),
    (15, (-0.03, -0.08, 0.08)),
    (15, (0.07, 0.0, 0.06)),
    (15, (-0.07, 0.0, 0.06)),
    (16, (0, 0, 0)),
    (17, (0, 0, 0)),
    (18, (0, 0, 0)),
    (19, (0, 0, 0)),
    (20, (0, 0, 0)),
    (21, (0, 0, 0)),
    (1, (0, 0, 0)),
    (2, (0, 0, 0)),
    (4, (0, 0, 0)),
    (5, (0, 0, 0)),
    (7, (0, 0, 0)),
    (8, (0, 0, 0)),
    (10, (0.02, -0.05, 0)),
    (10, (0.06, -0.03, 0)),
    (7, (0, 0.05, -0.07)),
    (11, (-0.02, -0.05, 0)),
    (11, (-0.06, -0.03, 0)),
    (8, (0, 0.05, -0.07)),
]


def rodrigues(rv: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3)."""
    th = np.linalg.norm(rv, axis=-1, keepdims=True)
    safe = np.where(th > 1e-12, th, 1.0)
    k = rv / safe
    K = np.zeros(rv.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s = np.sin(th)[..., None]
    c = np.cos(th)[..., None]
    R = np.eye(3) + s * K + (1 - c) * (K @ K)
    return np.where((th > 1e-12)[..., None], R, np.eye(3) + _skew(rv))


def _skew(v):
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -v[..., 2], v[..., 1]
    K[..., 1, 0], K[..., 1, 2] = v[..., 2], -v[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -v[..., 1], v[..., 0]
    return K


class StickModel:
    """Stand-in body model (see module docstring). Rotation ``Rh`` is about the origin."""

    num_joints = 24
    num_betas = 4

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.parents = PARENTS
        # shape basis: overall scale, limb length, width, random
        self.shapedirs = np.zeros((24, 3, 4))
        self.shapedirs[:, :, 0] = REST * 0.05
        self.shapedirs[16:, 0, 1] = (
            np.sign(REST[16:, 0]) * np.array([0, 0, 1, 1, 2, 2, 2, 2]) * 0.02
        )
        self.shapedirs[:, 0, 2] = REST[:, 0] * 0.1
        self.shapedirs[:, :, 3] = rng.normal(0, 0.005, (24, 3))

    def _forward(self, poses, betas, Rh, Th):
        B = poses.shape[0]
        rest = REST[None] + np.einsum("jdk,bk->bjd", self.shapedirs, betas)
        R = rodrigues(poses.reshape(B, 24, 3))
        Gr = np.zeros((B, 24, 3, 3))
        Gt = np.zeros((B, 24, 3))
        for j in range(24):
            p = PARENTS[j]
            if p < 0:
                Gr[:, j] = R[:, j]
                Gt[:, j] = rest[:, j]
            else:
                Gr[:, j] = Gr[:, p] @ R[:, j]
                Gt[:, j] = Gt[:, p] + np.einsum("bij,bj->bi", Gr[:, p], rest[:, j] - rest[:, p])
        jidx = np.array([a for a, _ in KP_ATTACH])
        off = np.array([o for _, o in KP_ATTACH], float)
        kp = Gt[:, jidx] + np.einsum("bkij,kj->bki", Gr[:, jidx], off)
        Rg = rodrigues(Rh)
        return np.einsum("bij,bkj->bki", Rg, kp) + Th[:, None, :], np.einsum(
            "bij,bkj->bki", Rg, Gt
        ) + Th[:, None, :]

    def forward_keypoints(self, poses, betas, Rh, Th):
        return self._forward(*(np.asarray(a, float) for a in (poses, betas, Rh, Th)))[0]

    def keypoints_jacobian(self, poses, betas, Rh, Th, eps: float = 1e-6):
        poses, betas, Rh, Th = (np.atleast_2d(np.asarray(a, float)) for a in (poses, betas, Rh, Th))
        x = np.concatenate([poses, betas, Rh, Th], axis=1)
        B, N = x.shape
        nj, nb = 72, 4
        pert = np.concatenate([x[:, None] + eps * np.eye(N), x[:, None] - eps * np.eye(N)], 1)
        flat = np.concatenate([x[:, None], pert], axis=1).reshape(-1, N)
        kp = self._forward(
            flat[:, :nj],
            flat[:, nj : nj + nb],
            flat[:, nj + nb : nj + nb + 3],
            flat[:, nj + nb + 3 :],
        )[0].reshape(B, 1 + 2 * N, 23, 3)
        jac = (kp[:, 1 : 1 + N] - kp[:, 1 + N :]) / (2 * eps)
        return kp[:, 0], jac.transpose(0, 2, 3, 1)


def ring_cameras(
    n: int = 8, radius: float = 4.0, height: float = 1.5, f: float = 900.0, centre=(0.0, 0.0, 1.0)
) -> list:
    """n cameras on a circle looking at ``centre``; Z up world, 1000x1000 images."""
    cams = []
    c = np.asarray(centre, float)
    for i in range(n):
        a = 2 * np.pi * i / n
        pos = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = c - pos
        z /= np.linalg.norm(z)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        K = np.array([[f, 0, 500.0], [0, f, 500.0], [0, 0, 1]])
        cams.append(Camera(f"cam{i}", K, np.zeros(0), R, -R @ pos, 1000, 1000))
    return cams


def project(cams, X):
    """(K, 3) -> (V, K, 2) pinhole pixels."""
    out = []
    for c in cams:
        p = (c.K @ (c.R @ X.T + c.t[:, None])).T
        out.append(p[:, :2] / p[:, 2:3])
    return np.stack(out)


def random_pose(rng, scale: float = 0.25) -> np.ndarray:
    """(72,) body pose, root zero."""
    p = rng.normal(0, scale, 72)
    p[:3] = 0
    return p


def make_stick_arrays(seed: int = 0) -> dict:
    """The stick model as SMPL-layout arrays: one vertex per joint and per keypoint, rigidly
    skinned, a keypoint regressor picking the keypoint vertices (for ``build_model``)."""
    sm = StickModel(seed)
    jidx = np.array([a for a, _ in KP_ATTACH])
    off = np.array([o for _, o in KP_ATTACH], float)
    verts = np.concatenate([REST, REST[jidx] + off])
    shapedirs = np.concatenate([sm.shapedirs, sm.shapedirs[jidx]])
    nv = len(verts)
    weights = np.zeros((nv, 24))
    weights[np.arange(24), np.maximum(PARENTS, 0)] = 1.0
    weights[0, 0] = 1.0
    weights[24 + np.arange(23), jidx] = 1.0
    jreg = np.zeros((24, nv))
    jreg[np.arange(24), np.arange(24)] = 1.0
    kreg = np.zeros((23, nv))
    kreg[np.arange(23), 24 + np.arange(23)] = 1.0
    kt = np.zeros((2, 24), dtype=np.uint32)
    kt[0] = np.where(PARENTS < 0, 4294967295, PARENTS).astype(np.uint32)
    kt[1] = np.arange(24)
    faces = np.array([[i, i + 1, i + 2] for i in range(nv - 2)])
    return {
        "v_template": verts,
        "shapedirs": shapedirs,
        "J_regressor": jreg,
        "weights": weights,
        "kintree_table": kt,
        "f": faces,
        "keypoint_regressor": kreg,
        "up_axis": "z",
    }


def stick_body_model(seed: int = 0):
    """The stick model through ``closecap.body`` (analytic Jacobians)."""
    from closecap.body import build_model

    return build_model(make_stick_arrays(seed), name="stick")


def smooth_motion(rng, frames: int, betas, Rh, Th, scale: float = 0.25, step: float = 0.03):
    """Per frame (poses (72,), betas, Rh, Th) of a smoothly moving person."""
    pose = random_pose(rng, scale)
    out = []
    for _ in range(frames):
        pose = pose + rng.normal(0, step, 72)
        pose[:3] = 0
        out.append(
            (pose.copy(), np.asarray(betas, float), np.asarray(Rh, float), np.asarray(Th, float))
        )
    return out


def make_tracks(
    model,
    cams,
    people,
    rng,
    noise_px: float = 2.0,
    skel_noise: float = 0.02,
    frame0: int = 0,
    corrupt=None,
):
    """FrameTracks from true parameters ``people[pid][f] = (poses, betas, Rh, Th)``.

    corrupt: optional function (pid, f, kp2d (V, 23, 3)) -> kp2d to damage observations.
    Returns (list of FrameTracks, {pid: (F, 23, 3) true keypoints}).
    """
    from closecap.types import FrameTracks, TrackedPerson

    nf = len(next(iter(people.values())))
    truth = {pid: [] for pid in people}
    frames = []
    V = len(cams)
    for f in range(nf):
        persons = []
        for pid, seq in people.items():
            poses, betas, Rh, Th = seq[f]
            kp = model.keypoints(poses[None], betas[None], Rh[None], Th[None])[0]
            truth[pid].append(kp)
            px = project(cams, kp) + rng.normal(0, noise_px, (V, 23, 2))
            kp2d = np.concatenate([px, np.full((V, 23, 1), 0.9)], -1)
            if corrupt is not None:
                kp2d = corrupt(pid, f, kp2d)
            kp3d = np.concatenate([kp + rng.normal(0, skel_noise, kp.shape), np.ones((23, 1))], -1)
            persons.append(TrackedPerson(pid, np.arange(V), kp2d, kp3d))
        frames.append(FrameTracks(frame0 + f, tuple(persons)))
    return frames, {pid: np.stack(v) for pid, v in truth.items()}


def fitted_keypoints(model, body) -> np.ndarray:
    """(23, 3) keypoints of a BodyParams."""
    return model.keypoints(body.poses[None], body.shapes[None], body.Rh[None], body.Th[None])[0]
