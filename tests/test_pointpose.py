"""Point-based pose (paper 3.1.3): kernel vs NumPy reference, exact recovery from noiseless
correspondences, accuracy under pixel noise against cv2.solvePnP, and bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import warp as wp

from mocap import geometry as g
from mocap.camera import Camera
from mocap.kernels import constraints
from mocap.pointpose import PointPoseError, estimate_rigid_pose, normal_equations_numpy

# the kernel and the reference both accumulate in float64; only the summation order differs
ASSEMBLY_RTOL = 1e-12
# issue 2: noiseless correspondences recover the motion to these
ROT_TOL_RAD = 1e-5
TRANS_TOL_M = 1e-6
# issue 2: with 1 px noise, no worse than solvePnP (ITERATIVE) by more than 10 %
PNP_MARGIN = 1.10


def _ring_cameras(k: int):
    """k cameras on a 3.5 m ring around the origin looking at (0, 0, 1), lens distortion."""
    cams = []
    for i in range(k):
        a = 2 * np.pi * i / k + 0.3
        cams.append(Camera.look_at(
            f"c{i}", [3.5 * np.cos(a), 3.5 * np.sin(a), 1.6], [0.0, 0.0, 1.0],
            focal=800.0, size=(656, 490), dist=[0.05, -0.02, 1e-3, -1e-3, 0.0],
        ))
    return cams


def _problem(rng, k: int, N: int = 100):
    """Model points in a 0.6 m box, a random true motion near (0, 0, 1), their pixels."""
    cams = _ring_cameras(k)
    Xm = rng.uniform(-0.3, 0.3, (N, 3))
    Mt = g.exp_twist(np.concatenate([rng.normal(size=3), rng.normal(size=3) * 0.1]))
    Mt[:3, 3] += [0.0, 0.0, 1.0]
    Xw = g.transform_points(Mt, Xm)
    ci = np.arange(N) % k
    uv = np.empty((N, 2))
    for c, cam in enumerate(cams):
        uv[ci == c] = cam.project(Xw[ci == c])
    return cams, Xm, uv, ci, Mt


def _start(rng, Mt, max_deg=30.0):
    """A start rotated by up to ``max_deg`` about a random axis and shifted by ~5 cm."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.deg2rad(max_deg) * rng.uniform(0.5, 1.0)
    return g.exp_twist(np.concatenate([axis * angle, rng.normal(size=3) * 0.05])) @ Mt


def _errors(M, Mt):
    """Rotation error (rad) and translation error (m) of M against the truth Mt."""
    E = M @ g.invert(Mt)
    return float(np.linalg.norm(g.log_so3(E[:3, :3]))), float(np.linalg.norm(M[:3, 3] - Mt[:3, 3]))


