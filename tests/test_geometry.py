"""Twists, exponential map, Plücker lines (mocap.geometry) against independent
implementations (scipy Rotation, scipy.linalg.expm), and the @wp.func twins against NumPy."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import warp as wp
from scipy.spatial.transform import Rotation

from mocap import geometry as g
from mocap.kernels import common

# float64 closed forms vs scipy's independent float64 algorithms: a few ulps of O(1) values
F64_TOL = 1e-12
# Warp twins compute in float32: ~1e-7 relative, a few ulps through sin/cos and products
F32_TOL = 2e-6


def _random_rotvecs(rng, n, lo=0.0, hi=np.pi):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(lo, hi, size=(n, 1))


def test_hat_vee(rng):
    w, x = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", g.hat(w), x), np.cross(w, x), atol=F64_TOL)
    np.testing.assert_allclose(g.vee(g.hat(w)), w, atol=F64_TOL)
    xi = rng.normal(size=6)
    T = g.twist_hat(xi)
    np.testing.assert_array_equal(T[3], 0.0)
    np.testing.assert_allclose(T[:3, 3], xi[3:])


def test_exp_so3_matches_scipy(rng):
    w = _random_rotvecs(rng, 200, 0.0, np.pi)
    np.testing.assert_allclose(g.exp_so3(w), Rotation.from_rotvec(w).as_matrix(), atol=F64_TOL)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-6, 1e-4, 0.5, 3.0])
def test_exp_so3_small_and_regular_angles(rng, angle):
    w = _random_rotvecs(rng, 20, angle, angle)
    R = g.exp_so3(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=F64_TOL)
    assert g.is_rotation(R, tol=1e-12)


def test_log_so3_round_trip(rng):
    w = _random_rotvecs(rng, 500, 0.0, np.pi - 1e-3)
    # the angle from atan2 and the axis from the better-conditioned part keep this to a few
    # ulps everywhere; arccos of the trace alone lost ~1e-9 within a degree of pi
    np.testing.assert_allclose(g.log_so3(g.exp_so3(w)), w, atol=1e-13)
    many = g.exp_so3(rng.normal(size=(20000, 3)))
    np.testing.assert_allclose(g.exp_so3(g.log_so3(many)), many, rtol=0, atol=1e-14)
    R = Rotation.random(200, random_state=int(rng.integers(2**31))).as_matrix()
    np.testing.assert_allclose(g.log_so3(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-9)


@pytest.mark.parametrize("gap", [1e-3, 1e-5, 1e-8, 0.0])
def test_log_so3_near_pi(rng, gap):
    w = _random_rotvecs(rng, 50, np.pi - gap, np.pi - gap)
    got = g.log_so3(g.exp_so3(w))
    # the angle is atan2(|skew|, cos) and the axis comes from the symmetric part
    assert np.allclose(np.linalg.norm(got, axis=1), np.pi - gap, atol=1e-13)
    np.testing.assert_allclose(g.exp_so3(got), g.exp_so3(w), rtol=0, atol=1e-14)
    if gap >= 1e-5:  # away from exactly pi the sign of the axis is determined
        np.testing.assert_allclose(got, w, atol=1e-12)


def test_exp_twist_matches_expm(rng):
    for _ in range(50):
        xi = np.concatenate([_random_rotvecs(rng, 1, 0.0, 3.0)[0], rng.normal(size=3)])
        theta = rng.uniform(-2, 2)
        np.testing.assert_allclose(
            g.exp_twist(xi, theta), scipy.linalg.expm(theta * g.twist_hat(xi)), atol=1e-11
        )


def test_exp_twist_pure_translation_and_tiny_angles(rng):
    v = rng.normal(size=3)
    M = g.exp_twist(np.concatenate([np.zeros(3), v]))
    np.testing.assert_array_equal(M[:3, :3], np.eye(3))
    np.testing.assert_allclose(M[:3, 3], v, atol=F64_TOL)
    for angle in (1e-12, 1e-9, 1e-7, 1e-5):
        xi = np.concatenate([_random_rotvecs(rng, 1, angle, angle)[0], v])
        np.testing.assert_allclose(g.exp_twist(xi), scipy.linalg.expm(g.twist_hat(xi)), atol=F64_TOL)


def test_exp_twist_revolute_fixes_its_axis(rng):
    # a revolute motion about the line through q leaves q (and the whole axis) in place (3.9)
    w = _random_rotvecs(rng, 1, 1.0, 1.0)[0]
    q = rng.normal(size=3)
    M = g.exp_twist(g.revolute_twist(w, q), rng.uniform(0.1, 3.0))
    for s in (0.0, 1.0, -2.5):
        p = q + s * w
        np.testing.assert_allclose(g.transform_points(M, p), p, atol=1e-12)


def test_log_twist_round_trip(rng):
    xi = np.concatenate([_random_rotvecs(rng, 300, 0.0, 3.0), rng.normal(size=(300, 3))], axis=1)
    np.testing.assert_allclose(g.log_twist(g.exp_twist(xi)), xi, atol=1e-9)
    tiny = xi.copy()
    tiny[:, :3] *= 1e-9
    np.testing.assert_allclose(g.log_twist(g.exp_twist(tiny)), tiny, atol=1e-12)


def test_compose_invert_transform(rng):
    A = g.exp_twist(rng.normal(size=6))
    B = g.exp_twist(rng.normal(size=6))
    X = rng.normal(size=(7, 3))
    np.testing.assert_allclose(g.compose(A, g.invert(A)), np.eye(4), atol=F64_TOL)
    np.testing.assert_allclose(g.invert(A), np.linalg.inv(A), atol=F64_TOL)
    np.testing.assert_allclose(
        g.transform_points(g.compose(A, B), X), g.transform_points(A, g.transform_points(B, X)), atol=F64_TOL
    )


def test_transform_twist_conjugates(rng):
    # (4.21): exp(theta xi') = M exp(theta xi) M^-1, and a revolute twist moves with its line
    M = g.exp_twist(rng.normal(size=6))
    w, q = _random_rotvecs(rng, 1, 1.0, 1.0)[0], rng.normal(size=3)
    xi = g.revolute_twist(w, q)
    moved = g.transform_twist(M, xi)
    theta = rng.uniform(-3, 3)
    np.testing.assert_allclose(
        g.exp_twist(moved, theta), M @ g.exp_twist(xi, theta) @ g.invert(M), atol=1e-11
    )
    R, t = M[:3, :3], M[:3, 3]
    np.testing.assert_allclose(moved, g.revolute_twist(R @ w, R @ q + t), atol=1e-12)
    general = rng.normal(size=6)
    np.testing.assert_allclose(
        g.exp_twist(g.transform_twist(M, general), theta),
        M @ g.exp_twist(general, theta) @ g.invert(M),
        atol=1e-10,
    )


def test_plucker_and_point_line_distance(rng):
    a, b = rng.normal(size=(2, 50, 3))
    n, m = g.plucker_from_points(a, b)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)
    np.testing.assert_allclose(g.point_line_distance(a, n, m), 0.0, atol=1e-12)
    np.testing.assert_allclose(g.point_line_distance(b, n, m), 0.0, atol=1e-12)
    x = rng.normal(size=(50, 3))
    d = x - a
    perp = d - np.sum(d * n, axis=1, keepdims=True) * n  # independent: remove the along-line part
    np.testing.assert_allclose(g.point_line_distance(x, n, m), np.linalg.norm(perp, axis=1), atol=1e-12)
    n2, m2 = g.plucker_from_ray(a, 3.0 * (b - a))
    np.testing.assert_allclose(n2, n, atol=1e-15)
    np.testing.assert_allclose(m2, m, atol=1e-12)
    with pytest.raises(ValueError, match="coincide"):
        g.plucker_from_points(a[0], a[0])


def test_is_rotation():
    assert g.is_rotation(np.eye(3))
    assert not g.is_rotation(np.diag([1.0, 1.0, -1.0]))
    assert not g.is_rotation(np.eye(3) * 1.01)
    assert not g.is_rotation(np.full((3, 3), np.nan))
    assert not g.is_rotation(np.eye(4))


# --- Warp twins ----------------------------------------------------------------------------
@wp.kernel
def _geometry_twins(
    w: wp.array(dtype=wp.vec3),  # (N,) rotation vectors / twist omega
    v: wp.array(dtype=wp.vec3),  # (N,) twist v
    theta: wp.array(dtype=wp.float32),  # (N,)
    x: wp.array(dtype=wp.vec3),  # (N,) points
    n: wp.array(dtype=wp.vec3),  # (N,) line directions
    m: wp.array(dtype=wp.vec3),  # (N,) line moments
    # outputs
    hat_out: wp.array(dtype=wp.mat33),  # (N,)
    rot_out: wp.array(dtype=wp.mat33),  # (N,) exp_so3(w)
    twist_R_out: wp.array(dtype=wp.mat33),  # (N,) rotation of exp(theta xi^)
    twist_t_out: wp.array(dtype=wp.vec3),  # (N,) translation of exp(theta xi^)
    plv_out: wp.array(dtype=wp.vec3),  # (N,) x x n - m
):
    """One thread per test item."""
    item = wp.tid()
    hat_out[item] = common.hat(w[item])
    rot_out[item] = common.exp_so3(w[item])
    twist_R_out[item] = common.exp_twist_R(w[item], v[item], theta[item])
    twist_t_out[item] = common.exp_twist_t(w[item], v[item], theta[item])
    plv_out[item] = common.point_line_vector(x[item], n[item], m[item])


def _run_twins(device, w, v, theta, x, n, m):
    def arr(a, dtype):
        return wp.array(np.asarray(a, np.float32), dtype=dtype, device=device)

    N = len(w)
    outs = [wp.empty(N, dtype=t, device=device) for t in (wp.mat33, wp.mat33, wp.mat33, wp.vec3, wp.vec3)]
    wp.launch(
        _geometry_twins, dim=N,
        inputs=[arr(w, wp.vec3), arr(v, wp.vec3), arr(theta, wp.float32), arr(x, wp.vec3), arr(n, wp.vec3), arr(m, wp.vec3)],
        outputs=outs, device=device,
    )
    return [o.numpy() for o in outs]


def test_warp_geometry_twins(rng, device):
    N = 64
    # zero (pure translation), the series regime below 1e-4, the band just above the series
    # switch where float32 1 - cos cancels, and regular angles
    angles = np.concatenate([[0.0, 1e-7, 5e-5, 2e-4, 1e-3, 1e-2, 0.1], rng.uniform(0.0, 3.0, N - 7)])
    w = _random_rotvecs(rng, N, 1.0, 1.0) * angles[:, None]
    v = rng.normal(size=(N, 3))
    theta = rng.uniform(-1.5, 1.5, N)
    x = rng.normal(size=(N, 3))
    n, m = g.plucker_from_points(rng.normal(size=(N, 3)), rng.normal(size=(N, 3)))
    hat_w, rot, tR, tt, plv = _run_twins(device, w, v, theta, x, n, m)
    ref = g.exp_twist(np.concatenate([w, v], axis=1), theta)
    np.testing.assert_allclose(hat_w, g.hat(w), atol=F32_TOL * 4)
    np.testing.assert_allclose(rot, g.exp_so3(w), atol=F32_TOL)
    np.testing.assert_allclose(tR, ref[:, :3, :3], atol=F32_TOL)
    np.testing.assert_allclose(tt, ref[:, :3, 3], atol=F32_TOL * 4)  # |v theta| up to ~5
    np.testing.assert_allclose(plv, g.point_line_vector(x, n, m), atol=F32_TOL * 4)


def test_warp_exp_twist_t_small_angles(device):
    angles = np.array([1.5e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1])
    N = len(angles)
    w = np.tile(np.array([0.48, -0.6, 0.64]), (N, 1)) * angles[:, None]
    v = np.tile(np.array([1.0, 2.0, -1.5]), (N, 1))
    theta = np.ones(N)
    zeros = np.zeros((N, 3))
    _, _, _, tt, _ = _run_twins(device, w, v, theta, zeros, zeros + [1.0, 0, 0], zeros)
    ref = g.exp_twist(np.concatenate([w, v], axis=1), theta)
    np.testing.assert_allclose(tt, ref[:, :3, 3], atol=F32_TOL * 4)
