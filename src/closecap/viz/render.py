"""Mesh rendering with correct occlusion, through a real OpenGL rasteriser.

Uses moderngl on a headless EGL context (Mesa's llvmpipe on CPU-only machines,
the GPU driver where there is one); install with ``pip install 'closecap[render]'``.
Rendering is pinhole; lens distortion is applied afterwards by remapping the
rendered image through the camera's distortion model (:func:`closecap.cameras.project`
convention), so overlays line up with distorted camera images.

Camera convention: OpenCV (x right, y down, z forward), ``x_cam = R X + t``.
"""

from __future__ import annotations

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
out vec3 v_cam;
void main() {
    vec4 pc = mv * vec4(in_pos, 1.0);
    v_cam = pc.xyz;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""
_FRAG = """
#version 330
uniform vec3 color;
in vec3 v_cam;
out vec4 f_color;
void main() {
    vec3 n = normalize(cross(dFdx(v_cam), dFdy(v_cam)));
    vec3 l1 = normalize(vec3(0.3, -0.6, -1.0));
    vec3 l2 = normalize(vec3(-0.5, 0.2, -0.6));
    float d = 0.25 + 0.6 * abs(dot(n, l1)) + 0.25 * abs(dot(n, l2));
    f_color = vec4(color * d, 1.0);
}
"""


@dataclass(frozen=True)
class MeshItem:
    """A mesh to draw: vertices (V, 3) world metres, faces (F, 3), RGB colour in [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[float, float, float]


def opengl_projection(
    K: np.ndarray, width: int, height: int, near: float = 0.05, far: float = 100.0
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


class MeshRenderer:
    """Renders lists of meshes as seen by a :class:`Camera`, one EGL context per renderer."""

    def __init__(self) -> None:
        try:
            import moderngl
        except ImportError as err:
            raise MissingExtraError("moderngl", "render") from err
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as err:  # noqa: BLE001 - any EGL failure is reported the same way
            raise CloseCapError(
                f"could not open a headless OpenGL (EGL) context: {err}",
                fix="install Mesa's EGL (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)",
            ) from err
        self.prog = self.ctx.program(vertex_shader=_VERT, fragment_shader=_FRAG)
        self._fbo = None
        self._size = (0, 0)
        self._maps: dict[str, tuple[np.ndarray, np.ndarray]] = {}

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

    def render(
        self, cam: Camera, meshes: list[MeshItem], scale: float = 1.0, distort: bool = True
    ) -> np.ndarray:
        """(H, W, 4) uint8 RGBA image of the meshes (alpha 255 where a mesh is seen).

        scale: render at ``scale`` times the camera's resolution (e.g. 0.5 for thumbnails).
        """
        import moderngl

        width, height = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
        K = np.array(cam.K, float)
        K[:2] *= scale
        fbo = self._framebuffer(width, height)
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        mv = np.eye(4)
        mv[:3, :3] = cam.R
        mv[:3, 3] = cam.t
        mvp = opengl_projection(K, width, height) @ mv
        # OpenGL's window y grows upwards; flip rows so the result reads like an image.
        mvp = np.diag([1.0, -1.0, 1.0, 1.0]) @ mvp
        self.prog["mvp"].write(mvp.T.astype("f4").tobytes())
        self.prog["mv"].write(mv.T.astype("f4").tobytes())
        for m in meshes:
            vbo = self.ctx.buffer(np.ascontiguousarray(m.vertices, dtype="f4").tobytes())
            ibo = self.ctx.buffer(np.ascontiguousarray(m.faces, dtype="i4").tobytes())
            vao = self.ctx.vertex_array(self.prog, [(vbo, "3f", "in_pos")], ibo)
            self.prog["color"].value = tuple(float(c) for c in m.color)
            vao.render(moderngl.TRIANGLES)
            vao.release()
            vbo.release()
            ibo.release()
        rgba = np.frombuffer(fbo.read(components=4), dtype=np.uint8).reshape(height, width, 4)
        rgba = rgba[:, :, [0, 1, 2, 3]].copy()
        if distort and np.any(np.asarray(cam.dist) != 0):
            rgba = self._distort(cam, rgba, scale)
        return rgba

    def _distort(self, cam: Camera, rgba: np.ndarray, scale: float) -> np.ndarray:
        key = f"{cam.name}:{scale}:{rgba.shape}"
        if key not in self._maps:
            h, w = rgba.shape[:2]
            ys, xs = np.mgrid[0:h, 0:w].astype(float)
            px = np.stack([xs, ys], -1) / scale  # distorted pixels of the full-size camera
            ideal = undistort_pixels(cam, px.reshape(-1, 2)).reshape(h, w, 2) * scale
            self._maps[key] = (ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32))
        mx, my = self._maps[key]
        return cv2.remap(rgba, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def composite(image_bgr: np.ndarray, rgba: np.ndarray, opacity: float = 0.7) -> np.ndarray:
    """Blend a rendered RGBA layer over a BGR image of the same size."""
    if rgba.shape[:2] != image_bgr.shape[:2]:
        rgba = cv2.resize(rgba, (image_bgr.shape[1], image_bgr.shape[0]))
    a = (rgba[..., 3:4].astype(np.float32) / 255.0) * opacity
    layer = rgba[..., 2::-1].astype(np.float32)  # RGB -> BGR
    out = image_bgr.astype(np.float32) * (1 - a) + layer * a
    return out.astype(np.uint8)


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
