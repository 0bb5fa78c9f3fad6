"""Interpenetration between people on the body surface: sample points, point-to-plane.

Each body model gets a fixed :class:`SurfaceProxy` once: ``N`` vertices of its outer
skin, spread by farthest-point sampling over the mean-shape rest mesh (inner parts such
as eyes or teeth, small separate mesh components, are left out), with their skinning
weights, shape directions and rest normals. Posing it (:func:`pose_surface`) is linear
blend skinning of those ``N`` points only; their normals are the rest normals turned by
the blended joint rotations.

Penetration (:func:`find_contacts`): a point ``p_i`` of body a is inside body b when it
lies behind the tangent plane of b's nearest sample ``q_j`` (outward normal ``n_j``) and
within ``max_depth`` of it. Its depth ``e = n_j . (q_j - p_i) + margin > 0`` gives one
residual row ``sqrt(w) e`` with Jacobians ``-sqrt(w) n_j^T dp_i`` (a) and
``+sqrt(w) n_j^T dq_j`` (b); the normal is held fixed (Gauss-Newton). Both directions
(a in b and b in a) are tested. The squared hinge is C1.

Vertex Jacobians (:func:`surface_jacobian`) are built only for the few points in a
contact, directly from the skinning (the formula of :mod:`closecap.body.jacobian`): with
``c_kj = w_kj (Grot_j (v_k - J_j) + Gt_j)`` the part of point k moved by joint j,

    d p_k / d r_i = Omega_i[:, a] x (sum_{j in subtree(i)} c_kj - Wsub_ki Gt_i),
    d p_k / d Rh  = Jl(Rh)[:, a] x (p_k - Th),     d p_k / d Th = I,
    d p_k / d beta = sum_j w_kj Grot_j (S_k - JS_j) + sum_m Wsub_km Grot_parent(m) BS_m.

Pose correctives (SMPL ``posedirs``) move the points but are left out of the Jacobian
(they are small; the solver only needs a descent direction for this term).

Units: metres; weights per squared metre.
"""

from __future__ import annotations

import weakref
from dataclasses import astuple, dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from closecap.body import BodyModel, lbs
from closecap.body.rotation import rotvec_to_rotmat_and_left_jacobian

MIN_VERTICES = 200  # models with fewer vertices (stick figures) have no usable surface
FACING_COS = 0.3  # contact pairs need normals more than ~73 degrees apart (see find_contacts)
GATE_PAD_M = 0.01  # part boxes this close count as near (the nearest sample may be beyond)
MIN_COMPONENT_FRACTION = 0.03  # separate mesh parts smaller than this x the largest: inner


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals; (V, 3), (F, 3) -> (V, 3)."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for i in range(3):
        np.add.at(n, f[:, i], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def outer_vertices(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """Vertices of the mesh components with at least MIN_COMPONENT_FRACTION of the largest
    component's vertices (the skin; drops eyes, teeth, tongue), sorted (M,)."""
    f = np.asarray(faces)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_vertices,) * 2)
    _, labels = connected_components(adj, directed=False)
    used = np.zeros(num_vertices, bool)
    used[f.ravel()] = True
    sizes = np.bincount(labels[used], minlength=labels.max() + 1)
    keep = sizes >= MIN_COMPONENT_FRACTION * sizes.max()
    return np.flatnonzero(used & keep[labels])


def farthest_point_sample(points: np.ndarray, count: int) -> np.ndarray:
    """Indices (count,) of a farthest-point sampling of points (M, 3), deterministic
    (starts at the point farthest from the centroid)."""
    p = np.asarray(points, dtype=float)
    if count >= len(p):
        return np.arange(len(p))
    out = np.empty(count, dtype=np.int64)
    out[0] = int(np.argmax(np.einsum("ij,ij->i", p - p.mean(0), p - p.mean(0))))
    d = np.einsum("ij,ij->i", p - p[out[0]], p - p[out[0]])
    for k in range(1, count):
        out[k] = int(np.argmax(d))
        np.minimum(d, np.einsum("ij,ij->i", p - p[out[k]], p - p[out[k]]), out=d)
    return np.sort(out)


