"""Silhouettes in the fit: the body's projected outline pulled onto the person's mask.

Targets (:func:`person_targets`): per view, the foreground mask (distorted camera image,
:class:`closecap.types.FrameMasks`) is resampled onto the ideal pinhole image the fit
projects into, and split between the frame's people: each person's region is its
projected 3D skeleton drawn as thick limbs (width from its 2D size); a foreground pixel
goes to the nearest person whose region covers it, people taken front to back (the
median depth of their keypoints), and pixels another person covers are "ignored" for a
person behind it (it may be hidden there). The person's signed distance map is then
``+distance to its mask`` outside and ``-distance to the background`` inside, in
full-resolution pixels.

Term (:class:`SilhouetteTerm`): ``n`` vertices of the mesh (a fixed spread subset) are
outline vertices of a view when they project onto the boundary of the body's own
silhouette there (its faces turned to the camera rasterised) and not onto an ignored
pixel. Each gives the row
``sqrt(w_v) * gm(d)``, ``d`` the signed distance at its projection and ``gm`` the
Geman-McClure square-root residual (sigma ``sigma_rel`` times the person's 2D height):
outline vertices outside the mask are pulled in, those inside pushed out to its edge;
mask errors far from the body fade. ``w_v = weight * 23 / (number of outline rows)``: a
view's outline weighs as much as 23 keypoints at the given weight. The outline is chosen
when the normal equations are built and kept for the cost-only trial steps, so the cost
the solver compares is that of the rows it linearised. Jacobian: the distance map's
gradient (bilinear) through the pinhole projection and the vertices' exact model
Jacobian (the body model with a vertex-selecting regressor).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse as sp

from closecap.cameras import Rig, project
from closecap.fit.config import Stage
from closecap.fit.energy import NormalEquations, Point
from closecap.fit.problem import FitProblem, Unit
from closecap.fit.robust import gm_sqrt_residual
from closecap.fit.solver import solve

NUM_VERTICES = 1000  # outline candidates per body
MAX_CONTOUR = 150  # mask edge points per view and person
GRAZING = 0.3  # an outline vertex's normal is within acos(0.3) = 73 deg of the view's normal plane
# the body parts a frame's silhouette rows move (fit.sequence's per-frame term): the
# vertices skinned mostly to these joints (shins, feet, forearms, hands), where the
# COCO keypoints leave the outline free (no toe, heel or finger keypoints)
LIMB_JOINTS = (
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_foot",
    "right_foot",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)
# the per-frame limb term chooses its outline again once a limb vertex moved this far
# (full-resolution pixels) since (a rasterisation per person and view each time)
RESELECT_PX = 3.0
LIMBS = ((5, 7), (7, 9), (6, 8), (8, 10), (11, 13), (13, 15), (12, 14), (14, 16), (0, 5), (0, 6))
TORSO = (5, 6, 12, 11)


@dataclass(frozen=True)
class ViewTarget:
    """One person's silhouette target in one view, on the ideal pinhole image at
    ``scale``: sdf (h, w) float32 signed distance (full-resolution pixels, > 0 outside
    the person's mask), ignore (h, w) bool (pixels where the person may be hidden),
    sigma: Geman-McClure sigma, full-resolution pixels."""

    sdf: np.ndarray
    ignore: np.ndarray
    scale: float
    sigma: float
    contour: np.ndarray  # (C, 2) mask pixels (x, y) on the person's own mask edge


def ideal_mask(cam, mask: np.ndarray, scale: float) -> np.ndarray:
    """A mask of the distorted image (h, w) resampled onto the ideal pinhole image of the
    same size (nearest); unchanged when the camera has no distortion."""
    if not np.any(np.asarray(cam.dist) != 0):
        return mask
    map1, map2 = _ideal_maps(cam, mask.shape, scale)
    return np.asarray(cv2.remap(mask, map1, map2, cv2.INTER_NEAREST))


_MAPS: dict = {}  # (camera name, K, dist, shape, scale) -> remap tables


def _ideal_maps(cam, shape, scale):
    """cv2.remap tables taking the distorted mask onto the ideal pinhole image."""
    K, dist = np.asarray(cam.K, float), np.asarray(cam.dist, float)
    key = (cam.name, K.tobytes(), dist.tobytes(), tuple(shape), float(scale))
    if key not in _MAPS:
        if len(_MAPS) > 32:
            _MAPS.clear()
        h, w = shape
        ys, xs = np.mgrid[0:h, 0:w].astype(float)
        px = np.stack([(xs + 0.5) / scale - 0.5, (ys + 0.5) / scale - 0.5], -1).reshape(-1, 2)
        R, t = np.asarray(cam.R, float), np.asarray(cam.t, float)
        rays = np.linalg.solve(K, np.concatenate([px, np.ones((len(px), 1))], 1).T).T
        world = (rays - t.reshape(3)) @ R  # the ideal pixel's ray at depth 1, in world
        d = project(cam, world) * scale + 0.5 * scale - 0.5
        _MAPS[key] = (
            d[:, 0].reshape(h, w).astype(np.float32),
            d[:, 1].reshape(h, w).astype(np.float32),
        )
    return _MAPS[key]


def _region(rig: Rig, v: int, kp3d: np.ndarray, shape, scale: float):
    """(region mask, median depth, 2D height in full pixels) of a person's skeleton."""
    ok = (kp3d[:, 3] > 0.05) & np.isfinite(kp3d).all(1)
    if ok.sum() < 4:
        return None
    p = kp3d[:, :3] @ rig.M[v].T + rig.m[v]
    if np.median(p[ok, 2]) <= 0:
        return None
    uv = p[:, :2] / np.maximum(p[:, 2:], 1e-6)
    q = uv * scale + 0.5 * scale - 0.5
    height = float(np.ptp(uv[ok, 1]))
    th = max(2, int(round(0.12 * height * scale)))
    reg = np.zeros(shape, np.uint8)
    for a, b in LIMBS:
        if ok[a] and ok[b]:
            cv2.line(
                reg, tuple(np.round(q[a]).astype(int)), tuple(np.round(q[b]).astype(int)), 1, th
            )
    if ok[list(TORSO)].all():
        cv2.fillConvexPoly(reg, np.round(q[list(TORSO)]).astype(np.int32), 1)
    pad = max(1, int(round(0.08 * height * scale)))
    reg = cv2.dilate(reg, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * pad + 1,) * 2))
    return reg > 0, float(np.median(p[ok, 2])), height


