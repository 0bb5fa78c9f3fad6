"""Axis-angle (rotation vector) <-> rotation matrix, with derivatives.

A rotation vector ``r`` (3,) has angle ``theta = |r|`` (radians) about the unit
axis ``r / theta``; Rodrigues' formula gives

    R(r) = I + a(t) [r]x + b(t) [r]x^2,   t = theta^2,
    a = sin(theta) / theta,  b = (1 - cos(theta)) / theta^2.

Every function takes any leading batch shape ``(..., 3)`` / ``(..., 3, 3)``.
The coefficients are evaluated from ``t`` with a Taylor series below
``_SMALL_T`` so that zero and tiny rotations are exact and smooth: the closed
forms lose about ``eps / theta^4`` in the derivative coefficients, which is
1e-12 at the switch point theta = 0.1 where the series' truncation error is
below 1e-14.
"""

from __future__ import annotations

import numpy as np

_SMALL_T = 1e-2  # theta^2 below which the Taylor series is used (theta < 0.1 rad)


def _floats(x) -> np.ndarray:
    """x as a float array, keeping float32 (the body model's single-precision mode)."""
    a = np.asarray(x)
    return a if a.dtype in (np.float32, np.float64) else a.astype(np.float64)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]x`` with ``[v]x @ u == cross(v, u)``; (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape + (3,))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    out[..., 0, 1], out[..., 0, 2] = -z, y
    out[..., 1, 0], out[..., 1, 2] = z, -x
    out[..., 2, 0], out[..., 2, 1] = -y, x
    return out


def _coefficients(t: np.ndarray) -> tuple[np.ndarray, ...]:
    """a, b, c_a, c_b of theta^2 = t (any shape).

    a = sin(th)/th, b = (1-cos(th))/th^2, c_a = a'(th)/th, c_b = b'(th)/th, and
    d = (th - sin(th))/th^3 (the quadratic coefficient of the SO(3) Jacobian).
    """
    t = np.asarray(t, dtype=float)
    small = t < _SMALL_T
    ts = np.where(small, t, 0.0)
    # Taylor series in t (exact to O(t^4) relative to the leading term).
    a_s = 1 - ts / 6 + ts**2 / 120 - ts**3 / 5040
    b_s = 0.5 - ts / 24 + ts**2 / 720 - ts**3 / 40320
    ca_s = -1 / 3 + ts / 30 - ts**2 / 840 + ts**3 / 45360
    cb_s = -1 / 12 + ts / 180 - ts**2 / 6720 + ts**3 / 453600
    d_s = 1 / 6 - ts / 120 + ts**2 / 5040 - ts**3 / 362880
    tl = np.where(small, 1.0, t)  # placeholder keeps the closed forms finite
    th = np.sqrt(tl)
    s, c = np.sin(th), np.cos(th)
    a_l = s / th
    b_l = (1 - c) / tl
    ca_l = (th * c - s) / (tl * th)
    cb_l = (th * s - 2 * (1 - c)) / (tl * tl)
    d_l = (th - s) / (tl * th)

    def pick(s_: np.ndarray, l_: np.ndarray) -> np.ndarray:
        return np.where(small, s_, l_)

    return pick(a_s, a_l), pick(b_s, b_l), pick(ca_s, ca_l), pick(cb_s, cb_l), pick(d_s, d_l)


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0
# r (..., 3) @ _SKEW_MAP (3, 9) = [r]x flattened row-major: [r]x[i, j] = -eps[i, j, k] r_k
_SKEW_MAP = np.ascontiguousarray(-_LEVI_CIVITA.transpose(2, 0, 1).reshape(3, 9))


# Taylor coefficients in t of a, b, d (rows), for theta^2 < _SMALL_T
_SERIES_ABD = np.array(
    [
        [1.0, -1 / 6, 1 / 120, -1 / 5040],
        [0.5, -1 / 24, 1 / 720, -1 / 40320],
        [1 / 6, -1 / 120, 1 / 5040, -1 / 362880],
    ]
)
_FEW = 512  # up to this many angles the series is evaluated everywhere (fewer NumPy calls)


