"""Constraint rows and their normal-equation reduction (paper 3.1.3, 3.11, 3.12).

Point pose (``point_pose_*``): the incidence of a moved 3D point ``X`` with its pixel's
Plücker ray ``(n, m)`` linearised at the current pose,
``((I + xi^) X) x n - m = 0`` (3.12), gives three rows (rank 2) in the twist
``xi = (omega, v)``:

    d/d omega  = hat(n) @ hat(X)      ((omega x X) x n = [n]x [X]x omega)
    d/d v      = -hat(n)              (v x n = -[n]x v)
    rhs        = -(X x n - m)

With ``angular`` the residual is divided by the point's distance ``rho = |X - c|`` from its
camera centre, ``e = (X x n - m) / rho`` (the sine of the angle between point and ray), and
differentiated with ``rho``; pixel noise then weighs the same at every depth, as in a
reprojection error. The kernel accumulates ``J^T W J`` (6x6) and ``-J^T W e`` (6) by atomic
adds, all in float64 so that the solution reaches well below a micrometre (float32
residuals of points metres from the origin bottom out near 1e-7 m each). Host code:
``mocap.pointpose``.

Kinematic chains (``chain_rows``, ``normal_equations``, ``solve_damped``, ``update_pose``):
the same incidence for rim points on the articulated model, with columns for every joint
on the point's chain (3.2); host code: ``mocap.pose.ChainSolver``.
"""

import warp as wp

from .common import exp_so3


@wp.func
def point_pose_hat(w: wp.vec3d) -> wp.mat33d:
    """Skew matrix (3.7) in float64: hat(w) @ x = w x x."""
    return wp.mat33d(
        wp.float64(0.0), -w[2], w[1],
        w[2], wp.float64(0.0), -w[0],
        -w[1], w[0], wp.float64(0.0),
    )


@wp.kernel
def point_pose_normal_equations(
    points: wp.array(dtype=wp.vec3d),  # (N,) model points, model frame, metres
    ray_n: wp.array(dtype=wp.vec3d),  # (N,) unit ray directions, world
    ray_m: wp.array(dtype=wp.vec3d),  # (N,) ray moments m = c x n, world, metres
    ray_origin: wp.array(dtype=wp.vec3d),  # (N,) camera centre c of each ray, world, metres
    weight: wp.array(dtype=wp.float64),  # (N,) per-correspondence weight (0 drops it)
    rot: wp.mat33d,  # current pose rotation, model -> world
    trans: wp.vec3d,  # current pose translation, metres
    angular: int,  # 1: residual (X x n - m) / |X - c| (radians), 0: X x n - m (metres)
    # outputs
    normal: wp.array2d(dtype=wp.float64),  # (6, 6) += J^T W J, caller zeroes it
    rhs: wp.array(dtype=wp.float64),  # (6,) += -J^T W e, caller zeroes it
    cost: wp.array(dtype=wp.float64),  # (1,) += sum of w |e|^2 (m^2 or rad^2)
):
    """One thread per correspondence: its three rows (3.12) at the current pose, reduced into
    the 6x6 normal equations by atomic adds."""
    corr = wp.tid()
    w = weight[corr]
    if w == wp.float64(0.0):
        return
    X = rot @ points[corr] + trans
    n = ray_n[corr]
    f = wp.cross(X, n) - ray_m[corr]  # (3.2): its length is the point-ray distance
    Hn = point_pose_hat(n)
    A = Hn @ point_pose_hat(X)  # d f / d omega
    B = -Hn  # d f / d v
    if angular != 0:
        # e = f / rho with rho = |X - c|: d rho / d(omega, v) = (X x u, u), u = (X - c) / rho.
        # Without this term the fixed point would be biased towards the camera (a frozen
        # 1/rho^2 weight still rewards shrinking rho).
        d = X - ray_origin[corr]
        rho = wp.length(d)
        u = d / rho
        inv = wp.float64(1.0) / rho
        e_over_rho = f * (inv * inv)
        A = A * inv - wp.outer(e_over_rho, wp.cross(X, u))
        B = B * inv - wp.outer(e_over_rho, u)
        f = f * inv
    r = -f
    AtA = wp.transpose(A) @ A
    AtB = wp.transpose(A) @ B
    BtB = wp.transpose(B) @ B
    Atr = wp.transpose(A) @ r
    Btr = wp.transpose(B) @ r
    for i in range(3):
        wp.atomic_add(rhs, i, w * Atr[i])
        wp.atomic_add(rhs, i + 3, w * Btr[i])
        for j in range(3):
            wp.atomic_add(normal, i, j, w * AtA[i, j])
            wp.atomic_add(normal, i, j + 3, w * AtB[i, j])
            wp.atomic_add(normal, i + 3, j, w * AtB[j, i])
            wp.atomic_add(normal, i + 3, j + 3, w * BtB[i, j])
    wp.atomic_add(cost, 0, w * wp.dot(f, f))
