"""Cameras: the :class:`Camera` type, projection, undistortion, rays, epipolar
geometry and triangulation.

Modules: :mod:`~closecap.cameras.camera` (the type, one-camera geometry),
:mod:`~closecap.cameras.rig` (:class:`Rig`: V cameras with their stacked constants; batched
projection, undistortion, epipolar distance, triangulation), :mod:`~closecap.cameras.lens`
(distortion models), :mod:`~closecap.cameras.epipolar`,
:mod:`~closecap.cameras.triangulation` (the kernels behind :meth:`Rig.triangulate`),
:mod:`~closecap.cameras.pose` (virtual cameras: :func:`look_at`, :func:`focal_from_fov`).

Coordinate spaces (OpenCV convention, used everywhere in closecap):

- **world**: metres, the calibration's frame.
- **camera**: ``x_cam = R @ X_world + t``; +z looks forward, +x right, +y down.
- **normalized**: ``(x_cam / z, y_cam / z)`` before lens distortion.
- **pixels**: distorted image pixels, ``(u, v)`` with the origin at the centre of
  the top-left pixel: ``u = fx * x_d + s * y_d + cx``, ``v = fy * y_d + cy``
  where ``(x_d, y_d)`` are the distorted normalized coordinates.

Distortion models (coefficient order as in OpenCV):

- ``"pinhole"``: ``k1 k2 p1 p2 [k3 [k4 k5 k6]]`` (0, 4, 5 or 8 coefficients), the
  rational radial model ``(1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6)``
  plus tangential terms, as ``cv2.projectPoints``.
- ``"fisheye"``: ``k1 k2 k3 k4``, the equidistant model of ``cv2.fisheye``:
  ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``.

Array functions take any leading batch shape ``(..., 2)`` / ``(..., 3)``.
"""

from closecap.cameras.camera import (
    Camera,
    pixel_rays,
    project,
    undistort_pixels,
    world_to_camera,
)
from closecap.cameras.epipolar import fundamental_matrix
from closecap.cameras.pose import focal_from_fov, look_at
from closecap.cameras.rig import Rig

__all__ = [
    "Camera",
    "Rig",
    "project",
    "world_to_camera",
    "undistort_pixels",
    "pixel_rays",
    "fundamental_matrix",
    "look_at",
    "focal_from_fov",
]
