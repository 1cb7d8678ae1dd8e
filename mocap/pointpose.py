"""Rigid pose from 2D-3D point correspondences over calibrated cameras (paper 3.1.3).

Each pixel is reconstructed once to its Plücker ray ``L = (n, m)`` (3.1.1,
``Camera.pixel_rays``); the moved model point ``M X`` must lie on it,
``(exp(xi^) X) x n - m = 0`` (3.11). Linearised as ``((I + xi^) X) x n - m = 0`` (3.12), every
correspondence gives three rows (rank 2) in the twist ``xi = (omega, v)``; the rows of all
cameras form one system ("the spatial errors of all involved cameras are minimized"). Its
6x6 normal equations are reduced on the device (``mocap.kernels.constraints``), solved on
the host, and the pose is updated ``M <- exp(xi^) M`` (Rodrigues, 3.9/3.10) until the update
is below ``tol``.

Decisions:

* ``residual="angle"`` (default) divides the paper's metric point-line vector (3.4) by the
  point's distance ``rho`` from its camera and differentiates ``rho`` too: the residual is
  the sine of the angle between point and ray, so pixel noise weighs the same at every
  depth, as in a reprojection error. Measured over 1000 trials (100 points in a 0.6 m box
  3.5 m from one camera, 1 px noise) the RMS errors equal cv2.solvePnP's (ITERATIVE) to
  0.1 %; the plain metric residual (``residual="distance"``, the paper's system) is 7 %
  worse in translation, and a frozen ``1/rho^2`` weight (no derivative of ``rho``) is
  biased towards the camera (8 % worse here, 25 % for a 0.3 m box).
* Everything is float64, also in the kernel: the residual of a point metres from the
  origin needs it to resolve micrometres.
* ``backend="numpy"`` runs the identical loop with the NumPy reference assembly
  (:func:`normal_equations_numpy`); tests compare the two.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from . import geometry
from .camera import Camera

__all__ = [
    "PointPoseError",
    "PointPoseInfo",
    "estimate_rigid_pose",
    "normal_equations_numpy",
]

# relative eigenvalue floor of J^T J below which the pose is not determined by the data
_RANK_TOL = 1e-12


class PointPoseError(ValueError):
    """Inputs of a point-pose problem are malformed or do not determine the pose."""


@dataclass
class PointPoseInfo:
    """Convergence record of :func:`estimate_rigid_pose`.

    Fields:
        iterations: number of linearise-solve-update steps taken.
        converged: True when the last update was below ``tol``.
        update_norms: (iterations,) float64 norms of each twist update |xi| (rad and m mixed).
        costs: (iterations,) float64 weighted sum of squared residuals before each update
            (rad^2 for residual="angle", m^2 for "distance").
        rms_distance: float, RMS point-line distance (3.4) at the returned pose, metres.
        distances: (N,) float64 point-line distance of every correspondence at the
            returned pose, metres.
    """

    iterations: int
    converged: bool
    update_norms: np.ndarray
    costs: np.ndarray
    rms_distance: float
    distances: np.ndarray = field(repr=False)


def normal_equations_numpy(points, ray_n, ray_m, ray_origin, weight, R, t, *, angular=True):
    """NumPy reference of ``kernels.constraints.point_pose_normal_equations``: ``J^T W J``
    (6, 6), ``-J^T W e`` (6,) and ``sum w |e|^2`` for model ``points`` (N, 3) at pose
    ``(R, t)`` against rays ``(ray_n, ray_m)`` (N, 3) from centres ``ray_origin`` (N, 3),
    weights (N,). ``angular``: residual divided by the distance to the camera."""
    X = points @ R.T + t
    f = np.cross(X, ray_n) - ray_m
    Hn = geometry.hat(ray_n)
    J = np.concatenate([Hn @ geometry.hat(X), -Hn], axis=-1)  # (N, 3, 6), rows of (3.12)
    if angular:
        d = X - ray_origin
        rho = np.linalg.norm(d, axis=-1)
        u = d / rho[:, None]
        grad_rho = np.concatenate([np.cross(X, u), u], axis=-1)  # (N, 6)
        J = J / rho[:, None, None] - (f / rho[:, None] ** 2)[:, :, None] * grad_rho[:, None, :]
        f = f / rho[:, None]
    JtW = np.swapaxes(J, -1, -2) * weight[:, None, None]
    A = np.einsum("nij,njk->ik", JtW, J)
    b = -np.einsum("nij,nj->i", JtW, f)
    return A, b, float(np.sum(weight * np.sum(f * f, axis=-1)))


class _NumpyAssembly:
    def __init__(self, points, ray_n, ray_m, ray_origin, weight, angular):
        self.args = (points, ray_n, ray_m, ray_origin, weight)
        self.angular = angular

    def __call__(self, R, t):
        return normal_equations_numpy(*self.args, R, t, angular=self.angular)


class _WarpAssembly:
    """Device arrays built once per problem; each call launches the assembly and copies the
    6x6 system back (the point-pose solve is on the host)."""

    def __init__(self, points, ray_n, ray_m, ray_origin, weight, angular, device):
        import warp as wp

        from .kernels import constraints

        self.wp, self.kernel, self.device = wp, constraints.point_pose_normal_equations, device
        self.N = len(points)
        arr = lambda a, dt: wp.array(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        self.inputs = [arr(points, wp.vec3d), arr(ray_n, wp.vec3d), arr(ray_m, wp.vec3d),
                       arr(ray_origin, wp.vec3d), arr(weight, wp.float64)]
        self.angular = int(bool(angular))
        self.normal = wp.zeros((6, 6), dtype=wp.float64, device=device)
        self.rhs = wp.zeros(6, dtype=wp.float64, device=device)
        self.cost = wp.zeros(1, dtype=wp.float64, device=device)

    def __call__(self, R, t):
        wp = self.wp
        self.normal.zero_()
        self.rhs.zero_()
        self.cost.zero_()
        wp.launch(self.kernel, dim=self.N,
                  inputs=[*self.inputs, wp.mat33d(*np.ravel(R)), wp.vec3d(*t), self.angular],
                  outputs=[self.normal, self.rhs, self.cost], device=self.device)
        return self.normal.numpy(), self.rhs.numpy(), float(self.cost.numpy()[0])


def _check_inputs(cameras, points_3d, pixels, cam_index, weights):
    cams = [cameras] if isinstance(cameras, Camera) else list(cameras)
    if not cams or not all(isinstance(c, Camera) for c in cams):
        raise PointPoseError("cameras must be a mocap.Camera or a non-empty list of them")
    X = np.asarray(points_3d, dtype=np.float64)
    uv = np.asarray(pixels, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise PointPoseError(f"points_3d must have shape (N, 3), got {X.shape}")
    if uv.shape != (len(X), 2):
        raise PointPoseError(f"pixels must have shape (N, 2) = ({len(X)}, 2) to match points_3d, got {uv.shape}")
    if cam_index is None:
        if len(cams) != 1:
            raise PointPoseError("cam_index is required with more than one camera: give the camera of each pixel")
        cam_index = np.zeros(len(X), dtype=np.int64)
    ci = np.asarray(cam_index)
    if ci.ndim == 0:
        ci = np.full(len(X), int(ci))
    if ci.shape != (len(X),) or not np.issubdtype(ci.dtype, np.integer):
        raise PointPoseError(f"cam_index must be (N,) integers = ({len(X)},), got {ci.shape} {ci.dtype}")
    if len(ci) and (ci.min() < 0 or ci.max() >= len(cams)):
        raise PointPoseError(f"cam_index values must lie in [0, {len(cams) - 1}], got [{ci.min()}, {ci.max()}]")
    w = np.ones(len(X)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(X),) or np.any(w < 0):
        raise PointPoseError(f"weights must be (N,) = ({len(X)},) non-negative numbers, got {w.shape}")
    for name, a in (("points_3d", X), ("pixels", uv), ("weights", w)):
        if not np.all(np.isfinite(a)):
            raise PointPoseError(f"{name} contains non-finite values; drop those correspondences")
    if np.count_nonzero(w) < 3:
        raise PointPoseError(f"{np.count_nonzero(w)} correspondences with weight > 0: at least 3 are needed for a rigid pose")
    return cams, X, uv, ci.astype(np.int64), w


def estimate_rigid_pose(
    cameras,
    points_3d,
    pixels,
    cam_index=None,
    *,
    init=None,
    weights=None,
    residual: str = "angle",
    device: str = "cpu",
    backend: str = "warp",
    tol: float = 1e-10,
    max_iter: int = 50,
    return_info: bool = False,
):
    """Rigid motion ``M`` (4x4 float64) that moves the model ``points_3d`` onto the rays of
    their ``pixels`` (3.11), over one or more cameras at once (3.1.3).

    Args:
        cameras: a :class:`~mocap.camera.Camera` or list of them (world calibration).
        points_3d: (N, 3) model points, model frame, metres.
        pixels: (N, 2) observed pixels (u, v), OpenCV convention, distorted (raw image).
        cam_index: (N,) int, the camera of each pixel (may be omitted with one camera).
        init: (4, 4) start pose; identity when None. Gauss-Newton converges from starts
            within ~30-45 degrees; give a rough estimate when the pose is far from identity.
        weights: (N,) non-negative weights per correspondence (0 drops one).
        residual: "angle" (point-ray distance over the distance to the camera; default) or
            "distance" (the paper's metric point-ray distance); see the module docstring.
        device: Warp device for the assembly kernel ("cpu", "cuda:0").
        backend: "warp" (kernel) or "numpy" (reference, same loop).
        tol: stop when the twist update's norm is below this (rad / m).
        max_iter: the most iterations.
        return_info: also return a :class:`PointPoseInfo`.

    Returns:
        ``M``, or ``(M, info)`` with ``return_info``. Not converging within ``max_iter``
        warns (and is recorded in ``info.converged``).

    Raises:
        PointPoseError: malformed inputs, fewer than 3 usable correspondences, or
            correspondences that do not determine all 6 degrees of freedom.
    """
    cams, X, uv, ci, w = _check_inputs(cameras, points_3d, pixels, cam_index, weights)
    M = np.eye(4) if init is None else np.asarray(init, dtype=np.float64).copy()
    if M.shape != (4, 4) or not geometry.is_rotation(M[:3, :3], tol=1e-6) or not np.all(np.isfinite(M)):
        raise PointPoseError("init must be a 4x4 rigid motion (rotation block orthonormal, det +1)")
    if backend not in ("warp", "numpy"):
        raise PointPoseError(f"backend must be 'warp' or 'numpy', got {backend!r}")
    if residual not in ("angle", "distance"):
        raise PointPoseError(f"residual must be 'angle' or 'distance', got {residual!r}")
    if tol <= 0 or max_iter < 1:
        raise PointPoseError("tol must be > 0 and max_iter >= 1")

    # rays are reconstructed once (3.1.3: "the projection rays only need to be reconstructed once")
    n = np.empty_like(X)
    m = np.empty_like(X)
    for c, cam in enumerate(cams):
        sel = ci == c
        if np.any(sel):
            n[sel], m[sel] = cam.pixel_rays(uv[sel])
    origin = np.stack([cam.center for cam in cams])[ci]
    angular = residual == "angle"
    if backend == "warp":
        assemble = _WarpAssembly(X, n, m, origin, w, angular, device)
    else:
        assemble = _NumpyAssembly(X, n, m, origin, w, angular)

    norms, costs = [], []
    converged = False
    for _ in range(max_iter):
        A, b, cost = assemble(M[:3, :3], M[:3, 3])
        xi = _solve(A, b)
        M = geometry.exp_twist(xi) @ M  # M <- exp(xi^) M
        # re-orthonormalise: thousands of float64 products drift by ~1e-16 each
        U, _, Vt = np.linalg.svd(M[:3, :3])
        M[:3, :3] = U @ Vt
        norms.append(float(np.linalg.norm(xi)))
        costs.append(cost)
        if norms[-1] < tol:
            converged = True
            break
    d = geometry.point_line_distance(geometry.transform_points(M, X), n, m)
    info = PointPoseInfo(
        iterations=len(norms),
        converged=converged,
        update_norms=np.array(norms),
        costs=np.array(costs),
        rms_distance=float(np.sqrt(np.sum(w * d * d) / np.sum(w))),
        distances=d,
    )
    if not converged:
        warnings.warn(
            f"estimate_rigid_pose: no convergence in {max_iter} iterations (last update "
            f"{norms[-1]:.3g} > tol {tol:g}); give a closer init or raise max_iter",
            stacklevel=2,
        )
    return (M, info) if return_info else M


def _solve(A, b):
    """Solve the 6x6 normal equations; refuse a system that leaves a DOF free."""
    evals = np.linalg.eigvalsh(A)
    if not np.all(np.isfinite(evals)) or evals[-1] <= 0 or evals[0] <= _RANK_TOL * evals[-1]:
        raise PointPoseError(
            "the correspondences do not determine all 6 pose degrees of freedom (points "
            "collinear or too few, or rays degenerate); add correspondences spread over the object"
        )
    return np.linalg.solve(A, b)
