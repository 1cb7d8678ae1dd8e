"""Cameras (mocap.camera): projection against cv2.projectPoints, pixel rays through their
points, conventions, validation, and the @wp.func camera twins against NumPy."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import warp as wp

from mocap import geometry as g
from mocap.camera import Camera, CameraError, stack_cameras
from mocap.kernels import common

# two float64 implementations of the same polynomial: round-off of pixel-sized values
PIXEL_TOL_F64 = 1e-9
# float32 kernels: ~1e-7 relative of ~1000 px coordinates
PIXEL_TOL_F32 = 2e-3
# a projected point must lie on its own back-projected ray (issue 2)
ON_RAY_TOL_M = 1e-6


def _camera(rng, ndist=5, name="cam"):
    size = (656, 490)
    K = np.array([[rng.uniform(500, 900), 0.0, rng.uniform(300, 350)],
                  [0.0, rng.uniform(500, 900), rng.uniform(220, 270)],
                  [0.0, 0.0, 1.0]])
    # lab-camera distortions, small enough that the model stays invertible over the image
    dist = rng.uniform(-1, 1, 5) * np.array([0.2, 0.1, 2e-3, 2e-3, 0.02])
    eye = rng.normal(size=3) * np.array([1.0, 1.0, 0.3])
    eye = 4.0 * eye / np.linalg.norm(eye) + np.array([0, 0, 1.0])
    cam = Camera.look_at(name, eye, rng.normal(scale=0.2, size=3) + [0, 0, 1.0], focal=700.0, size=size)
    return Camera(name, K, dist[:ndist], cam.R, cam.t, size)


def _points_in_view(rng, cam: Camera, n: int):
    """World points at 2-6 m depth that project inside the image."""
    uv = rng.uniform([0, 0], cam.size, size=(n, 2))
    z = rng.uniform(2.0, 6.0, size=n)
    n_, m = cam.pixel_rays(uv)
    return cam.center + n_ * (z / (n_ @ cam.R[2]))[:, None]


@pytest.mark.parametrize("ndist", [4, 5])
def test_projection_matches_opencv(rng, ndist):
    cam = _camera(rng, ndist)
    X = _points_in_view(rng, cam, 200)
    ref, _ = cv2.projectPoints(X, cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist[:ndist])
    np.testing.assert_allclose(cam.project(X), ref.reshape(-1, 2), atol=PIXEL_TOL_F64)
    uv, z = cam.project(X, return_depth=True)
    np.testing.assert_allclose(z, cam.to_camera(X)[:, 2])


def test_projected_point_lies_on_its_ray(rng):
    cam = _camera(rng)
    X = rng.normal(size=(300, 3)) * 0.5 + np.array([0, 0, 1.0])
    X = X[cam.to_camera(X)[:, 2] > 0.5]
    n, m = cam.pixel_rays(cam.project(X))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    assert g.point_line_distance(X, n, m).max() < ON_RAY_TOL_M
    # the camera centre is on every ray
    assert g.point_line_distance(np.broadcast_to(cam.center, X.shape), n, m).max() < 1e-9


def test_centre_extrinsic_and_look_at(rng):
    cam = Camera.look_at("a", [3.0, -2.0, 1.5], [0.0, 0.0, 1.0], focal=600.0, size=(640, 480))
    np.testing.assert_allclose(cam.R @ cam.center + cam.t, 0.0, atol=1e-12)
    np.testing.assert_allclose(cam.center, [3.0, -2.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(cam.project([0.0, 0.0, 1.0]), [319.5, 239.5], atol=1e-9)
    # world up (Z) points up in the image (towards smaller v)
    assert cam.project([0.0, 0.0, 1.5])[1] < 239.5
    M = cam.extrinsic
    X = rng.normal(size=(5, 3))
    np.testing.assert_allclose(g.transform_points(M, X), cam.to_camera(X), atol=1e-12)
    np.testing.assert_allclose(Camera.from_rvec("b", cam.K, cam.dist, cam.rvec, cam.t, cam.size).R, cam.R, atol=1e-12)


def test_scaled_keeps_pixel_centres(rng):
    cam = _camera(rng)
    X = _points_in_view(rng, cam, 20)
    half = cam.scaled(0.5)
    assert half.size == (328, 245)
    # pixel centres at integers: a pixel's area [u - 0.5, u + 0.5) maps to [(u - 0.5) f, ...)
    np.testing.assert_allclose(half.project(X), (cam.project(X) + 0.5) * 0.5 - 0.5, atol=1e-9)


def test_undistort_inverts_distort(rng):
    cam = _camera(rng)
    xn = rng.uniform(-0.4, 0.4, size=(100, 2))
    uv = cam.distort(xn) @ cam.K[:2, :2].T + cam.K[:2, 2]
    np.testing.assert_allclose(cam.undistort_pixels(uv), xn, atol=1e-9)


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("K", np.eye(2), "shape"),
        ("dist", np.zeros(3), "4 or 5"),
        ("R", np.diag([1.0, 1.0, -1.0]), "not a rotation"),
        ("t", [0.0, np.inf, 0.0], "non-finite"),
        ("size", (0, 480), "size"),
    ],
)
def test_camera_rejects_bad_parameters(field, value, match):
    args = dict(name="c", K=np.diag([500.0, 500.0, 1.0]), dist=np.zeros(5), R=np.eye(3), t=np.zeros(3), size=(640, 480))
    args[field] = value
    with pytest.raises(CameraError, match=match):
        Camera(**args)


def test_stack_cameras_layout(rng):
    cams = [_camera(rng, name=f"c{i}") for i in range(3)]
    s = stack_cameras(cams)
    shapes = {"K": (3, 3, 3), "dist": (3, 5), "R": (3, 3, 3), "t": (3, 3), "center": (3, 3), "size": (3, 2)}
    for key, shape in shapes.items():
        assert s[key].shape == shape
        assert s[key].dtype == (np.int32 if key == "size" else np.float32)
    np.testing.assert_allclose(s["center"][1], cams[1].center, rtol=1e-6)
    with pytest.raises(CameraError):
        stack_cameras([])


# --- Warp twins ----------------------------------------------------------------------------
@wp.kernel
def _camera_twins(
    X: wp.array(dtype=wp.vec3),  # (C, N) flattened world points, camera = item // N
    uv: wp.array(dtype=wp.vec2),  # (C*N,) pixels
    K: wp.array(dtype=wp.mat33),  # (C,)
    dist: wp.array2d(dtype=wp.float32),  # (C, 5)
    R: wp.array(dtype=wp.mat33),  # (C,)
    t: wp.array(dtype=wp.vec3),  # (C,)
    per_cam: int,
    # outputs
    proj_out: wp.array(dtype=wp.vec3),  # (C*N,) (u, v, depth)
    ray_out: wp.array(dtype=wp.vec3),  # (C*N,) unit world direction of the pixel's ray
):
    """One thread per (camera, item), flattened: cam = item // per_cam."""
    item = wp.tid()
    cam = item // per_cam
    proj_out[item] = common.project(X[item], K, dist, R, t, cam)
    ray_out[item] = common.pixel_ray_n(uv[item][0], uv[item][1], K, dist, R, cam)


