"""Calibrated pinhole cameras with OpenCV lens distortion.

Convention (DESIGN section 2): ``x_cam = R @ X + t`` maps world points to the camera
frame; the pinhole ``K`` maps normalised coordinates to pixels; distortion is OpenCV's
``(k1, k2, p1, p2[, k3])`` model. Pixel coordinates follow OpenCV (and so every
calibration file): the centre of pixel ``(row, col)`` is at ``(u, v) = (col, row)``, i.e.
pixel ``col`` covers ``[col - 0.5, col + 0.5)``. Rasterisers sample each pixel at its
centre (the "+0.5" of an area-based pixel grid whose corners are integers).
The Plücker ray of a pixel (3.1.1) is the line through the camera centre and the
undistorted back-projection of the pixel, in world coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from . import geometry

__all__ = ["Camera", "CameraError", "stack_cameras", "device_cameras"]


class CameraError(ValueError):
    """A camera's parameters are malformed (shape, finiteness, rotation, size)."""


def _as(name: str, cam: str, value, shape: tuple) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise CameraError(f"camera {cam!r}: {name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CameraError(f"camera {cam!r}: {name} contains a non-finite value: {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class Camera:
    """One calibrated camera.

    Fields:
        name: camera name as in the calibration file.
        K: (3, 3) float64 intrinsic matrix, pixels.
        dist: (5,) float64 OpenCV distortion (k1, k2, p1, p2, k3); 4-value inputs get k3 = 0.
        R: (3, 3) float64 world-to-camera rotation.
        t: (3,) float64 world-to-camera translation, metres.
        size: (width, height) in pixels.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]
    fisheye: bool = field(default=False)

    def __post_init__(self):
        name = str(self.name)
        K = _as("K", name, self.K, (3, 3))
        dist = np.asarray(self.dist, dtype=np.float64).ravel()
        if dist.size not in (0, 4, 5):
            raise CameraError(f"camera {name!r}: distortion needs 4 or 5 values, got {dist.size}")
        if not np.all(np.isfinite(dist)):
            raise CameraError(f"camera {name!r}: distortion contains a non-finite value")
        dist = np.concatenate([dist, np.zeros(5 - dist.size)])
        R = _as("R", name, self.R, (3, 3))
        if not geometry.is_rotation(R, tol=1e-5):
            raise CameraError(
                f"camera {name!r}: R is not a rotation (R^T R = I and det R = +1 required)"
            )
        t = _as("t", name, self.t, (3,))
        size = tuple(int(round(float(s))) for s in self.size)
        if len(size) != 2 or min(size) <= 0:
            raise CameraError(f"camera {name!r}: size must be (width, height) > 0, got {self.size}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CameraError(f"camera {name!r}: focal lengths in K must be positive")
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "size", size)

    # --- constructors -------------------------------------------------------------
    @classmethod
    def from_rvec(cls, name, K, dist, rvec, tvec, size, fisheye=False) -> "Camera":
        """Camera from an OpenCV/Rodrigues rotation vector (world to camera)."""
        return cls(name, K, dist, geometry.exp_so3(np.asarray(rvec, float)), tvec, size, fisheye)

    @classmethod
    def look_at(cls, name, eye, target, *, focal: float, size, up=(0.0, 0.0, 1.0), dist=None):
        """A camera at ``eye`` looking at ``target`` (world Z up), principal point centred."""
        eye, target, up = (np.asarray(a, float) for a in (eye, target, up))
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.cross(z, up)
        if np.linalg.norm(x) < 1e-9:
            raise CameraError(f"camera {name!r}: viewing direction is parallel to 'up'")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world; image y points down
        w, h = size
        K = np.array([[focal, 0.0, (w - 1) / 2.0], [0.0, focal, (h - 1) / 2.0], [0, 0, 1.0]])
        return cls(name, K, np.zeros(5) if dist is None else dist, R, -R @ eye, (w, h))

    # --- properties -----------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.size[0]

    @property
    def height(self) -> int:
        return self.size[1]

    @property
    def rvec(self) -> np.ndarray:
        return geometry.log_so3(self.R)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def extrinsic(self) -> np.ndarray:
        """4x4 world-to-camera motion."""
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = self.R, self.t
        return M

    # --- projection -----------------------------------------------------------------
    def to_camera(self, X) -> np.ndarray:
        """World points (..., 3) into camera coordinates (..., 3)."""
        return np.asarray(X, float) @ self.R.T + self.t

    def distort(self, xn) -> np.ndarray:
        """Apply the OpenCV distortion model to normalised coordinates (..., 2)."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xn[..., 0], xn[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, X, *, return_depth: bool = False):
        """Pixel coordinates (..., 2) of world points (..., 3), distortion applied.
        With ``return_depth`` also the camera-frame depth z (..., )."""
        Xc = self.to_camera(X)
        z = Xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = Xc[..., :2] / z[..., None]
        xd = self.distort(xn)
        uv = xd @ self.K[:2, :2].T + self.K[:2, 2]
        return (uv, z) if return_depth else uv

    def undistort_pixels(self, uv) -> np.ndarray:
        """Normalised, undistorted coordinates (..., 2) of pixels (..., 2) (OpenCV's
        iterative inverse of the distortion model)."""
        uv = np.asarray(uv, np.float64)
        shape = uv.shape
        pts = cv2.undistortPoints(
            uv.reshape(-1, 1, 2), self.K, self.dist, None, None,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12),
        ).reshape(-1, 2)
        if not self.fisheye and np.any(np.asarray(self.dist) != 0):
            pts = self._newton_undistort(uv.reshape(-1, 2), pts)
        return pts.reshape(shape)

    def _newton_undistort(self, uv, x0, steps: int = 3) -> np.ndarray:
        """Newton steps on ``distort(x) = xd`` from OpenCV's fixed-point inverse ``x0``
        (N, 2): that iteration converges slowly where a strong barrel distortion nears its
        fold (1e-4 off after 50 iterations near an image corner); the device's
        ``kernels.common.undistort`` takes the same steps."""
        k1, k2, p1, p2, k3 = self.dist
        K = self.K
        yd = (uv[:, 1] - K[1, 2]) / K[1, 1]
        target = np.stack([(uv[:, 0] - K[0, 2] - K[0, 1] * yd) / K[0, 0], yd], axis=-1)
        xn = np.asarray(x0, np.float64)
        for _ in range(steps):
            x, y = xn[:, 0], xn[:, 1]
            r2 = x * x + y * y
            c = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dc = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)
            ex, ey = (self.distort(xn) - target).T
            a = c + dc * x * x + 2.0 * p1 * y + 6.0 * p2 * x
            b = dc * x * y + 2.0 * p1 * x + 2.0 * p2 * y
            e = c + dc * y * y + 6.0 * p1 * y + 2.0 * p2 * x
            det = a * e - b * b
            ok = np.abs(det) > 1e-12
            safe = np.where(ok, det, 1.0)
            step = np.stack([(e * ex - b * ey) / safe, (a * ey - b * ex) / safe], axis=-1)
            xn = np.where(ok[:, None], xn - step, xn)
        return xn

    def pixel_rays(self, uv) -> tuple[np.ndarray, np.ndarray]:
        """Plücker lines ``(n, m)`` in world coordinates of pixels (..., 2) (3.1.1):
        through the camera centre along the undistorted back-projected direction."""
        xn = self.undistort_pixels(uv)
        d_cam = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
        d_world = d_cam @ self.R  # R^T d for row vectors
        return geometry.plucker_from_ray(np.broadcast_to(self.center, d_world.shape), d_world)

    def with_size(self, size) -> "Camera":
        """The same camera with another image size (principal point unchanged)."""
        return Camera(self.name, self.K, self.dist, self.R, self.t, size, self.fisheye)

    def scaled(self, factor: float) -> "Camera":
        """The camera for images resized by ``factor`` (pixel centres at integers)."""
        K = self.K.copy()
        K[:2, :2] *= factor
        K[:2, 2] = (K[:2, 2] + 0.5) * factor - 0.5
        w, h = self.size
        return Camera(self.name, K, self.dist, self.R, self.t,
                      (int(round(w * factor)), int(round(h * factor))), self.fisheye)


