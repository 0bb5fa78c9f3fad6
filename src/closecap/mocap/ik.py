"""Joint-position inverse kinematics: many frames at once (batched Levenberg-Marquardt)
or one frame with ``scipy.optimize.least_squares`` (the reference).

Unknowns per frame ``x = [theta_body ((J-1)*3), Rh (3), Th (3)]``; residuals

    r = [ sqrt(w_m) (p_m(x) - target_m)  for each matched joint m  (metres)
          pose_reg * theta_body          (pose_reg: scalar or one weight per component)
          anchor_reg * (theta_body - theta_start) ]

The last rows tie the solution to its warm start (the previous frame), which
keeps rotations the joints barely see (a nearly straight limb's twist) from
wandering between frames.

Both solvers minimise the same ``0.5 |r|^2``. The batched one solves every
frame's normal equations ``(J^T J + lambda D) dx = -J^T r`` together with NumPy
(``D`` the diagonal of ``J^T J``, Marquardt's scaling), with a damping
``lambda`` per frame, so the per-call overhead of a Python solver is paid once
per iteration instead of once per frame, instead of one ``least_squares`` call
per frame (speed: docs/evaluation.md).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from closecap.mocap.kinematics import JointRig, joints_forward


def _unpack(rig: JointRig, x: np.ndarray):
    B = x.shape[0]
    n = 3 * (rig.num_joints - 1)
    pose = np.concatenate([np.zeros((B, 1, 3)), x[:, :n].reshape(B, -1, 3)], axis=1)
    return pose, x[:, n : n + 3], x[:, n + 3 :]


def ik_residuals(
    rig: JointRig,
    rest: np.ndarray,
    x: np.ndarray,
    rows: np.ndarray,
    weight: np.ndarray,
    target: np.ndarray,
    pose_reg: float,
    with_jacobian: bool = True,
    with_reg: bool = True,
    anchor: np.ndarray | None = None,
    anchor_reg: float = 0.0,
):
    """Residuals (B, 3M + n) and Jacobian (B, 3M + n, n + 6) of the module docstring.

    x: (B, n + 6); rows: (M,) model joints; weight: (M,); target: (B, M, 3) metres.
    with_reg=False leaves out the ``n`` ridge rows (the batched solver adds them to the
    normal equations directly); anchor: (B, n) start pose for the anchor rows (with_reg).
    """
    pose, Rh, Th = _unpack(rig, x)
    p, jac = joints_forward(rig, rest, pose, Rh, Th, rows=rows, with_jacobian=with_jacobian)
    B = x.shape[0]
    n = 3 * (rig.num_joints - 1)
    sw = np.sqrt(weight)[None, :, None]
    r = (sw * (p[:, rows] - target)).reshape(B, -1)
    if with_reg:
        parts = [r, pose_reg * x[:, :n]]
        if anchor is not None:
            parts.append(anchor_reg * (x[:, :n] - anchor))
        r = np.concatenate(parts, 1)
    if not with_jacobian:
        return r, None
    Jm = (sw[..., None] * jac).reshape(B, -1, n + 6)
    if with_reg:
        reg = np.zeros((n, n + 6))
        reg[:, :n] = np.diag(np.broadcast_to(pose_reg, (n,)))
        parts = [Jm, np.broadcast_to(reg, (B, n, n + 6))]
        if anchor is not None:
            anc = np.zeros((n, n + 6))
            anc[:, :n] = anchor_reg * np.eye(n)
            parts.append(np.broadcast_to(anc, (B, n, n + 6)))
        Jm = np.concatenate(parts, axis=1)
    return r, Jm


def solve_ik_batch(
    rig: JointRig,
    rest: np.ndarray,
    x0: np.ndarray,
    rows: np.ndarray,
    weight: np.ndarray,
    target: np.ndarray,
    pose_reg: float,
    anchor_reg: float = 0.0,
    max_iter: int = 30,
    rtol: float = 1e-5,
) -> tuple[np.ndarray, np.ndarray]:
    """Batched Levenberg-Marquardt from ``x0 (B, n + 6)``; returns (x (B, n + 6), cost (B,)).

    The anchor rows pull towards ``x0``'s pose. Frames are independent; each keeps
    its own damping and stops when an accepted step lowers its cost by less than
    ``rtol`` (relative) or ``max_iter`` is reached.
    """
    x = np.array(x0, dtype=float)
    B, N = x.shape
    n = N - 6
    anchor = x[:, :n].copy()
    reg2 = np.zeros(N)
    reg2[:n] = pose_reg**2 + anchor_reg**2

    def evaluate(xs, tg, anc):
        r, J = ik_residuals(rig, rest, xs, rows, weight, tg, pose_reg, with_reg=False)
        th = xs[:, :n]
        cost = 0.5 * (
            np.einsum("br,br->b", r, r)
            + ((pose_reg * th) ** 2).sum(1)
            + anchor_reg**2 * np.einsum("bi,bi->b", th - anc, th - anc)
        )
        Jt = np.swapaxes(J, 1, 2)
        H = Jt @ J
        g = (Jt @ r[..., None])[..., 0]
        g[:, :n] += pose_reg**2 * th + anchor_reg**2 * (th - anc)
        H[:, np.arange(N), np.arange(N)] += reg2
        return cost, H, g

    lam = np.full(B, 1e-3)
    active = np.ones(B, bool)
    cost, H, g = evaluate(x, target, anchor)
    idx = np.arange(N)
    for _ in range(max_iter):
        a = np.flatnonzero(active)
        if a.size == 0:
            break
        Hd = H[a].copy()
        Hd[:, idx, idx] *= 1.0 + lam[a, None]
        Hd[:, idx, idx] += 1e-12
        step = -np.linalg.solve(Hd, g[a][..., None])[..., 0]
        xn = x[a] + step
        cn, Hn, gn = evaluate(xn, target[a], anchor[a])
        ok = cn <= cost[a]
        good = a[ok]
        done = ok & (cost[a] - cn <= rtol * cost[a])
        x[good], cost[good], H[good], g[good] = xn[ok], cn[ok], Hn[ok], gn[ok]
        lam[good] = np.maximum(lam[good] / 3.0, 1e-7)
        lam[a[~ok]] *= 4.0
        active[a[done | (lam[a] > 1e8)]] = False
    return x, cost


def solve_ik_scipy(
    rig: JointRig,
    rest: np.ndarray,
    x0: np.ndarray,
    rows: np.ndarray,
    weight: np.ndarray,
    target: np.ndarray,
    pose_reg: float,
    anchor_reg: float = 0.0,
    max_nfev: int = 100,
) -> tuple[np.ndarray, float]:
    """One frame with ``scipy.optimize.least_squares`` (method 'lm', analytic Jacobian).

    x0: (n + 6,); target: (M, 3). Returns (x (n + 6,), cost).
    """
    cache: dict = {}
    anchor = x0[None, : len(x0) - 6].copy()

    def _eval(x):
        if cache.get("x") is None or not np.array_equal(cache["x"], x):
            r, J = ik_residuals(
                rig,
                rest,
                x[None],
                rows,
                weight,
                target[None],
                pose_reg,
                anchor=anchor,
                anchor_reg=anchor_reg,
            )
            cache.update(x=x.copy(), r=r[0], J=J[0])
        return cache

    sol = least_squares(
        lambda x: _eval(x)["r"],
        x0,
        jac=lambda x: _eval(x)["J"],
        method="lm",
        max_nfev=max_nfev,
        xtol=1e-10,
        ftol=1e-10,
    )
    return sol.x, float(sol.cost)