@dataclass(frozen=True, eq=False)
class SurfaceProxy:
    """Surface samples of one body model (float64, metres).

    index (N,) model vertex of each sample; rest (N, 3) mean-shape rest positions;
    shapedirs (N*3, nb); posedirs (N*3, (J-1)*9) or None; normals (N, 3) rest normals.
    Skinning pairs (sample, joint, weight) with nonzero weight: ``pk``, ``pj``, ``pw``
    (P,), sorted by sample; ``W`` (N, J)
    weights; ``Wsub`` (N, J) = W @ subtree. ``j0`` (J, 3), ``js`` (J*3, nb) rest joints and
    their shape derivative; ``bone_js`` (J, 3, nb); ``subtree`` (J, J); ``order`` the tree
    order of :func:`closecap.body.lbs.tree_order`; ``parents`` (J,). Parts (for gating):
    the samples are ordered by their most weighted joint, ``part_starts`` (Q,) is where
    each of the Q non-empty parts begins, ``part_of`` (N,) the part (0..Q-1) of each
    sample.
    """

    index: np.ndarray
    rest: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray | None
    normals: np.ndarray
    pk: np.ndarray
    pj: np.ndarray
    pw: np.ndarray
    W: np.ndarray
    Wsub: np.ndarray
    j0: np.ndarray
    js: np.ndarray
    bone_js: np.ndarray
    subtree: np.ndarray
    order: lbs.TreeOrder
    parents: np.ndarray
    part_starts: np.ndarray
    part_of: np.ndarray

    @property
    def num_samples(self) -> int:
        return len(self.index)

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[1]


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def has_surface(model: BodyModel) -> bool:
    """Whether a body model's mesh is one the surface proxy can use (faces, at least
    MIN_VERTICES vertices)."""
    return len(model.faces) > 0 and len(model.v_template) >= MIN_VERTICES


def surface_proxy(model: BodyModel, num_samples: int = 1000) -> SurfaceProxy:
    """The (cached) surface samples of a body model; see :class:`SurfaceProxy`."""
    try:
        per_model = _CACHE.setdefault(model, {})
    except TypeError:  # not weak-referenceable: no cache
        per_model = {}
    if num_samples not in per_model:
        per_model[num_samples] = _build_proxy(model, num_samples)
    return per_model[num_samples]


def _build_proxy(model: BodyModel, num_samples: int) -> SurfaceProxy:
    vt = np.asarray(model.v_template, float)
    faces = np.asarray(model.faces)
    cand = outer_vertices(faces, len(vt))
    idx = cand[farthest_point_sample(vt[cand], num_samples)]
    # samples grouped by their most weighted joint (stable: by vertex within a part), so a
    # part's samples are one contiguous run of every per-sample array
    idx = idx[np.argsort(np.argmax(np.asarray(model.weights)[idx], axis=1), kind="stable")]
    normals = vertex_normals(vt, faces)[idx]
    sd = np.asarray(model.shapedirs, float)
    nb = sd.shape[2]
    weights = np.asarray(model.weights, float)[idx]
    parents = np.asarray(model.parents)
    nj = len(parents)
    jreg = np.asarray(model.J_regressor, float)
    j0 = jreg @ vt
    js = np.einsum("jv,vcn->jcn", jreg, sd)
    bone_js = js.copy()
    child = parents >= 0
    bone_js[child] -= js[parents[child]]
    subtree = lbs.subtree_matrix(parents)
    pk, pj = np.nonzero(weights)
    pd = model.posedirs
    part = np.argmax(weights, axis=1)  # non-decreasing (samples are ordered by part)
    part_starts = np.flatnonzero(np.r_[True, np.diff(part) != 0])
    return SurfaceProxy(
        index=idx,
        rest=vt[idx],
        shapedirs=sd[idx].reshape(len(idx) * 3, nb),
        posedirs=None if pd is None else np.asarray(pd, float)[idx].reshape(len(idx) * 3, -1),
        normals=normals,
        pk=pk,
        pj=pj,
        pw=weights[pk, pj],
        W=weights,
        Wsub=weights @ subtree,
        j0=j0,
        js=js.reshape(nj * 3, nb),
        bone_js=bone_js,
        subtree=subtree,
        order=lbs.tree_order(parents),
        parents=parents,
        part_starts=part_starts,
        part_of=np.unique(part, return_inverse=True)[1],
    )


