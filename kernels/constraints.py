"""Constraint rows and their normal-equation reduction (paper 3.1.3, 3.11, 3.12).

Point pose (``point_pose_*``): the incidence of a moved 3D point ``X`` with its pixel's
Plücker ray ``(n, m)`` linearised at the current pose,
``((I + xi^) X) x n - m = 0`` (3.12), gives three rows (rank 2) in the twist
``xi = (omega, v)``:

    d/d omega  = hat(n) @ hat(X)      ((omega x X) x n = [n]x [X]x omega)
    d/d v      = -hat(n)              (v x n = -[n]x v)
    rhs        = -(X x n - m)

The kernel accumulates ``J^T W J`` (6x6) and ``J^T W r`` (6) by atomic adds, all in float64
so that the solution reaches well below a micrometre (float32 residuals of points metres
from the origin bottom out near 1e-7 m each). Host code: ``mocap.pointpose``.
"""

import warp as wp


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
    weight: wp.array(dtype=wp.float64),  # (N,) per-correspondence weight (0 drops it)
    rot: wp.mat33d,  # current pose rotation, model -> world
    trans: wp.vec3d,  # current pose translation, metres
    # outputs
    normal: wp.array2d(dtype=wp.float64),  # (6, 6) += J^T W J, caller zeroes it
    rhs: wp.array(dtype=wp.float64),  # (6,) += J^T W r, caller zeroes it
    cost: wp.array(dtype=wp.float64),  # (1,) += sum of w |X x n - m|^2, m^2
):
    """One thread per correspondence: its three rows (3.12) at the current pose, reduced into
    the 6x6 normal equations by atomic adds."""
    corr = wp.tid()
    w = weight[corr]
    if w == wp.float64(0.0):
        return
    X = rot @ points[corr] + trans
    n = ray_n[corr]
    r = -(wp.cross(X, n) - ray_m[corr])
    Hn = point_pose_hat(n)
    A = Hn @ point_pose_hat(X)  # rows d/d omega
    B = -Hn  # rows d/d v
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
    wp.atomic_add(cost, 0, w * wp.dot(r, r))


@wp.kernel
def point_pose_depth_weights(
    points: wp.array(dtype=wp.vec3d),  # (N,) model points, model frame, metres
    cam_index: wp.array(dtype=wp.int32),  # (N,) camera of each correspondence
    centers: wp.array(dtype=wp.vec3d),  # (C,) camera centres, world, metres
    base_weight: wp.array(dtype=wp.float64),  # (N,) caller's weights
    rot: wp.mat33d,  # current pose rotation, model -> world
    trans: wp.vec3d,  # current pose translation, metres
    # outputs
    weight: wp.array(dtype=wp.float64),  # (N,) base_weight / |X - c|^2, 1/m^2
):
    """One thread per correspondence: divide its weight by the squared distance of the
    current point from its camera, so that the metric point-line residual becomes an
    angular one (pixel noise of a far point then counts as much as that of a near one)."""
    corr = wp.tid()
    X = rot @ points[corr] + trans
    d = X - centers[cam_index[corr]]
    weight[corr] = base_weight[corr] / wp.max(wp.dot(d, d), wp.float64(1.0e-12))
