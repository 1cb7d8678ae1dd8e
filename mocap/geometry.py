"""Rigid-body geometry in twist coordinates (paper section 3.1).

Conventions (DESIGN section 2): metres and radians; a twist is the 6-vector
``xi = (omega, v)`` in the order of (3.8); a rigid motion is a 4x4 matrix ``M`` (3.5)
acting on column vectors, ``x' = R x + t``. A revolute joint with unit axis ``omega``
through point ``q`` has the twist ``(omega, -omega x q)``. A 3D line is a Plücker pair
``(n, m)`` with unit direction ``n`` and moment ``m = x x n`` for any point ``x`` on it
(3.1); the vector ``x x n - m`` has the point-line distance as its length (3.2-3.4).

Every function accepts a single item or a leading batch (``(..., 3)``, ``(..., 6)``,
``(..., 4, 4)``) and computes in float64. The ``@wp.func`` twins used inside kernels live
in ``mocap.kernels.common``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "hat",
    "vee",
    "twist_hat",
    "exp_so3",
    "log_so3",
    "exp_twist",
    "log_twist",
    "compose",
    "invert",
    "transform_points",
    "revolute_twist",
    "transform_twist",
    "plucker_from_points",
    "plucker_from_ray",
    "point_line_vector",
    "point_line_distance",
    "is_rotation",
]

# below this angle the series expansions of sin(t)/t etc. are used (float64 round-off)
_SMALL_ANGLE = 1e-6


def _f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def hat(w) -> np.ndarray:
    """Skew matrix of a 3-vector (3.7): ``hat(w) @ x == cross(w, x)``. Shape (..., 3, 3)."""
    w = _f64(w)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def vee(W) -> np.ndarray:
    """Inverse of :func:`hat` (the skew part of ``W`` if it is not exactly skew)."""
    W = _f64(W)
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def twist_hat(xi) -> np.ndarray:
    """The 4x4 matrix form of a twist (3.6)."""
    xi = _f64(xi)
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = hat(xi[..., :3])
    out[..., :3, 3] = xi[..., 3:]
    return out


def _sinc_terms(theta: np.ndarray):
    """a = sin(t)/t, b = (1-cos t)/t^2, c = (t - sin t)/t^3, with series near 0."""
    t2 = theta * theta
    small = theta < _SMALL_ANGLE
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / (ts**3))
    return a, b, c


def exp_so3(w) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (axis * angle), Rodrigues (3.10)."""
    w = _f64(w)
    theta = np.linalg.norm(w, axis=-1)
    a, b, _ = _sinc_terms(theta)
    W = hat(w)
    eye = np.broadcast_to(np.eye(3), W.shape)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def log_so3(R) -> np.ndarray:
    """Rotation vector of a rotation matrix; angles in [0, pi]. Inverse of :func:`exp_so3`.

    The angle is ``atan2(sin, cos)`` (``arccos`` of the trace alone loses digits near 0 and
    pi, and ``theta / sin(theta)`` then magnifies them); past pi/2 the axis comes from the
    symmetric part ``R + R^T = 2 cos I + 2 (1 - cos) a a^T``, which is well conditioned
    there, and only its sign from the skew part."""
    R = _f64(R)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    s = vee(R)  # sin(theta) * axis
    sin = np.linalg.norm(s, axis=-1)
    theta = np.arctan2(sin, cos)
    out = np.empty(R.shape[:-2] + (3,))
    small = theta < 1e-4
    wide = theta > 0.5 * np.pi
    mid = ~(small | wide)
    out[mid] = (theta[mid] / sin[mid])[..., None] * s[mid]
    # small angles: theta/sin(theta) ~ 1 + theta^2/6
    out[small] = (1.0 + theta[small] ** 2 / 6.0)[..., None] * s[small]
    if np.any(wide):
        Rp = R[wide]
        S = 0.5 * (Rp + np.swapaxes(Rp, -1, -2)) - cos[wide][..., None, None] * np.eye(3)
        diag = np.diagonal(S, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        col = np.take_along_axis(S, k[..., None, None].repeat(3, axis=-1), axis=-2)[..., 0, :]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.where(np.sum(axis * s[wide], axis=-1) < 0, -1.0, 1.0)
        out[wide] = (sign * theta[wide])[..., None] * axis
    return out


def exp_twist(xi, theta=1.0) -> np.ndarray:
    """Rigid motion ``exp(theta * xi^)`` (3.9, 3.10), including the pure translation
    ``omega = 0`` and tiny angles. ``xi`` need not have a unit ``omega``: the rotation
    angle is ``theta * |omega|``. Shape (..., 4, 4)."""
    xi = _f64(xi) * _f64(theta)[..., None]
    w, v = xi[..., :3], xi[..., 3:]
    angle = np.linalg.norm(w, axis=-1)
    a, b, c = _sinc_terms(angle)
    W = hat(w)
    WW = W @ W
    eye = np.broadcast_to(np.eye(3), W.shape)
    R = eye + a[..., None, None] * W + b[..., None, None] * WW
    # left Jacobian of SO(3): equals (3.9)'s (I - R)(w x v) + w w^T v theta for unit w
    V = eye + b[..., None, None] * W + c[..., None, None] * WW
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = np.einsum("...ij,...j->...i", V, v)
    out[..., 3, 3] = 1.0
    return out


def log_twist(M) -> np.ndarray:
    """Twist ``xi`` (theta folded in) with ``exp_twist(xi) == M``. Inverse of :func:`exp_twist`."""
    M = _f64(M)
    w = log_so3(M[..., :3, :3])
    angle = np.linalg.norm(w, axis=-1)
    W = hat(w)
    WW = W @ W
    small = angle < _SMALL_ANGLE
    ts = np.where(small, 1.0, angle)
    # V^-1 = I - W/2 + (1/t^2)(1 - (t/2) cot(t/2)) W^2
    coef = np.where(
        small, 1.0 / 12.0 + angle**2 / 720.0, (1.0 - 0.5 * ts / np.tan(0.5 * ts)) / (ts * ts)
    )
    eye = np.broadcast_to(np.eye(3), W.shape)
    Vinv = eye - 0.5 * W + coef[..., None, None] * WW
    v = np.einsum("...ij,...j->...i", Vinv, M[..., :3, 3])
    return np.concatenate([w, v], axis=-1)


def compose(*motions) -> np.ndarray:
    """Product ``M1 @ M2 @ ...`` of rigid motions (applied right to left)."""
    out = _f64(motions[0])
    for m in motions[1:]:
        out = out @ _f64(m)
    return out


def invert(M) -> np.ndarray:
    """Inverse of a rigid motion without a general matrix inverse."""
    M = _f64(M)
    out = np.zeros_like(M)
    Rt = np.swapaxes(M[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, M[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(M, X) -> np.ndarray:
    """Apply rigid motion(s) ``M`` (..., 4, 4) to points ``X`` (..., 3)."""
    M, X = _f64(M), _f64(X)
    return np.einsum("...ij,...j->...i", M[..., :3, :3], X) + M[..., :3, 3]


def revolute_twist(axis, point) -> np.ndarray:
    """Twist of a revolute joint about the unit ``axis`` through ``point``: ``(w, -w x q)``."""
    w = _f64(axis)
    w = w / np.linalg.norm(w, axis=-1, keepdims=True)
    return np.concatenate([w, -np.cross(w, _f64(point))], axis=-1)


def transform_twist(M, xi) -> np.ndarray:
    """Move a twist by the rigid motion ``M`` (4.21): ``omega' = R omega``,
    ``v' = R v + t x R omega`` (for a revolute twist this is ``(R q + t) x R omega``, the
    paper's form). Then ``exp(theta xi') = M exp(theta xi) M^-1``."""
    M, xi = _f64(M), _f64(xi)
    R, t = M[..., :3, :3], M[..., :3, 3]
    w = np.einsum("...ij,...j->...i", R, xi[..., :3])
    v = np.einsum("...ij,...j->...i", R, xi[..., 3:]) + np.cross(t, w)
    return np.concatenate([w, v], axis=-1)


def plucker_from_points(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Plücker line ``(n, m)`` through points ``a`` and ``b`` (3.1): ``n`` unit, ``m = a x n``."""
    a, b = _f64(a), _f64(b)
    d = b - a
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(norm == 0.0):
        raise ValueError("plucker_from_points: the two points coincide; a line needs two distinct points")
    n = d / norm
    return n, np.cross(a, n)


def plucker_from_ray(origin, direction) -> tuple[np.ndarray, np.ndarray]:
    """Plücker line through ``origin`` along ``direction`` (e.g. a camera centre and the
    world direction of a pixel, 3.1.1)."""
    d = _f64(direction)
    n = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return n, np.cross(_f64(origin), n)


def point_line_vector(x, n, m) -> np.ndarray:
    """``x x n - m`` (3.2): zero iff ``x`` is on the line; its norm is the distance (3.4)."""
    return np.cross(_f64(x), _f64(n)) - _f64(m)


def point_line_distance(x, n, m) -> np.ndarray:
    """Euclidean distance of ``x`` from the Plücker line ``(n, m)`` with unit ``n`` (3.4)."""
    return np.linalg.norm(point_line_vector(x, n, m), axis=-1)


def is_rotation(R, tol: float = 1e-6) -> bool:
    """True when ``R`` is orthonormal with determinant +1 within ``tol``."""
    R = _f64(R)
    if R.shape[-2:] != (3, 3) or not np.all(np.isfinite(R)):
        return False
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
    return bool(err < tol and np.all(np.abs(np.linalg.det(R) - 1.0) < tol))