@dataclass(frozen=True, eq=False)
class PosedSurface:
    """The proxy of B bodies at given parameters (world frame, metres).

    points (B, N, 3); blend (B, N, 3, 3) the blended joint rotations of each sample; for
    the Jacobians: shaped (B, N, 3) rest samples with shape (and correctives), joints
    (B, J, 3) rest joints, rot (B, J, 3, 3) and t (B, J, 3) world joint transforms,
    offset (B, J, 3) = t - rot @ joints (a rest point v moves to rot v + offset),
    local_jl (B, J + 1, 3, 3) left Jacobians of the joints' rotation vectors and of Rh
    (last), rot_h (B, 3, 3) = R(Rh), Th (B, 3); rest_normals (N, 3) and parents (J,) are
    the proxy's. Derived on first use (most frames need them for a few samples
    only, or not at all): ``normals`` (B, N, 3) unit outward (see :meth:`normals_of`),
    ``parent_rot`` (B, J, 3, 3), ``omega`` (B, J, 3, 3) = Grot_parent(j) Jl(r_j) and
    ``jl_rh`` (B, 3, 3).
    """

    points: np.ndarray
    blend: np.ndarray
    shaped: np.ndarray
    joints: np.ndarray
    rot: np.ndarray
    t: np.ndarray
    offset: np.ndarray
    local_jl: np.ndarray
    rot_h: np.ndarray
    Th: np.ndarray
    rest_normals: np.ndarray
    parents: np.ndarray

    def normals_of(self, unit: int, idx: np.ndarray) -> np.ndarray:
        """Unit outward normals (n, 3) of body ``unit``'s samples ``idx`` (n,)."""
        if "normals" in self.__dict__:
            return self.normals[unit, idx]
        return _turn_normals(self.blend[unit, idx], self.rest_normals[idx])

    @cached_property
    def normals(self) -> np.ndarray:
        return _turn_normals(self.blend, self.rest_normals)

    @cached_property
    def parent_rot(self) -> np.ndarray:
        out = self.rot[:, np.maximum(self.parents, 0)]
        out[:, self.parents < 0] = self.rot_h[:, None]
        return out

    @cached_property
    def omega(self) -> np.ndarray:
        return np.matmul(self.parent_rot, self.local_jl[:, :-1])

    @property
    def jl_rh(self) -> np.ndarray:
        return self.local_jl[:, -1]