def test_warp_camera_twins(rng, device):
    cams = [_camera(rng, name=f"c{i}") for i in range(3)]
    N = 50
    X = np.concatenate([_points_in_view(rng, c, N) for c in cams])
    # pixels that are images of points in view: a random pixel near a corner can lie outside
    # the range of a strong random distortion, where no undistortion exists
    uv = np.concatenate([c.project(_points_in_view(rng, c, N)) for c in cams])
    s = stack_cameras(cams)
    proj = wp.empty(len(X), dtype=wp.vec3, device=device)
    ray = wp.empty(len(X), dtype=wp.vec3, device=device)
    wp.launch(
        _camera_twins, dim=len(X),
        inputs=[
            wp.array(X.astype(np.float32), dtype=wp.vec3, device=device),
            wp.array(uv.astype(np.float32), dtype=wp.vec2, device=device),
            wp.array(s["K"], dtype=wp.mat33, device=device),
            wp.array(s["dist"], dtype=wp.float32, device=device),
            wp.array(s["R"], dtype=wp.mat33, device=device),
            wp.array(s["t"], dtype=wp.vec3, device=device),
            N,
        ],
        outputs=[proj, ray], device=device,
    )
    proj, ray = proj.numpy(), ray.numpy()
    for c, cam in enumerate(cams):
        sl = slice(c * N, (c + 1) * N)
        ref_uv, ref_z = cam.project(X[sl], return_depth=True)
        np.testing.assert_allclose(proj[sl, :2], ref_uv, atol=PIXEL_TOL_F32)
        np.testing.assert_allclose(proj[sl, 2], ref_z, rtol=1e-6)
        n, _ = cam.pixel_rays(uv[sl])
        # float32 direction: ~1e-7 relative, plus the 20-step fixed-point undistortion, which
        # for the strongest random distortions near a corner stops short by up to ~1e-5 rad
        # (8.7e-6 seen once: 0.006 px at these focal lengths)
        np.testing.assert_allclose(ray[sl], n, atol=2e-5)
