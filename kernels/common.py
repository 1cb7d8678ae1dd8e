"""``@wp.func`` twins of ``mocap.geometry`` and ``mocap.camera`` used inside kernels.

Only functions here (no kernels), so this file adds no compiled module of its own: Warp
inlines the functions into the modules of the kernels that call them.

Conventions as in ``mocap.geometry``: twists ``(omega, v)`` as a pair of vec3, rigid
motions as ``wp.transform``-free (R: mat33, t: vec3) pairs, Plücker lines ``(n, m)``.
Camera parameters are passed batched over cameras (see ``mocap.camera.stack_cameras``):
``K`` (C,) mat33, ``dist`` (C, 5) float32, ``R`` (C,) mat33, ``t`` (C,) vec3.
"""

import warp as wp

# below this angle sin(t)/t etc. use their series (float32 round-off)
SMALL_ANGLE = wp.constant(1.0e-4)


@wp.func
def hat(w: wp.vec3) -> wp.mat33:
    """Skew matrix (3.7)."""
    return wp.mat33(0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0)


@wp.func
def _b_term(theta: float) -> float:
    """(1 - cos t) / t^2 as 0.5 (sin(t/2) / (t/2))^2: no cancellation in float32."""
    if theta < SMALL_ANGLE:
        return 0.5 - theta * theta / 24.0
    h = 0.5 * theta
    s = wp.sin(h) / h
    return 0.5 * s * s


@wp.func
def _c_term(theta: float) -> float:
    """(t - sin t) / t^3; its series below 0.2 rad, where the difference cancels in float32."""
    t2 = theta * theta
    if theta < 0.2:
        return 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    return (theta - wp.sin(theta)) / (t2 * theta)


@wp.func
def exp_so3(w: wp.vec3) -> wp.mat33:
    """Rotation of the rotation vector w, Rodrigues (3.10)."""
    theta = wp.length(w)
    W = hat(w)
    a = float(1.0)
    if theta < SMALL_ANGLE:
        a = 1.0 - theta * theta / 6.0
    else:
        a = wp.sin(theta) / theta
    return wp.identity(n=3, dtype=float) + a * W + _b_term(theta) * (W @ W)


@wp.func
def exp_twist_R(w: wp.vec3, v: wp.vec3, theta: float) -> wp.mat33:
    """Rotation part of exp(theta xi^) (3.9)."""
    return exp_so3(w * theta)


@wp.func
def exp_twist_t(w: wp.vec3, v: wp.vec3, theta: float) -> wp.vec3:
    """Translation part of exp(theta xi^) (3.9), valid for omega = 0 and tiny angles."""
    ww = w * theta
    vv = v * theta
    angle = wp.length(ww)
    W = hat(ww)
    b = _b_term(angle)
    c = _c_term(angle)
    V = wp.identity(n=3, dtype=float) + b * W + c * (W @ W)
    return V @ vv


@wp.func
def point_line_vector(x: wp.vec3, n: wp.vec3, m: wp.vec3) -> wp.vec3:
    """x x n - m (3.2); its length is the point-line distance (3.4)."""
    return wp.cross(x, n) - m


