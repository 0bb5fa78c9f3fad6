"""Mesh rendering with correct occlusion, through a real OpenGL rasteriser.

Uses moderngl on a headless EGL context (Mesa's llvmpipe on CPU-only machines,
the GPU driver where there is one); install with ``pip install 'closecap[render]'``.
Rendering is pinhole; lens distortion is applied afterwards by remapping the
rendered image through the camera's distortion model (:func:`closecap.cameras.project`
convention), so overlays line up with distorted camera images.

Camera convention: OpenCV (x right, y down, z forward), ``x_cam = R X + t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from closecap.cameras import Camera, focal_from_fov, look_at, undistort_pixels
from closecap.errors import CloseCapError, MissingExtraError

_VERT = """
#version 330
uniform mat4 mvp;
uniform mat4 mv;
in vec3 in_pos;
in vec3 in_color;
out vec3 v_cam;
flat out vec3 v_color;
void main() {
    vec4 pc = mv * vec4(in_pos, 1.0);
    v_cam = pc.xyz;
    v_color = in_color;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""
_FRAG = """
#version 330
in vec3 v_cam;
flat in vec3 v_color;
out vec4 f_color;
void main() {
    vec3 n = normalize(cross(dFdx(v_cam), dFdy(v_cam)));
    vec3 l1 = normalize(vec3(0.3, -0.6, -1.0));
    vec3 l2 = normalize(vec3(-0.5, 0.2, -0.6));
    float d = 0.25 + 0.6 * abs(dot(n, l1)) + 0.25 * abs(dot(n, l2));
    f_color = vec4(v_color * d, 1.0);
}
"""


@dataclass(frozen=True)
class MeshItem:
    """A mesh to draw: vertices (V, 3) world metres, faces (F, 3), RGB colour in [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[float, float, float]


_NEAR, _FAR = 0.05, 100.0  # clip planes, metres in front of the camera


def opengl_projection(
    K: np.ndarray, width: int, height: int, near: float = _NEAR, far: float = _FAR
) -> np.ndarray:
    """(4, 4) OpenGL clip matrix for an OpenCV camera looking down +z (column vectors).

    The rendered image comes out with row 0 at the top, like the camera image, once read
    back with a vertical flip.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    s = K[0, 1]
    P = np.zeros((4, 4))
    P[0, 0] = 2 * fx / width
    P[0, 1] = -2 * s / width
    P[0, 2] = 1 - 2 * cx / width
    P[1, 1] = 2 * fy / height
    P[1, 2] = 2 * cy / height - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1
    # OpenCV camera -> OpenGL camera: flip y and z.
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    return P @ flip


@dataclass(frozen=True)
class Layer:
    """A rendered patch of an image: RGBA uint8 ``rgba`` (h, w, 4) whose top-left pixel is
    pixel ``(x, y)`` (column, row) of the full image; everything outside it is transparent."""

    x: int
    y: int
    rgba: np.ndarray

    def paste(self, width: int, height: int) -> np.ndarray:
        """The full (height, width, 4) RGBA image, transparent outside the patch."""
        full = np.zeros((height, width, 4), np.uint8)
        h, w = self.rgba.shape[:2]
        full[self.y : self.y + h, self.x : self.x + w] = self.rgba
        return full


Box = tuple[int, int, int, int]  # x0, y0, x1, y1: pixel columns x0..x1-1, rows y0..y1-1

_GRID = 8  # step, pixels, of the coarse grid that bounds where a distortion map lands
_MARGIN = 2  # pixels added around a silhouette's bounds (rasterisation, bilinear sampling)


@dataclass(frozen=True)
class _LensMap:
    """The distortion remap of one camera at one scale: for each output (distorted) pixel,
    the ideal pinhole pixel it samples (``mx``, ``my``); and for each cell of ``_GRID`` x
    ``_GRID`` output pixels the range of those samples (``lo_x``, ``hi_x``, ``lo_y``,
    ``hi_y``; a cell with an undefined sample spans everything), so that the output pixels
    sampling a box of the pinhole image are found from the cells alone."""

    mx: np.ndarray
    my: np.ndarray
    lo_x: np.ndarray
    hi_x: np.ndarray
    lo_y: np.ndarray
    hi_y: np.ndarray


_MAP_ROWS = 32  # image rows undistorted per call: arrays that stay in the CPU's cache


def _lens_map(cam: Camera, scale: float, width: int, height: int) -> _LensMap:
    ys, xs = np.mgrid[0:height, 0:width].astype(float)
    px = np.stack([xs, ys], -1) / scale  # distorted pixels of the full-size camera
    # a band of rows at a time: 4x faster than the whole image in one call (memory-bound)
    ideal = np.concatenate(
        [
            undistort_pixels(cam, px[r : r + _MAP_ROWS].reshape(-1, 2)).reshape(-1, width, 2)
            for r in range(0, height, _MAP_ROWS)
        ]
    )
    ideal *= scale
    mx, my = ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32)
    g = _GRID
    hy, hx = -(-height // g), -(-width // g)
    bounds = []
    for m in (mx, my):
        cells = np.pad(m, ((0, hy * g - height), (0, hx * g - width)), mode="edge")
        cells = cells.reshape(hy, g, hx, g).transpose(0, 2, 1, 3).reshape(hy, hx, g * g)
        bad = ~np.isfinite(cells).all(-1)
        bounds += [np.where(bad, -np.inf, cells.min(-1)), np.where(bad, np.inf, cells.max(-1))]
    return _LensMap(mx, my, *bounds)


class MeshRenderer:
    """Renders meshes as seen by :class:`Camera` views, one EGL context per renderer.

    Two ways in: :meth:`render` draws a list of meshes into one full image; :meth:`load`
    uploads one frame's meshes once (one vertex buffer write) and :meth:`layer` then draws
    them for each view in one draw call, only over the part of the image they can cover,
    and returns that part (:class:`Layer`). Both give the same pixels.
    """

    def __init__(self) -> None:
        try:
            import moderngl  # optional extra (closecap[render])
        except ImportError as err:
            raise MissingExtraError("moderngl", "render") from err
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as err:  # noqa: BLE001 - any EGL failure is reported the same way
            raise CloseCapError(
                f"could not open a headless OpenGL (EGL) context: {err}",
                fix="install Mesa's EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)",
            ) from err
        self._gl = moderngl
        self.prog = self.ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG)
        self._fbo = None
        self._size = (0, 0)
        self._maps: dict[tuple, _LensMap] = {}
        self._layout: tuple | None = None  # what the index and colour buffers were built for
        self._faces_kept: list[np.ndarray] = []  # keeps the ids in _layout valid
        self._vbo = self._cbo = self._ibo = self._vao = None
        self._verts = np.zeros((0, 3))
        self._indices = 0
        self._cull = False
        self._closed: dict[int, tuple[np.ndarray, bool]] = {}  # faces id -> (faces, closed)

    def _framebuffer(self, width: int, height: int):
        if self._size != (width, height):
            if self._fbo is not None:
                self._fbo.release()
            self._fbo = self.ctx.framebuffer(
                color_attachments=[self.ctx.renderbuffer((width, height), 4)],
                depth_attachment=self.ctx.depth_renderbuffer((width, height)),
            )
            self._size = (width, height)
        return self._fbo

    def load(self, meshes: Sequence[MeshItem]) -> None:
        """Upload the meshes of one moment for the next :meth:`layer` calls: their vertices
        in one buffer write; faces and colours only when they change."""
        layout = tuple((id(m.faces), len(m.vertices), tuple(m.color)) for m in meshes)
        verts = (
            np.concatenate([np.asarray(m.vertices, np.float64) for m in meshes])
            if meshes
            else np.zeros((0, 3))
        )
        self._verts = verts
        if not meshes:
            self._indices = 0
            return
        if layout != self._layout:
            self._release_buffers()
            offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
            sides = [self._outside(m) for m in meshes]
            # Closed surfaces only show their outsides: the insides are not drawn (half the
            # triangles). Faces are turned so that all show the same side; a mesh not closed
            # or not consistently oriented is drawn two-sided (and the others with it).
            self._cull = all(sides)
            faces = np.concatenate(
                [
                    np.asarray(m.faces, np.int64)[:, [0, 2, 1] if side < 0 else [0, 1, 2]] + o
                    for m, o, side in zip(meshes, offsets, sides, strict=True)
                ]
            )
            colors = np.concatenate(
                [np.tile(np.asarray(m.color, np.float32), (len(m.vertices), 1)) for m in meshes]
            )
            self._vbo = self.ctx.buffer(reserve=verts.shape[0] * 12)
            self._cbo = self.ctx.buffer(np.ascontiguousarray(colors, "f4").tobytes())
            self._ibo = self.ctx.buffer(np.ascontiguousarray(faces, "i4").tobytes())
            self._vao = self.ctx.vertex_array(
                self.prog,
                [(self._vbo, "3f", "in_pos"), (self._cbo, "3f", "in_color")],
                self._ibo,
            )
            self._indices = faces.size
            self._layout = layout
            self._faces_kept = [m.faces for m in meshes]
        assert self._vbo is not None  # built above for this layout
        self._vbo.write(np.ascontiguousarray(verts, dtype="f4"))

    def _outside(self, mesh: MeshItem) -> int:
        """1 when the faces of a closed, consistently oriented mesh wind counter-clockwise
        seen from outside (positive volume), -1 when clockwise, 0 when it is not closed or
        not consistently oriented (both sides may be seen)."""
        key = id(mesh.faces)
        if key not in self._closed:
            self._closed[key] = (mesh.faces, closed_and_oriented(mesh.faces))
        if not self._closed[key][1]:
            return 0
        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.faces, np.int64)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        volume = float(np.einsum("ij,ij->", a, np.cross(b, c)))
        return 1 if volume > 0 else -1 if volume < 0 else 0

    def _release_buffers(self) -> None:
        for b in (self._vao, self._vbo, self._cbo, self._ibo):
            if b is not None:
                b.release()
        self._vbo = self._cbo = self._ibo = self._vao = None
        self._layout = None

    def _draw(self, cam: Camera, scale: float, box: Box | None) -> np.ndarray:
        """Draw the loaded meshes for ``cam`` at ``scale``; the RGBA pixels of ``box`` of the
        undistorted (pinhole) image (None: all of it), row 0 at the top."""
        width, height = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
        K = np.array(cam.K, float)
        K[:2] *= scale
        fbo = self._framebuffer(width, height)
        fbo.use()
        x0, y0, x1, y1 = box if box is not None else (0, 0, width, height)
        # The flipped projection below puts image row r at window row r, so boxes need no flip.
        view = (x0, y0, x1 - x0, y1 - y0)
        fbo.scissor = view
        fbo.clear(0.0, 0.0, 0.0, 0.0, viewport=view)
        self.ctx.enable(self._gl.DEPTH_TEST)
        if self._cull:
            # The flipped projection mirrors the image: outsides (counter-clockwise seen from
            # outside) come out clockwise in window coordinates, OpenGL's back faces.
            self.ctx.enable(self._gl.CULL_FACE)
            self.ctx.cull_face = "front"
        else:
            self.ctx.disable(self._gl.CULL_FACE)
        if self._indices:
            mv = np.eye(4)
            mv[:3, :3] = cam.R
            mv[:3, 3] = cam.t
            mvp = opengl_projection(K, width, height) @ mv
            # OpenGL's window y grows upwards; flip rows so the result reads like an image.
            mvp = np.diag([1.0, -1.0, 1.0, 1.0]) @ mvp
            self.prog["mvp"].write(mvp.T.astype("f4").tobytes())
            self.prog["mv"].write(mv.T.astype("f4").tobytes())
            assert self._vao is not None  # built by load() with the indices
            self._vao.render(self._gl.TRIANGLES, vertices=self._indices)
        data = fbo.read(viewport=view, components=4)
        fbo.scissor = None
        return np.frombuffer(data, dtype=np.uint8).reshape(view[3], view[2], 4)

    def render(
        self, cam: Camera, meshes: list[MeshItem], scale: float = 1.0, distort: bool = True
    ) -> np.ndarray:
        """(H, W, 4) uint8 RGBA image of the meshes (alpha 255 where a mesh is seen).

        scale: render at ``scale`` times the camera's resolution (e.g. 0.5 for thumbnails).
        The whole image is drawn and, for a camera with lens distortion, remapped.
        """
        self.load(meshes)
        rgba = self._draw(cam, scale, None).copy()
        if distort and _has_distortion(cam):
            h, w = rgba.shape[:2]
            lens = self._lens(cam, scale, w, h)
            rgba = cv2.remap(
                rgba, lens.mx, lens.my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
        return rgba

    def layer(self, cam: Camera, scale: float = 1.0, distort: bool = True) -> Layer | None:
        """The meshes of the last :meth:`load` seen by ``cam`` at ``scale`` times its
        resolution, as the patch of the image they cover (None when none is in view).

        Pixel for pixel the same as :meth:`render` there: only the pixels that the meshes'
        bounds allow (the pinhole bounds of their vertices, and, through lens distortion,
        the output pixels whose remap samples them) are drawn, read back and remapped.
        """
        width, height = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
        if not self._indices:
            return None
        K = np.array(cam.K, float)
        K[:2] *= scale
        ideal = _pinhole_box(K, cam, self._verts, width, height)
        if ideal is None:
            return None
        if not (distort and _has_distortion(cam)):
            x0, y0, _, _ = ideal
            return Layer(x0, y0, self._draw(cam, scale, ideal))
        lens = self._lens(cam, scale, width, height)
        out = _output_box(lens, ideal, width, height)
        if out is None:
            return None
        patch = self._draw(cam, scale, ideal)
        x0, y0, x1, y1 = out
        rgba = cv2.remap(
            patch,
            lens.mx[y0:y1, x0:x1] - np.float32(ideal[0]),
            lens.my[y0:y1, x0:x1] - np.float32(ideal[1]),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
        )
        return Layer(x0, y0, rgba)

    def _lens(self, cam: Camera, scale: float, width: int, height: int) -> _LensMap:
        key = (cam.name, scale, width, height, cam.K.tobytes(), np.asarray(cam.dist).tobytes())
        if key not in self._maps:
            self._maps[key] = _lens_map(cam, scale, width, height)
        return self._maps[key]


def closed_and_oriented(faces: np.ndarray) -> bool:
    """True when triangles ``faces`` (F, 3) form closed surfaces, consistently oriented:
    every edge is used once in each direction."""
    f = np.asarray(faces, np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not len(f):
        return False
    n = int(f.max()) + 1
    e = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    fwd = np.sort(e[:, 0] * n + e[:, 1])
    rev = np.sort(e[:, 1] * n + e[:, 0])
    return bool(np.all(fwd[1:] != fwd[:-1]) and np.array_equal(fwd, rev))


def _has_distortion(cam: Camera) -> bool:
    return bool(np.any(np.asarray(cam.dist) != 0))


def _pinhole_box(
    K: np.ndarray, cam: Camera, verts: np.ndarray, width: int, height: int
) -> Box | None:
    """The pixels of the pinhole image (``K``, ``width`` x ``height``) that triangles between
    ``verts`` (world metres) can cover; the whole image when a vertex is near or behind the
    camera plane (clipped triangles); None when none can be in view."""
    xc = verts @ np.asarray(cam.R, float).T + np.asarray(cam.t, float)
    z = xc[:, 2]
    if not len(z) or z.min() <= 2 * _NEAR:
        return (0, 0, width, height)
    u = (K[0, 0] * xc[:, 0] + K[0, 1] * xc[:, 1]) / z + K[0, 2]
    v = K[1, 1] * xc[:, 1] / z + K[1, 2]
    return _clip(
        int(np.floor(u.min())) - _MARGIN,
        int(np.floor(v.min())) - _MARGIN,
        int(np.ceil(u.max())) + _MARGIN + 1,
        int(np.ceil(v.max())) + _MARGIN + 1,
        width,
        height,
    )


def _output_box(lens: _LensMap, ideal: Box, width: int, height: int) -> Box | None:
    """The output pixels whose remap (bilinear: the two pixels either side of a sample)
    can read a pixel of the pinhole box ``ideal``."""
    x0, y0, x1, y1 = ideal
    hit = (
        (lens.hi_x >= x0 - _MARGIN)
        & (lens.lo_x <= x1 + _MARGIN)
        & (lens.hi_y >= y0 - _MARGIN)
        & (lens.lo_y <= y1 + _MARGIN)
    )
    rows, cols = np.flatnonzero(hit.any(1)), np.flatnonzero(hit.any(0))
    if not len(rows):
        return None
    g = _GRID
    return _clip(
        int(cols[0]) * g,
        int(rows[0]) * g,
        (int(cols[-1]) + 1) * g,
        (int(rows[-1]) + 1) * g,
        width,
        height,
    )


def _clip(x0: int, y0: int, x1: int, y1: int, width: int, height: int) -> Box | None:
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    return (x0, y0, x1, y1) if x0 < x1 and y0 < y1 else None


def _blend(image_bgr: np.ndarray, rgba: np.ndarray, opacity: float) -> np.ndarray:
    """``image * (1 - w) + layer * w`` per pixel, ``w = opacity * alpha / 255``, rounded to
    the nearest level (OpenCV's ``blendLinear``: float32 weights, uint8 in and out)."""
    w = cv2.multiply(rgba[..., 3], opacity / 255.0, dtype=cv2.CV_32F)
    keep = cv2.subtract(1.0, w)
    fg = cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGR)
    return cv2.blendLinear(image_bgr, fg, keep, w)


def composite(image_bgr: np.ndarray, rgba: np.ndarray, opacity: float = 0.7) -> np.ndarray:
    """Blend a rendered RGBA layer over a BGR image of the same size (a new image)."""
    if rgba.shape[:2] != image_bgr.shape[:2]:
        rgba = cv2.resize(rgba, (image_bgr.shape[1], image_bgr.shape[0]))
    return _blend(np.ascontiguousarray(image_bgr), np.ascontiguousarray(rgba), opacity)


def composite_layer(image_bgr: np.ndarray, layer: Layer, opacity: float = 0.7) -> None:
    """Blend ``layer`` over the BGR image in place: the same pixels as :func:`composite`
    of the full layer (outside the patch the image is unchanged), computed on the patch."""
    h, w = layer.rgba.shape[:2]
    roi = image_bgr[layer.y : layer.y + h, layer.x : layer.x + w]
    roi[...] = _blend(roi, np.ascontiguousarray(layer.rgba), opacity)


def look_at_camera(
    name: str,
    eye: np.ndarray,
    target: np.ndarray,
    up: np.ndarray,
    width: int,
    height: int,
    fov_deg: float = 40.0,
) -> Camera:
    """A virtual OpenCV camera at ``eye`` looking at ``target`` with ``up`` pointing up."""
    R, t = look_at(eye, target, up)
    f = focal_from_fov(width, fov_deg)
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return Camera(name=name, K=K, dist=np.zeros(5), R=R, t=t, width=width, height=height)