def _turn_normals(blend: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """Rest normals (..., 3) turned by blended rotations (..., 3, 3), renormalised."""
    n = np.einsum("...cd,...d->...c", blend, rest)
    return n / np.sqrt(np.maximum(np.einsum("...c,...c->...", n, n), 1e-24))[..., None]


_SHAPED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_SHAPED_MAX = 8  # betas sets remembered per proxy (a sequence fit keeps each person's)


def _shaped(proxy: SurfaceProxy, betas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rest joints (B, J, 3) and shaped samples (B, N, 3) for betas (B, nb), remembered for
    the last few betas arrays (a warm-started fit poses the same shapes frame after frame).
    The arrays are shared: read-only."""
    cache = _SHAPED.setdefault(proxy, {})
    key = (betas.shape, betas.tobytes())
    hit = cache.get(key)
    if hit is None:
        b = len(betas)
        joints = proxy.j0[None] + (betas @ proxy.js.T).reshape(b, -1, 3)
        shaped = proxy.rest[None] + (betas @ proxy.shapedirs.T).reshape(b, -1, 3)
        joints.flags.writeable = shaped.flags.writeable = False
        if len(cache) >= _SHAPED_MAX:
            cache.pop(next(iter(cache)))
        hit = cache[key] = (joints, shaped)
    return hit


def pose_surface(proxy: SurfaceProxy, poses, betas, Rh, Th) -> PosedSurface:
    """Skin the samples: poses (B, J*3), betas (B, nb), Rh (B, 3), Th (B, 3) radians/metres."""
    poses, betas, Rh, Th = (np.atleast_2d(np.asarray(a, float)) for a in (poses, betas, Rh, Th))
    b, nj = poses.shape[0], proxy.num_joints
    n = proxy.num_samples
    rv = np.concatenate([poses.reshape(b, nj, 3), Rh[:, None]], axis=1)
    rot, jl = rotvec_to_rotmat_and_left_jacobian(rv)
    r_h = rot[:, nj]
    local = rot[:, :nj]
    joints, shaped = _shaped(proxy, betas)
    g_rot, g_t = lbs.global_transforms(local, joints, proxy.order, r_h, Th)
    if proxy.posedirs is not None:
        pf = lbs.pose_feature(local)
        shaped = shaped + (pf @ proxy.posedirs.T).reshape(b, n, 3)
    # blended transforms [sum_j w_kj Grot_j | sum_j w_kj (Gt_j - Grot_j J_j)] (as lbs.skin)
    a = np.empty((b, nj, 3, 4))
    a[..., :3] = g_rot
    a[..., 3] = g_t - np.einsum("bjcd,bjd->bjc", g_rot, joints)
    offset = a[..., 3]
    tr = np.matmul(proxy.W, a.reshape(b, nj, 12)).reshape(b, n, 3, 4)
    blend = tr[..., :3]
    points = np.einsum("bkcd,bkd->bkc", blend, shaped)
    points += tr[..., 3]
    return PosedSurface(
        points=points,
        blend=blend,
        shaped=shaped,
        joints=joints,
        rot=g_rot,
        t=g_t,
        offset=offset,
        local_jl=jl,
        rot_h=r_h,
        Th=Th,
        rest_normals=proxy.normals,
        parents=proxy.parents,
    )


def surface_jacobian(
    proxy: SurfaceProxy, posed: PosedSurface, unit: int, idx: np.ndarray, betas: bool = True
) -> np.ndarray:
    """d points[unit, idx] / d [poses, betas, Rh, Th]: (n, 3, J*3 + nb + 6).

    The model's column order (that of ``BodyModel.keypoints_jacobian``); the beta columns
    are zero when ``betas`` is False (fixed shape: skip their cost).
    """
    idx = np.asarray(idx, dtype=np.int64)
    nj, nb = proxy.num_joints, proxy.num_betas
    n = len(idx)
    out = np.zeros((n, 3, nj * 3 + nb + 6))
    if n == 0:
        return out
    rot, t = posed.rot[unit], posed.t[unit]
    # c_kj = w_kj (Grot_j v_k + (Gt_j - Grot_j J_j)), dense over the joints (few samples):
    # Grot_j v_k for every j is one (n, 3) x (3, J*3) product
    rv = (posed.shaped[unit, idx] @ rot.reshape(nj * 3, 3).T).reshape(n, nj, 3)
    cd = proxy.W[idx, :, None] * (rv + posed.offset[unit][None])
    wsub = proxy.Wsub[idx]  # (n, J)
    dvec = np.matmul(cd.transpose(0, 2, 1), proxy.subtree)  # (n, 3, J): subtree sums
    dvec -= wsub[:, None, :] * t.T[None]
    # out[k, c, (i, a)] = cross(omega_i[:, a], dvec[k, :, i])[c]
    om = posed.omega[unit].transpose(1, 0, 2)[None]  # (1, 3[c], J, 3[a])
    d = dvec[..., None]  # (n, 3, J, 1)
    pose = out[:, :, : nj * 3].reshape(n, 3, nj, 3)
    pose[:, 0] = om[:, 1] * d[:, 2] - om[:, 2] * d[:, 1]
    pose[:, 1] = om[:, 2] * d[:, 0] - om[:, 0] * d[:, 2]
    pose[:, 2] = om[:, 0] * d[:, 1] - om[:, 1] * d[:, 0]
    # d p / d Rh[a] = Jl(Rh)[:, a] x (p - Th)
    v = (posed.points[unit, idx] - posed.Th[unit])[:, :, None]  # (n, 3, 1)
    jl = posed.jl_rh[unit]  # (3[c], 3[a])
    rh = out[:, :, nj * 3 + nb : nj * 3 + nb + 3]
    rh[:, 0] = jl[1] * v[:, 2] - jl[2] * v[:, 1]
    rh[:, 1] = jl[2] * v[:, 0] - jl[0] * v[:, 2]
    rh[:, 2] = jl[0] * v[:, 1] - jl[1] * v[:, 0]
    out[:, :, nj * 3 + nb + 3 :] = np.eye(3)
    if betas and nb:
        # the (sample, joint) pairs of the selected samples: pk is sorted, each a run
        starts = np.searchsorted(proxy.pk, idx)
        counts = np.searchsorted(proxy.pk, idx, side="right") - starts
        sel = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        row = np.repeat(np.arange(n), counts)
        pj = proxy.pj[sel]
        sd = proxy.shapedirs.reshape(-1, 3, nb)
        diff = sd[proxy.pk[sel]] - proxy.js.reshape(nj, 3, nb)[pj]  # (Ps, 3, nb)
        t1 = proxy.pw[sel, None, None] * np.matmul(posed.rot[unit][pj], diff)
        dbeta = np.zeros((n, 3, nb))
        np.add.at(dbeta, row, t1)
        gb = np.matmul(posed.parent_rot[unit], proxy.bone_js)  # (J, 3, nb)
        dbeta += np.einsum("km,mcn->kcn", wsub, gb)
        out[:, :, nj * 3 : nj * 3 + nb] = dbeta
    return out


@dataclass(frozen=True)
class Contacts:
    """Penetrating samples of body a inside body b: a's sample ``i``, b's nearest sample
    ``j``, depth (A,) metres (margin included, > 0) and b's normal (A, 3) at j."""

    i: np.ndarray
    j: np.ndarray
    depth: np.ndarray
    normal: np.ndarray


def _in_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.flatnonzero(((p >= lo) & (p <= hi)).all(1))


def find_contacts(
    pa: np.ndarray,
    pb: np.ndarray,
    nb: np.ndarray,
    margin: float = 0.0,
    max_depth: float = 0.08,
    na: np.ndarray | None = None,
    max_cos: float = FACING_COS,
    cand_a: np.ndarray | None = None,
    cand_b: np.ndarray | None = None,
) -> Contacts:
    """Samples of a (pa (N, 3)) behind the tangent plane of their nearest sample of b
    (pb (M, 3), outward normals nb (M, 3)), within ``max_depth`` of it (metres).

    na: a's normals (N, 3); when given, a pair counts only if the two surfaces face each
    other (``na . nb < max_cos``): a point that went through a thin part of b (a hand)
    sees the far side's normal, parallel to its own, and would be pushed the wrong way.
    cand_a, cand_b: optional sample indices to consider (from :func:`near_parts`).
    """
    pad = max_depth + margin
    empty = Contacts(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)))
    ca = np.arange(len(pa)) if cand_a is None else cand_a
    cb = np.arange(len(pb)) if cand_b is None else cand_b
    if len(ca) == 0 or len(cb) == 0:
        return empty
    sub_b = pb[cb]
    ia = ca[_in_box(pa[ca], sub_b.min(0) - margin, sub_b.max(0) + margin)]
    if len(ia) == 0:
        return empty
    q = pa[ia]
    jb = cb[_in_box(sub_b, q.min(0) - pad, q.max(0) + pad)]
    if len(jb) == 0:
        return empty
    dist, k = cKDTree(pb[jb]).query(q, distance_upper_bound=pad)
    ok = np.isfinite(dist)
    ia, k = ia[ok], k[ok]
    j = jb[k]
    depth = np.einsum("ij,ij->i", pb[j] - pa[ia], nb[j]) + margin
    hit = depth > 0
    if na is not None:
        hit &= np.einsum("ij,ij->i", na[ia], nb[j]) < max_cos
    return Contacts(ia[hit], j[hit], depth[hit], nb[j[hit]])