@pytest.mark.parametrize("angular", [True, False])
def test_kernel_matches_reference(rng, device, angular):
    N = 257
    points = rng.normal(size=(N, 3))
    origin = rng.normal(size=(N, 3)) * 4.0
    n, m = g.plucker_from_points(origin, rng.normal(size=(N, 3)))
    weight = rng.uniform(0.0, 2.0, N)
    weight[::7] = 0.0  # dropped correspondences
    M = g.exp_twist(rng.normal(size=6))

    A_ref, b_ref, c_ref = normal_equations_numpy(points, n, m, origin, weight, M[:3, :3], M[:3, 3], angular=angular)

    arr = lambda a, dt: wp.array(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
    normal = wp.zeros((6, 6), dtype=wp.float64, device=device)
    rhs = wp.zeros(6, dtype=wp.float64, device=device)
    cost = wp.zeros(1, dtype=wp.float64, device=device)
    wp.launch(constraints.point_pose_normal_equations, dim=N,
              inputs=[arr(points, wp.vec3d), arr(n, wp.vec3d), arr(m, wp.vec3d), arr(origin, wp.vec3d),
                      arr(weight, wp.float64), wp.mat33d(*M[:3, :3].ravel()), wp.vec3d(*M[:3, 3]), int(angular)],
              outputs=[normal, rhs, cost], device=device)

    scale = np.abs(A_ref).max()
    np.testing.assert_allclose(normal.numpy(), A_ref, rtol=0, atol=ASSEMBLY_RTOL * scale)
    np.testing.assert_allclose(rhs.numpy(), b_ref, rtol=0, atol=ASSEMBLY_RTOL * np.abs(b_ref).max())
    np.testing.assert_allclose(cost.numpy()[0], c_ref, rtol=ASSEMBLY_RTOL)
    # the normal matrix is symmetric by construction, not by a final mirror
    np.testing.assert_allclose(normal.numpy(), normal.numpy().T, rtol=0, atol=ASSEMBLY_RTOL * scale)


@pytest.mark.parametrize("angular", [True, False])
def test_reference_jacobian_is_the_derivative(rng, angular):
    """The assembled system is the Gauss-Newton system of the residual: A = J^T J and
    b = -J^T e with J from central differences of e under M <- exp(xi^) M."""
    N = 12
    points = rng.normal(size=(N, 3))
    origin = rng.normal(size=(N, 3)) * 4.0
    n, m = g.plucker_from_points(origin, rng.normal(size=(N, 3)))
    M = g.exp_twist(rng.normal(size=6))

    def residual(Mx):
        X = g.transform_points(Mx, points)
        f = np.cross(X, n) - m
        return (f / np.linalg.norm(X - origin, axis=1)[:, None] if angular else f).ravel()

    h = 1e-6
    J = np.stack([(residual(g.exp_twist(h * e) @ M) - residual(g.exp_twist(-h * e) @ M)) / (2 * h)
                  for e in np.eye(6)], axis=1)
    A, b, cost = normal_equations_numpy(points, n, m, origin, np.ones(N), M[:3, :3], M[:3, 3], angular=angular)
    e = residual(M)
    # central differences: truncation ~ h^2, round-off ~ eps / h ~ 1e-10 relative
    np.testing.assert_allclose(A, J.T @ J, rtol=1e-6, atol=1e-8 * np.abs(A).max())
    np.testing.assert_allclose(b, -J.T @ e, rtol=1e-6, atol=1e-8 * np.abs(b).max())
    np.testing.assert_allclose(cost, e @ e, rtol=1e-12)


@pytest.mark.parametrize("k", [1, 2, 4])
@pytest.mark.parametrize("backend", ["warp", "numpy"])
def test_noiseless_recovery(rng, device, k, backend):
    if backend == "numpy" and device != "cpu":
        pytest.skip("the NumPy reference has no device")
    for _ in range(3):
        cams, Xm, uv, ci, Mt = _problem(rng, k)
        M, info = estimate_rigid_pose(cams, Xm, uv, ci, init=_start(rng, Mt), device=device,
                                      backend=backend, return_info=True)
        rot_err, trans_err = _errors(M, Mt)
        assert info.converged and info.iterations < 20
        assert rot_err < ROT_TOL_RAD and trans_err < TRANS_TOL_M, (rot_err, trans_err)
        assert info.rms_distance < 1e-9
        assert g.is_rotation(M[:3, :3], tol=1e-12)


def test_plain_metric_system_also_recovers(rng):
    cams, Xm, uv, ci, Mt = _problem(rng, 2)
    M = estimate_rigid_pose(cams, Xm, uv, ci, init=_start(rng, Mt), residual="distance")
    rot_err, trans_err = _errors(M, Mt)
    assert rot_err < ROT_TOL_RAD and trans_err < TRANS_TOL_M


def test_warp_equals_numpy_backend(rng):
    cams, Xm, uv, ci, Mt = _problem(rng, 4)
    uv = uv + rng.normal(size=uv.shape) * 0.5
    init = _start(rng, Mt)
    Mw, iw = estimate_rigid_pose(cams, Xm, uv, ci, init=init, backend="warp", return_info=True)
    Mn, inp = estimate_rigid_pose(cams, Xm, uv, ci, init=init, backend="numpy", return_info=True)
    # float64 both ways: the paths differ by summation order only
    np.testing.assert_allclose(Mw, Mn, atol=1e-12)
    assert iw.iterations == inp.iterations


def _solvepnp_pose(cam: Camera, Xm, uv):
    ok, rvec, tvec = cv2.solvePnP(Xm, uv, cam.K, cam.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    Mc = np.eye(4)
    Mc[:3, :3], Mc[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return g.invert(cam.extrinsic) @ Mc  # model -> camera -> world


def test_noisy_single_camera_matches_solvepnp(rng):
    ours, pnp = [], []
    for _ in range(100):
        cams, Xm, uv, ci, Mt = _problem(rng, 1)
        uv = uv + rng.normal(size=uv.shape)  # 1 px Gaussian noise
        ours.append(_errors(estimate_rigid_pose(cams, Xm, uv, ci, init=_start(rng, Mt)), Mt))
        pnp.append(_errors(_solvepnp_pose(cams[0], Xm, uv), Mt))
    ours_med, pnp_med = np.median(ours, axis=0), np.median(pnp, axis=0)
    assert ours_med[0] <= PNP_MARGIN * pnp_med[0], ("rotation", ours_med, pnp_med)
    assert ours_med[1] <= PNP_MARGIN * pnp_med[1], ("translation", ours_med, pnp_med)


def test_noise_in_one_of_four_cameras(rng):
    """All cameras in one system: 1 px noise in one camera barely moves the joint estimate,
    which beats solvePnP on the noisy camera alone."""
    ours, pnp = [], []
    for _ in range(20):
        cams, Xm, uv, ci, Mt = _problem(rng, 4)
        noisy = ci == 0
        uv[noisy] += rng.normal(size=(noisy.sum(), 2))
        ours.append(_errors(estimate_rigid_pose(cams, Xm, uv, ci, init=_start(rng, Mt)), Mt))
        pnp.append(_errors(_solvepnp_pose(cams[0], Xm[noisy], uv[noisy]), Mt))
    assert np.all(np.median(ours, axis=0) < np.median(pnp, axis=0))


def test_bad_input():
    cams = _ring_cameras(2)
    X = np.random.default_rng(1).uniform(-0.3, 0.3, (10, 3))
    uv = np.full((10, 2), 300.0)
    ci = np.zeros(10, dtype=int)
    with pytest.raises(PointPoseError, match="shape"):
        estimate_rigid_pose(cams, X[:, :2], uv, ci)
    with pytest.raises(PointPoseError, match="pixels"):
        estimate_rigid_pose(cams, X, uv[:5], ci)
    with pytest.raises(PointPoseError, match="cam_index is required"):
        estimate_rigid_pose(cams, X, uv)
    with pytest.raises(PointPoseError, match=r"\[0, 1\]"):
        estimate_rigid_pose(cams, X, uv, ci + 2)
    with pytest.raises(PointPoseError, match="at least 3"):
        estimate_rigid_pose(cams, X[:2], uv[:2], ci[:2])
    with pytest.raises(PointPoseError, match="non-finite"):
        estimate_rigid_pose(cams, np.where(X == X[0, 0], np.nan, X), uv, ci)
    with pytest.raises(PointPoseError, match="init"):
        estimate_rigid_pose(cams, X, uv, ci, init=np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(PointPoseError, match="residual"):
        estimate_rigid_pose(cams, X, uv, ci, residual="pixels")
    with pytest.raises(PointPoseError, match="backend"):
        estimate_rigid_pose(cams, X, uv, ci, backend="torch")


def test_degenerate_points_raise(rng):
    """Collinear model points leave the rotation about their line free."""
    cams, _, _, _, Mt = _problem(rng, 1)
    Xm = np.outer(np.linspace(-0.3, 0.3, 20), [1.0, 0.5, 0.2])
    uv = cams[0].project(g.transform_points(Mt, Xm))
    with pytest.raises(PointPoseError, match="do not determine"):
        estimate_rigid_pose(cams, Xm, uv, init=Mt, backend="numpy")


def test_no_convergence_warns(rng):
    cams, Xm, uv, ci, Mt = _problem(rng, 2)
    with pytest.warns(UserWarning, match="no convergence"):
        M, info = estimate_rigid_pose(cams, Xm, uv, ci, init=_start(rng, Mt), max_iter=1,
                                      backend="numpy", return_info=True)
    assert not info.converged and info.iterations == 1