def person_targets(
    cams, rig: Rig, masks, skeletons: dict[int, np.ndarray], sigma_rel: float = 0.05
) -> dict[int, list[ViewTarget | None]]:
    """Each person's per-view targets from a frame's masks (:class:`FrameMasks`) and the
    people's 3D skeletons {id: (K, 4)} (module docstring)."""
    out: dict[int, list[ViewTarget | None]] = {pid: [] for pid in skeletons}
    s = float(masks.scale)
    for v, cam in enumerate(cams):
        m = masks.views[v] if v < len(masks.views) else None
        if m is None:
            for pid in out:
                out[pid].append(None)
            continue
        fg = ideal_mask(cam, np.asarray(m, np.uint8), s) > 0
        regions = {pid: _region(rig, v, k, fg.shape, s) for pid, k in skeletons.items()}
        order = sorted((r[1], pid) for pid, r in regions.items() if r is not None)
        claimed = np.zeros(fg.shape, bool)
        for _, pid in order:
            reg, _, height = regions[pid]
            own = fg & reg & ~claimed
            ignore = (claimed & reg) | (fg & ~reg)  # hidden behind someone nearer; not its
            claimed |= reg & fg
            others = [regions[o][0] for _, o in order if o != pid]
            if others:  # pixels of people behind it are the background's edge, not its
                ignore |= np.logical_or.reduce(others) & fg & ~own
            out[pid].append(_target(own, ignore, s, sigma_rel * height))
        for pid, r in regions.items():
            if r is None:
                out[pid].append(None)
    return out