def _coefficients_abd(t: np.ndarray) -> np.ndarray:
    """a, b, d of theta^2 = t (see :func:`_coefficients`) stacked: (3, ...) for t (...).

    Closed forms through ``tau = tan(theta / 2)`` (one vectorised tan instead of sin and
    cos, about 4x cheaper each in NumPy here): ``sin = 2 tau / (1 + tau^2)`` and
    ``1 - cos = 2 tau^2 / (1 + tau^2)`` (no cancellation). Entries below ``_SMALL_T`` take
    the series instead: for few angles it is evaluated everywhere and picked (fewer
    calls), for many only on the small ones.
    """
    shape = np.shape(t)
    t = _floats(t).reshape(-1)
    tl = np.maximum(t, _SMALL_T)  # the closed forms stay finite; small t are replaced
    th = np.sqrt(tl)
    tau = np.tan(0.5 * th)
    tau2 = tau * tau
    two_inv = 2.0 / (1.0 + tau2)
    out = np.empty((3,) + t.shape, dtype=t.dtype)
    np.multiply(tau * two_inv, 1.0 / th, out=out[0])
    np.multiply(tau2 * two_inv, 1.0 / tl, out=out[1])
    np.divide(1.0 - out[0], tl, out=out[2])
    small = t < _SMALL_T
    s = _SERIES_ABD.astype(t.dtype, copy=False)
    if t.size <= _FEW:
        ser = s[:, 3:] * t
        for c in (2, 1, 0):
            ser += s[:, c : c + 1]
            if c:
                ser *= t
        out = np.where(small, ser, out)
    elif small.any():
        ts = t[small]
        out[:, small] = s[:, :1] + ts * (s[:, 1:2] + ts * (s[:, 2:3] + ts * s[:, 3:4]))
    return out.reshape((3,) + shape)