@wp.func
def distort(xn: wp.vec2, dist: wp.array2d(dtype=wp.float32), cam: int) -> wp.vec2:
    """OpenCV distortion (k1, k2, p1, p2, k3) of normalised coordinates."""
    k1 = dist[cam, 0]
    k2 = dist[cam, 1]
    p1 = dist[cam, 2]
    p2 = dist[cam, 3]
    k3 = dist[cam, 4]
    x = xn[0]
    y = xn[1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return wp.vec2(xd, yd)


@wp.func
def undistort(xd: wp.vec2, dist: wp.array2d(dtype=wp.float32), cam: int) -> wp.vec2:
    """Inverse of :func:`distort`: fixed-point iteration (as OpenCV's undistortPoints), then
    three Newton steps on ``distort(x) = xd``. The fixed point converges linearly, slowly
    where the distortion is strong (barrel distortion near an image corner, close to where
    the model folds: 2e-3 off after 20 iterations, and OpenCV's 50 were 1e-4 off, seen in a
    random test); Newton's steps from there reach float32 precision."""
    k1 = dist[cam, 0]
    k2 = dist[cam, 1]
    p1 = dist[cam, 2]
    p2 = dist[cam, 3]
    k3 = dist[cam, 4]
    if k1 == 0.0 and k2 == 0.0 and p1 == 0.0 and p2 == 0.0 and k3 == 0.0:
        # no distortion: the iterations below return xd itself (their every correction is
        # an exact zero), at ~25 divisions' cost
        return xd
    x = xd[0]
    y = xd[1]
    for _it in range(20):
        r2 = x * x + y * y
        icdist = 1.0 / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        xn = (xd[0] - dx) * icdist
        yn = (xd[1] - dy) * icdist
        if xn == x and yn == y:
            break  # a fixed point of the float32 map: every further iteration returns it
        x = xn
        y = yn
    for _it in range(3):
        r2 = x * x + y * y
        c = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dc = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)  # d c / d(r2) times 2
        ex = x * c + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd[0]
        ey = y * c + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - xd[1]
        a = c + dc * x * x + 2.0 * p1 * y + 6.0 * p2 * x
        b = dc * x * y + 2.0 * p1 * x + 2.0 * p2 * y
        d = c + dc * y * y + 6.0 * p1 * y + 2.0 * p2 * x
        det = a * d - b * b
        if wp.abs(det) > 1.0e-6:
            x = x - (d * ex - b * ey) / det
            y = y - (a * ey - b * ex) / det
    return wp.vec2(x, y)


@wp.func
def project(
    X: wp.vec3,
    K: wp.array(dtype=wp.mat33),
    dist: wp.array2d(dtype=wp.float32),
    R: wp.array(dtype=wp.mat33),
    t: wp.array(dtype=wp.vec3),
    cam: int,
) -> wp.vec3:
    """Pixel (u, v) of world point X in camera ``cam`` with distortion, and its depth z
    as the third component (z <= 0: behind the camera, u and v are then meaningless)."""
    Xc = R[cam] @ X + t[cam]
    z = Xc[2]
    if z <= 1.0e-9:
        return wp.vec3(0.0, 0.0, z)
    xd = distort(wp.vec2(Xc[0] / z, Xc[1] / z), dist, cam)
    k = K[cam]
    return wp.vec3(k[0, 0] * xd[0] + k[0, 1] * xd[1] + k[0, 2], k[1, 1] * xd[1] + k[1, 2], z)


@wp.func
def pixel_ray_n(
    u: float,
    v: float,
    K: wp.array(dtype=wp.mat33),
    dist: wp.array2d(dtype=wp.float32),
    R: wp.array(dtype=wp.mat33),
    cam: int,
) -> wp.vec3:
    """Unit world direction of the ray through pixel (u, v) of camera ``cam`` (undistorted
    first). With the camera centre C the Plücker line is (n, C x n) (3.1.1)."""
    k = K[cam]
    yd = (v - k[1, 2]) / k[1, 1]
    xd = (u - k[0, 2] - k[0, 1] * yd) / k[0, 0]
    xn = undistort(wp.vec2(xd, yd), dist, cam)
    d = wp.transpose(R[cam]) @ wp.vec3(xn[0], xn[1], 1.0)
    return wp.normalize(d)


@wp.func_native(
    """
union { float f; unsigned int u; } bits;
bits.f = x;
return bits.u;
"""
)
def float_bits(x: float) -> wp.uint32:
    """The IEEE-754 bit pattern of a float32 (monotone in x for x >= 0): packed above an
    index it makes a 64-bit key whose atomic minimum is the nearest (then first) element."""
    ...


@wp.func_native(
    """
union { float f; unsigned int u; } bits;
bits.u = u;
return bits.f;
"""
)
def bits_float(u: wp.uint32) -> float:
    """The float32 of an IEEE-754 bit pattern (inverse of ``float_bits``)."""
    ...