def _target(own: np.ndarray, ignore: np.ndarray, scale: float, sigma: float) -> ViewTarget | None:
    if own.sum() < 20:
        return None
    m = own.astype(np.uint8)
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
    inside = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    d = np.where(m > 0, -(inside - 0.5), outside - 0.5).astype(np.float32)
    edge = (m - cv2.erode(m, np.ones((3, 3), np.uint8))) > 0
    near_ignore = cv2.dilate(ignore.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    edge[:2], edge[-2:], edge[:, :2], edge[:, -2:] = False, False, False, False
    ys, xs = np.nonzero(edge & ~near_ignore)
    pts = np.stack([xs, ys], 1).astype(float)
    if len(pts) > MAX_CONTOUR:
        pts = pts[np.linspace(0, len(pts) - 1, MAX_CONTOUR).round().astype(int)]
    return ViewTarget(d / scale, ignore, scale, max(float(sigma), 2.0), pts)


def _bilinear(img: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """img (h, w) at points q (N, 2) (x, y), clamped to the image, and its gradient
    d/dq (N, 2) (zero across the clamped border)."""
    h, w = img.shape
    x = np.clip(q[:, 0], 0, w - 1.001)
    y = np.clip(q[:, 1], 0, h - 1.001)
    x0, y0 = x.astype(int), y.astype(int)
    fx, fy = x - x0, y - y0
    a, b = img[y0, x0], img[y0, x0 + 1]
    c, d = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    val = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
    gx = ((b - a) * (1 - fy) + (d - c) * fy) * (x == q[:, 0])
    gy = ((c - a) * (1 - fx) + (d - b) * fx) * (y == q[:, 1])
    return val, np.stack([gx, gy], 1)


def _vertex_normals(verts: np.ndarray, faces: np.ndarray, incidence=None) -> np.ndarray:
    """Unit area-weighted vertex normals (N, 3) of a mesh; ``incidence``: a sparse
    (n, F) vertex-face matrix (:func:`_incidence`) for the normals of n vertices only."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    if incidence is None:
        incidence = _incidence(faces, len(verts), np.arange(len(verts)))
    n = np.asarray(incidence @ fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _incidence(faces: np.ndarray, num_vertices: int, rows: np.ndarray) -> sp.csr_matrix:
    """(len(rows), F) 0/1 matrix: vertex ``rows[i]`` is a corner of face f."""
    f = np.asarray(faces)
    A = sp.csr_matrix(
        (np.ones(f.size), (f.reshape(-1), np.repeat(np.arange(len(f)), 3))),
        shape=(num_vertices, len(f)),
    )
    return A[np.asarray(rows)]


@functools.lru_cache(maxsize=4)
def _subset(num_vertices: int, count: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.sort(rng.choice(num_vertices, min(count, num_vertices), replace=False))


def vertex_model(model, vertices: np.ndarray):
    """The body model whose "keypoints" are ``vertices`` (their exact Jacobians)."""
    n = len(vertices)
    reg = sp.csr_matrix((np.ones(n), (np.arange(n), vertices)), shape=(n, model.num_vertices))
    return dataclasses.replace(model, keypoint_regressor=reg)


class SilhouetteTerm:
    """The silhouette rows of a problem's units (module docstring).

    layout: the problem (unpacks x); targets: per unit, per view a ViewTarget or None;
    weight: relative to a view's keypoints; stages: the term is on in stages with
    ``data_weight > 0``; parts: joint names (e.g. ``LIMB_JOINTS``) whose vertices alone
    give rows (None: every vertex): the outline is still that of the whole body, and a
    mask edge point whose nearest outline vertex lies elsewhere gives no row;
    reselect_px: the outline (a rasterisation per unit and view) is chosen again at a
    linearisation only where a row vertex moved more than this (full-resolution pixels)
    since it was chosen (None: at every linearisation).
    """

    name = "silhouette"

    def __init__(
        self,
        model,
        rig: Rig,
        layout,
        targets,
        weight: float = 1.0,
        parts: tuple[str, ...] | None = None,
        reselect_px: float | None = None,
    ):
        self.model, self.rig, self.layout = model, rig, layout
        self.targets, self.w = targets, float(weight)
        self.idx = _subset(model.num_vertices, NUM_VERTICES)
        # (n,) bool: the subset's vertices that give rows; rows: their indices in it
        self.allowed = (
            np.ones(len(self.idx), bool) if parts is None else part_vertices(model, parts)[self.idx]
        )
        self.rows = np.flatnonzero(self.allowed)
        self.vmodel = _vertex_model_cached(model, tuple(int(i) for i in self.idx[self.rows]))
        # the outline is chosen again at every linearisation (None), or only once a row
        # vertex moved more than reselect_px full-resolution pixels in a view since
        self.reselect_px = reselect_px
        self._chosen_at: np.ndarray | None = None  # (B, V, n, 2) pixels of the rows then
        self.faces = np.asarray(model.faces)
        rest = model.rest_mesh()
        tri = rest[self.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        # focal length per view (pixels): M = K R, so |M[0] x M[2]| = |(fx, s)|
        self._focal = np.linalg.norm(np.cross(rig.M[:, 0], rig.M[:, 2]), axis=1)
        self.spacing_m = float(np.sqrt(area.sum() / len(self.idx)))
        # camera centres (world): M = K R, m = K t -> c = -M^-1 m
        self.centres = -np.linalg.solve(rig.M, rig.m[..., None])[..., 0]
        self._incidence = _incidence(self.faces, model.num_vertices, self.idx)
        # +1 when the faces' corner order makes (v1 - v0) x (v2 - v0) point outwards
        # (the rest mesh's signed volume is positive), else -1
        volume = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
        self._outward = 1.0 if volume > 0 else -1.0
        self._outline: list[list[tuple[np.ndarray, np.ndarray] | None]] | None = None

    def weight(self, stage: Stage) -> float:
        return self.w if stage.data_weight > 0 else 0.0

    def _params(self, x):
        pose_body, betas, Rh, Th = self.layout.unpack(x)
        poses = np.concatenate([np.zeros((len(pose_body), 3)), pose_body], axis=1)
        return poses, betas, Rh, Th

    def select_outline(self, x: np.ndarray) -> list[list[tuple[np.ndarray, np.ndarray] | None]]:
        """Per unit and view, (outline vertices giving rows (indices into ``rows``), mask
        edge points (C, 2) full-resolution ideal pixels matched to them), or None."""
        verts = self.model.forward(*self._params(x)).vertices
        out = []
        for u, tv in enumerate(self.targets):
            vu, f = verts[u], self.faces
            fn = np.cross(vu[f[:, 1]] - vu[f[:, 0]], vu[f[:, 2]] - vu[f[:, 0]])
            normals = _vertex_normals(vu, f, self._incidence)
            row: list[tuple[np.ndarray, np.ndarray] | None] = []
            for v, t in enumerate(tv):
                if t is None:
                    row.append(None)
                    continue
                h, w = t.sdf.shape
                p = verts[u] @ self.rig.M[v].T + self.rig.m[v]
                if np.any(p[:, 2] <= 1e-3):
                    row.append(None)
                    continue
                uv = p[:, :2] / p[:, 2:]
                q = uv * t.scale + 0.5 * t.scale - 0.5
                body = np.zeros((h, w), np.uint8)
                # a closed mesh's silhouette is that of its faces turned to the camera:
                # half the triangles to fill (the filling's cost is per triangle)
                to_cam = self.centres[v] - verts[u][self.faces[:, 0]]
                front = np.einsum("fi,fi->f", fn, to_cam) * self._outward > 0
                tri = np.round(q[self.faces[front]] * 4).astype(np.int32)  # 2 fractional bits
                cv2.fillPoly(body, tri, 1, lineType=cv2.LINE_8, shift=2)
                edge = body - cv2.erode(body, np.ones((3, 3), np.uint8))
                on_edge = cv2.dilate(edge, np.ones((3, 3), np.uint8)) > 0
                qs = np.round(q[self.idx]).astype(int)
                ins = (qs[:, 0] >= 0) & (qs[:, 0] < w) & (qs[:, 1] >= 0) & (qs[:, 1] < h)
                sel = np.flatnonzero(ins)
                ray = verts[u, self.idx[sel]] - self.centres[v]
                ray /= np.linalg.norm(ray, axis=1, keepdims=True)
                grazing = np.abs(np.sum(ray * normals[sel], 1)) < GRAZING
                keep = on_edge[qs[sel, 1], qs[sel, 0]] & ~t.ignore[qs[sel, 1], qs[sel, 0]] & grazing
                sel = sel[keep]  # the whole body's outline (indices into the subset)
                c = (t.contour + 0.5) / t.scale - 0.5  # full-resolution ideal pixels
                if len(sel) and len(c) and not self.allowed.all():
                    # edge points whose nearest outline vertex is of the parts that move
                    e = uv[self.idx[sel]][None] - c[:, None]
                    near = sel[np.argmin(np.einsum("csi,csi->cs", e, e), axis=1)]
                    c = c[self.allowed[near]]
                mine = sel[self.allowed[sel]]
                pos = np.searchsorted(self.idx[self.rows], self.idx[mine])
                row.append((pos, c) if len(pos) >= 5 else None)
            out.append(row)
        return out

    def add(self, at: Point, weight: float, ne: NormalEquations | None) -> float:
        params = self._params(at.x)
        if ne is None:
            X, dX = self.vmodel.keypoints(*params), None
        else:
            X, dX = self.vmodel.keypoints_jacobian(*params, columns=self.layout.cols)
            dX = np.ascontiguousarray(dX)
            Hu, gu = ne.local()
        if self._outline is None or (ne is not None and self._moved(X)):
            self._outline = self.select_outline(at.x)
            self._tols = self._dead_zones(X)
            self._chosen_at = self._pixels(X)
        cost = 0.0
        for u, row in enumerate(self._outline):
            Js, rs = [], []
            for v, outline in enumerate(row):
                t = self.targets[u][v]
                if t is None:
                    continue
                self._tol = self._tols[u]
                rows = self._view_rows(X[u], t, v, outline, weight, ne is not None)
                for r, A, idx in rows:  # r (n, c), A (n, c, 3) = dr/dX of vertices idx
                    cost += 0.5 * float(np.sum(r * r))
                    if ne is None or not len(idx):
                        continue
                    assert dX is not None  # computed with ne
                    Js.append(np.einsum("ncj,njp->ncp", A, dX[u, idx]).reshape(-1, dX.shape[-1]))
                    rs.append(r.reshape(-1))
            if Js:  # one product per unit: many small ones cost more than their flops
                Jr, r = np.concatenate(Js), np.concatenate(rs)
                Hu[u] += Jr.T @ Jr
                gu[u] += Jr.T @ r
        return cost

    def _pixels(self, X: np.ndarray) -> np.ndarray:
        """(B, V, n, 2) ideal pixels of the rows' vertices X (B, n, 3) world metres."""
        p = np.einsum("vij,bnj->bvni", self.rig.M, X) + self.rig.m[None, :, None]
        return p[..., :2] / np.maximum(p[..., 2:], 1e-6)

    def _moved(self, X: np.ndarray) -> bool:
        """Whether the outline is to be chosen again at X (see ``reselect_px``)."""
        if self.reselect_px is None or self._chosen_at is None:
            return True
        step = np.linalg.norm(self._pixels(X) - self._chosen_at, axis=-1)
        return bool(step.max(initial=0.0) > self.reselect_px)

    def _dead_zones(self, X: np.ndarray) -> np.ndarray:
        """(B, V) half the subset's vertex spacing in pixels at each unit's depth; X
        (B, n, 3) the subset's vertices, world metres."""
        z = np.einsum("vj,bnj->bvn", self.rig.M[:, 2], X) + self.rig.m[None, :, 2:3]
        return 0.5 * self.spacing_m * self._focal[None] / np.maximum(np.median(z, axis=2), 1e-3)

    def _view_rows(self, X, t: ViewTarget, v: int, outline, weight: float, jac: bool):
        """The rows of one unit in one view: (r, dr/dX, vertex indices) for the vertices
        outside the mask (pulled in) and for the mask's edge points (each pulling its
        nearest outline vertex out to it); X (n, 3) the ``rows`` vertices, world metres;
        outline: :meth:`select_outline`'s entry of the unit and view."""
        M = self.rig.M[v]
        p = X @ M.T + self.rig.m[v]
        z = np.maximum(p[:, 2], 1e-6)
        uv = p[:, :2] / z[:, None]
        q = uv * t.scale + 0.5 * t.scale - 0.5
        out = []
        # precision: subset vertices outside the person's mask (and not where it may hide)
        qi = np.clip(np.round(q).astype(int), 0, np.array(t.sdf.shape[::-1]) - 1)
        free = ~t.ignore[qi[:, 1], qi[:, 0]]
        d, gq = _bilinear(t.sdf, q)
        d = np.where(free, np.maximum(d, 0.0), 0.0)
        wv = np.sqrt(weight * 23.0 / max(1, int(free.sum())))
        s2 = t.sigma**2 + d * d
        r = (wv * t.sigma * d / np.sqrt(s2))[:, None]
        live = np.flatnonzero(d > 0)
        A = np.zeros((len(live), 1, 3))
        duv = None
        if jac:
            duv = (M[None, :2, :] - uv[:, :, None] * M[None, 2:3, :]) / z[:, None, None]
            if len(live):
                dr = wv * t.sigma**3 / s2[live] ** 1.5
                A = (dr[:, None] * np.einsum("ni,nij->nj", gq[live] * t.scale, duv[live]))[:, None]
        out.append((r[live], A, live))
        # recall: the mask's edge points and their nearest outline vertices
        if outline is not None and len(outline[1]):
            sel, c = outline
            e = uv[sel][None] - c[:, None]  # (C, S, 2)
            near = sel[np.argmin(np.einsum("csi,csi->cs", e, e), axis=1)]
            err = uv[near] - c
            # a dead zone of half the subset's vertex spacing (pixels at the body's depth,
            # fixed with the outline): the nearest subset vertex of a true edge point is
            # that far off even at the true shape
            tol = self._tol[v]
            n_err = np.maximum(np.linalg.norm(err, axis=1), 1e-9)
            k = np.maximum(1.0 - tol / n_err, 0.0)
            dz = k[:, None, None] * np.eye(2) + (k > 0)[:, None, None] * (tol / n_err**3)[
                :, None, None
            ] * (err[:, :, None] * err[:, None, :])
            err = err * k[:, None]
            wc = np.sqrt(weight * 23.0 / len(c))
            rr, G = gm_sqrt_residual(err, t.sigma)
            A2 = np.zeros((len(c), 2, 3))
            if jac:
                assert duv is not None  # computed above when jac
                A2 = wc * np.einsum("nij,njl,nlk->nik", G, dz, duv[near])
            out.append((wc * rr, A2, near))
        return out


def part_vertices(model, parts: tuple[str, ...]) -> np.ndarray:
    """(N,) bool: the mesh vertices whose largest skinning weight is one of the joints
    named ``parts`` (names of ``model.joint_names``)."""
    names = list(model.joint_names)
    joints = [names.index(n) for n in parts]
    return np.isin(np.argmax(np.asarray(model.weights), axis=1), joints)


@functools.lru_cache(maxsize=4)
def _vertex_model_cached(model, vertices: tuple[int, ...]):
    return vertex_model(model, np.array(vertices, int))


def refine_shape(
    model,
    rig: Rig,
    prior,
    samples,
    betas: np.ndarray,
    blocks: np.ndarray,
    targets,
    config,
    joint_limits=None,
    weight: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The shared shape of one person refined with silhouettes: the sampled frames
    (:class:`closecap.fit.frame.PersonObs`, their blocks (S, D+6) and betas (nb,) from
    the keypoint fit) fitted again in the config's last stage with the silhouette term
    (targets: per sample, per view a ViewTarget or None). Returns betas, blocks."""
    units = [
        Unit(
            person=p.id,
            frame=p.frame,
            obs=p.obs,
            conf=p.conf,
            sigma=p.sigma,
            betas=np.asarray(betas, float),
            shape_group=0,
            skeleton=p.keypoints3d,
        )
        for p in samples
    ]
    problem = FitProblem(
        model, rig, prior, units, config, num_shape_groups=1, joint_limits=joint_limits
    )
    problem.add_unit_term(SilhouetteTerm(model, rig, problem, targets, weight))
    stage = config.stages[-1]
    x = np.concatenate([np.asarray(blocks, float).reshape(-1), np.asarray(betas, float)])
    if config.robust.views:
        problem.update_view_weights(x)
    extra = {"radius": 0.1} if config.solver == "dogleg" else {}
    res = solve(
        lambda z: problem.evaluate(z, stage),
        x,
        method=config.solver,
        max_iterations=stage.iterations,
        step_tol=config.step_tol,
        cost_rtol=config.cost_rtol if stage.cost_rtol is None else stage.cost_rtol,
        blocks=problem.blocks,
        cost=lambda z: problem.cost(z, stage),
        **extra,
    )
    pose_body, betas_u, Rh, Th = problem.unpack(res.x)
    return betas_u[0], np.concatenate([pose_body, Rh, Th], axis=1)