def rotvec_to_rotmat(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula; rotvec (..., 3) radians -> rotation matrices (..., 3, 3)."""
    r = _floats(rotvec)
    t = np.einsum("...i,...i->...", r, r)
    a, b, _ = _coefficients_abd(t)
    rot = a[..., None] * (r @ _SKEW_MAP.astype(r.dtype, copy=False))
    rot += b[..., None] * (r[..., :, None] * r[..., None, :]).reshape(r.shape[:-1] + (9,))
    rot[..., ::4] += (1 - b * t)[..., None]  # the diagonal of the flattened 3x3
    return rot.reshape(r.shape[:-1] + (3, 3))


def rotvec_to_rotmat_jacobian(rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices and their derivatives.

    Returns R (..., 3, 3) and dR (..., 3, 3, 3) with ``dR[..., i, j, a] = d R[i, j] / d r[a]``.
    """
    r = np.asarray(rotvec, dtype=float)
    t = np.einsum("...i,...i->...", r, r)
    a, b, ca, cb, _ = _coefficients(t)
    k = skew(r)
    k2 = k @ k
    eye = np.broadcast_to(np.eye(3), k.shape)
    rot = eye + a[..., None, None] * k + b[..., None, None] * k2
    e = skew(np.eye(3))  # (3[a], 3, 3): [e_a]x
    ek = e @ k[..., None, :, :]  # (..., 3[a], 3, 3)
    ke = k[..., None, :, :] @ e
    d = (
        a[..., None, None, None] * e
        + b[..., None, None, None] * (ek + ke)
        + (ca[..., None] * r)[..., :, None, None] * k[..., None, :, :]
        + (cb[..., None] * r)[..., :, None, None] * k2[..., None, :, :]
    )  # (..., 3[a], 3, 3)
    return rot, np.moveaxis(d, -3, -1)


def rotvec_to_rotmat_and_left_jacobian(rotvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices (..., 3, 3) and SO(3) left Jacobians (..., 3, 3) in one pass.

    Uses ``[r]x^2 = r r^T - theta^2 I``: ``R = (1 - b t) I + a [r]x + b r r^T`` and
    ``Jl = (1 - d t) I + b [r]x + d r r^T`` (few array operations: this runs in the
    fitter's inner loop).
    """
    r = _floats(rotvec)
    flat = r.shape[:-1] + (9,)
    u = (r[..., :, None] * r[..., None, :]).reshape(flat)  # r r^T, then [r]x^2 = r r^T - t I
    t = u[..., ::4].sum(axis=-1)
    u[..., ::4] -= t[..., None]
    coef = _coefficients_abd(t)[..., None]  # (3, ..., 1): a, b, d
    # [R; Jl] = I + [a; b] [r]x + [b; d] [r]x^2, both matrices in each pass
    both = coef[:2] * (r @ _SKEW_MAP.astype(r.dtype, copy=False))
    both += coef[1:] * u
    both[..., ::4] += 1.0
    return both[0].reshape(flat[:-1] + (3, 3)), both[1].reshape(flat[:-1] + (3, 3))


def rotmat_and_left_jacobian_cf(
    rotvec_cf: np.ndarray,
    out: tuple[np.ndarray, np.ndarray | None] | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`rotvec_to_rotmat_and_left_jacobian` with the components first (large batches).

    rotvec_cf (3, ...) -> R (3, 3, ...), Jl (3, 3, ...), written into ``out`` when given
    (e.g. views of a larger array; ``out=(R, None)`` skips Jl). Every step is an
    elementwise operation over one contiguous component block (one pass per matrix
    entry), so the cost is arithmetic, not per-call overhead.
    """
    r = _floats(rotvec_cf)
    x, y, z = r[0], r[1], r[2]
    t = x * x + y * y + z * z
    a, b, d = _coefficients_abd(t)
    rot, jl = (
        out
        if out is not None
        else (np.empty((3,) + r.shape, dtype=r.dtype), np.empty((3,) + r.shape, dtype=r.dtype))
    )
    for dst, lin, quad in ((rot, a, b), (jl, b, d))[: 1 if jl is None else 2]:
        assert dst is not None  # the slice above leaves out a missing Jl
        # out = (1 - quad t) I + lin [r]x + quad r r^T
        qx, qy, qz = quad * x, quad * y, quad * z
        lx, ly, lz = lin * x, lin * y, lin * z
        qxy, qxz, qyz = qx * y, qx * z, qy * z
        diag = 1.0 - quad * t
        for i, (qi, ri) in enumerate(((qx, x), (qy, y), (qz, z))):
            np.multiply(qi, ri, out=dst[i, i])
            dst[i, i] += diag
        np.subtract(qxy, lz, out=dst[0, 1])
        np.add(qxy, lz, out=dst[1, 0])
        np.add(qxz, ly, out=dst[0, 2])
        np.subtract(qxz, ly, out=dst[2, 0])
        np.subtract(qyz, lx, out=dst[1, 2])
        np.add(qyz, lx, out=dst[2, 1])
    return rot, jl


def so3_left_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3); (..., 3) -> (..., 3, 3).

    ``dR/dr_a @ R^T = [Jl @ e_a]x``: a change ``dr`` of the rotation vector turns
    R by the small world-frame (left) rotation ``Jl @ dr``. Closed form
    ``Jl = I + b [r]x + d [r]x^2`` with ``d = (theta - sin theta) / theta^3``.
    """
    r = np.asarray(rotvec, dtype=float)
    t = np.einsum("...i,...i->...", r, r)
    _, b, _, _, d = _coefficients(t)
    k = skew(r)
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + b[..., None, None] * k + d[..., None, None] * (k @ k)


def rotmat_to_rotvec(rotmat: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi].

    Goes through a unit quaternion chosen by Shepperd's rule (largest of w, x,
    y, z first), which stays accurate near 0 and near pi where the trace and
    skew-part formulas lose precision.
    """
    m = np.asarray(rotmat, dtype=float)
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.diagonal(m, axis1=1, axis2=2)
    cand = np.stack([tr, diag[:, 0], diag[:, 1], diag[:, 2]], axis=1)
    choice = np.argmax(cand, axis=1)
    q = np.empty((m.shape[0], 4))  # w, x, y, z
    for c in range(4):
        sel = choice == c
        if not sel.any():
            continue
        s = m[sel]
        if c == 0:
            w = np.sqrt(np.maximum(1 + tr[sel], 0)) / 2
            q[sel] = np.stack(
                [
                    w,
                    (s[:, 2, 1] - s[:, 1, 2]) / (4 * w),
                    (s[:, 0, 2] - s[:, 2, 0]) / (4 * w),
                    (s[:, 1, 0] - s[:, 0, 1]) / (4 * w),
                ],
                axis=1,
            )
        else:
            i = c - 1
            j, k = (i + 1) % 3, (i + 2) % 3
            qi = np.sqrt(np.maximum(1 + 2 * s[:, i, i] - tr[sel], 0)) / 2
            row = np.empty((s.shape[0], 4))
            row[:, 0] = (s[:, k, j] - s[:, j, k]) / (4 * qi)
            row[:, 1 + i] = qi
            row[:, 1 + j] = (s[:, j, i] + s[:, i, j]) / (4 * qi)
            row[:, 1 + k] = (s[:, k, i] + s[:, i, k]) / (4 * qi)
            q[sel] = row
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)  # w >= 0 -> angle in [0, pi]
    vec = q[:, 1:]
    sin_half = np.linalg.norm(vec, axis=1)
    angle = 2 * np.arctan2(sin_half, q[:, 0])
    # angle / sin(angle/2) -> 2 as the angle -> 0; guard the division.
    scale = np.where(sin_half > 1e-12, angle / np.maximum(sin_half, 1e-300), 2.0)
    return (vec * scale[:, None]).reshape(batch + (3,))


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None):
    """Rotation R and translation t minimising sum w |R src + t - dst|^2.

    src, dst: (N, 3) with N >= 3 non-collinear points; weights (N,). Returns R (3, 3), t (3,).
    """
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    cov = (dst - mu_d).T @ ((src - mu_s) * w[:, None])
    U, _, Vt = np.linalg.svd(cov)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, mu_d - R @ mu_s