def stack_cameras(cameras) -> dict[str, np.ndarray]:
    """Camera parameters as float32 arrays batched over cameras, the layout kernels take:
    ``K`` (C, 3, 3), ``dist`` (C, 5), ``R`` (C, 3, 3), ``t`` (C, 3), ``center`` (C, 3),
    ``size`` (C, 2) int32 (width, height)."""
    cams = list(cameras)
    if not cams:
        raise CameraError("no cameras given")
    return {
        "K": np.stack([c.K for c in cams]).astype(np.float32),
        "dist": np.stack([c.dist for c in cams]).astype(np.float32),
        "R": np.stack([c.R for c in cams]).astype(np.float32),
        "t": np.stack([c.t for c in cams]).astype(np.float32),
        "center": np.stack([c.center for c in cams]).astype(np.float32),
        "size": np.array([c.size for c in cams], dtype=np.int32),
    }


def device_cameras(cameras, device) -> dict:
    """The cameras as Warp arrays on ``device``, the argument layout of the kernels
    (``kernels.common.project`` and ``pixel_ray_n``): ``K`` (C,) mat33, ``dist`` (C, 5)
    float32, ``R`` (C,) mat33, ``t`` (C,) vec3, ``center`` (C,) vec3 (world, metres) and
    ``focal`` (C,) float32 (mean of fx and fy, pixels)."""
    import warp as wp

    s = stack_cameras(cameras)
    dev = wp.get_device(device)
    focal = 0.5 * (s["K"][:, 0, 0] + s["K"][:, 1, 1])
    return {
        "K": wp.array(s["K"], dtype=wp.mat33, device=dev),
        "dist": wp.array(s["dist"], dtype=wp.float32, device=dev),
        "R": wp.array(s["R"], dtype=wp.mat33, device=dev),
        "t": wp.array(s["t"], dtype=wp.vec3, device=dev),
        "center": wp.array(s["center"], dtype=wp.vec3, device=dev),
        "focal": wp.array(focal.astype(np.float32), dtype=wp.float32, device=dev),
    }