def part_boxes(proxy: SurfaceProxy, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned boxes (..., Q, 3) lo, hi of each part's samples; points (..., N, 3)."""
    return (
        np.minimum.reduceat(points, proxy.part_starts, axis=-2),
        np.maximum.reduceat(points, proxy.part_starts, axis=-2),
    )


def near_parts(
    proxy: SurfaceProxy, pa: np.ndarray, pb: np.ndarray, pad: float
) -> tuple[np.ndarray, np.ndarray]:
    """Samples of a and of b whose part boxes come within ``pad`` of a part box of the
    other body (the cheap gate: limbs and torsos far from the other person drop out)."""
    lo_a, hi_a = part_boxes(proxy, pa)
    lo_b, hi_b = part_boxes(proxy, pb)
    lo_a -= pad  # a's boxes grown by pad: one padding serves both tests
    hi_a += pad
    meet = _boxes_overlap(lo_a, hi_a, lo_b, hi_b)
    qa: np.ndarray = meet.any(1)  # type: ignore[assignment]  # stubs: any(axis) of 2-D is 1-D
    qb: np.ndarray = meet.any(0)  # type: ignore[assignment]  # (same)
    if not qa.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ca, cb = _part_samples(proxy, qa), _part_samples(proxy, qb)
    # then only the samples inside a (grown) box of a near part of the other body
    ca = ca[_in_any_box(pa[ca], lo_b[qb] - pad, hi_b[qb] + pad)]
    cb = cb[_in_any_box(pb[cb], lo_a[qa], hi_a[qa])]
    return ca, cb


def _in_any_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Mask (N,) of points (N, 3) inside at least one of the boxes lo, hi (Q, 3)."""
    if len(p) == 0 or len(lo) == 0:
        return np.zeros(len(p), bool)
    return _boxes_overlap(p, p, lo, hi).any(1)  # type: ignore[return-value]  # (as above)


def _boxes_overlap(lo_a, hi_a, lo_b, hi_b) -> np.ndarray:
    """(n, m) whether boxes lo_a, hi_a (n, 3) and lo_b, hi_b (m, 3) overlap (closed);
    one coordinate at a time (a reduction over a last axis of 3 is slow in NumPy)."""
    out = None
    for c in range(3):
        m = (lo_a[:, c, None] <= hi_b[None, :, c]) & (lo_b[None, :, c] <= hi_a[:, c, None])
        out = m if out is None else out & m
    assert out is not None
    return out


def _part_samples(proxy: SurfaceProxy, parts: np.ndarray) -> np.ndarray:
    """Samples (sorted) of the parts flagged in ``parts`` (Q,)."""
    return np.flatnonzero(parts[proxy.part_of])


def _facing_pairs(A, NA, B, NB, ca, cb, margin, max_depth, band):
    """Both directions over candidate sets with one distance matrix: (i, j, e, n) of a's
    samples in b, then of b's samples in a (i the penetrating body's sample). A (n, 3),
    NA (n, 3): a's candidate points ``ca`` (n,) and their normals; B, NB, cb: b's."""
    d2 = np.einsum("ij,ij->i", A, A)[:, None] + np.einsum("ij,ij->i", B, B)[None] - 2.0 * A @ B.T
    lim = (max_depth + margin) ** 2
    out = []
    for P, NP, Q, NQ, cp, cq, d in ((A, NA, B, NB, ca, cb, d2), (B, NB, A, NA, cb, ca, d2.T)):
        k = np.argmin(d, axis=1)
        near = d[np.arange(len(k)), k] <= lim
        nq = NQ[k]
        e = np.einsum("ij,ij->i", Q[k] - P, nq) + margin
        hit = near & (e > -band) & (np.einsum("ij,ij->i", NP, nq) < FACING_COS)
        out.append((cp[hit], cq[k[hit]], e[hit], nq[hit]))
    return out


def contact_rows(
    proxy: SurfaceProxy,
    posed: PosedSurface,
    a: int,
    b: int,
    weight: float,
    margin: float = 0.0,
    max_depth: float = 0.08,
    betas_a: bool = True,
    betas_b: bool = True,
    band: float = 0.0,
    gate: bool = True,
):
    """Residual rows of the penetration penalty between bodies a and b of ``posed``.

    Returns r (R,), Ja (R, C), Jb (R, C) with C = J*3 + nb + 6 model columns, R the rows
    of a-in-b then b-in-a contacts; cost = 0.5 |r|^2. With ``band`` > 0 (metres) points
    up to ``band`` outside the other body are returned too, with r < 0 (for a caller that
    linearises the rows and applies the hinge itself). gate: consider only samples near
    the other body's nearby parts (:func:`near_parts`; fast, for the fit); False tests
    every sample with :func:`find_contacts` (KD-trees; thorough, for ground truth).
    """
    sw = np.sqrt(weight)
    pts = posed.points
    ncol = proxy.num_joints * 3 + proxy.num_betas + 6
    none = np.zeros(0), np.zeros((0, ncol)), np.zeros((0, ncol))
    if gate:
        ca, cb = near_parts(proxy, pts[a], pts[b], margin + band + GATE_PAD_M)
        if len(ca) == 0 or len(cb) == 0:
            return none
        ab, ba = _facing_pairs(
            pts[a, ca],
            posed.normals_of(a, ca),
            pts[b, cb],
            posed.normals_of(b, cb),
            ca,
            cb,
            margin,
            max_depth,
            band,
        )
    else:
        nrm = posed.normals
        ab, ba = (
            astuple(find_contacts(pts[x], pts[y], nrm[y], margin + band, max_depth, nrm[x]))
            for x, y in ((a, b), (b, a))
        )
        ab = ab[:2] + (ab[2] - band, ab[3])
        ba = ba[:2] + (ba[2] - band, ba[3])
    na = len(ab[0])
    if na + len(ba[0]) == 0:
        return none
    # a's points in a contact: its own penetrating samples and its nearest samples to b's
    # (a point in several rows is differentiated once per row: cheaper than np.unique)
    Ga = surface_jacobian(proxy, posed, a, np.concatenate([ab[0], ba[1]]), betas_a)
    Gb = surface_jacobian(proxy, posed, b, np.concatenate([ab[1], ba[0]]), betas_b)
    # a in b: e = n_j (q_j - p_i) + m;  b in a: e = n_i (p_i - q_j) + m (roles swapped)
    # signed, weighted normals: -sqrt(w) n for a-in-b rows, +sqrt(w) n for b-in-a rows
    n = np.concatenate([-sw * ab[3], sw * ba[3]])
    Ja = np.einsum("rc,rcp->rp", n, Ga)
    Jb = np.einsum("rc,rcp->rp", -n, Gb)
    return sw * np.concatenate([ab[2], ba[2]]), Ja, Jb


def max_penetration(proxy: SurfaceProxy, posed: PosedSurface, a: int, b: int) -> float:
    """Deepest proxy penetration (metres, 0 if none) between bodies a and b of ``posed``."""
    pts, nrm = posed.points, posed.normals
    d = [find_contacts(pts[x], pts[y], nrm[y], na=nrm[x]).depth for x, y in ((a, b), (b, a))]
    depth = np.concatenate(d)
    return float(depth.max()) if depth.size else 0.0
