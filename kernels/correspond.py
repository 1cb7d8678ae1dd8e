"""Contour correspondences between the image silhouette and the model rim (3.1.4, 3.4).

Thread mappings are stated per kernel. Every array carries a leading problem axis ``b``
(a sequence or a pose hypothesis; 1 in the plain tracker) and a camera axis ``c``.

Pairs. For every camera the tracker keeps ``NI`` image-contour points (sampled, low-passed
contour pixels; their Plücker rays (3.1.1)) and up to ``NR`` rim points (3D surface points
on the model silhouette's boundary, from ``contour.py``). A pair is a rim point and a ray:
- pair ``p < NI``: image point ``p`` and the rim point nearest to its ray, by the point-line
  distance ``||X x n - m||`` (3.4);
- pair ``p = NI + j``: rim point ``j`` and the image ray nearest to it (the second direction,
  DESIGN section 3: the rim of a fast limb pulls towards the image even where the sampled
  image contour has few points).
Distances are also expressed in pixels (``d * f / z``) so that the outlier threshold
``max(k * median, floor)`` is resolution-aware; the median comes from a per-camera
histogram on the device, so no host round trip is needed (DESIGN section 4).
"""

import warp as wp

from .common import bits_float, float_bits, pixel_ray_n

# forward launches only (nothing differentiates through these kernels): no adjoint code
# to compile, about half of a cold compile
wp.set_module_options({"enable_backward": False})

# log-spaced histogram of pair distances in pixels: bin = floor(HIST_SCALE * log2(1 + d))
HIST_BINS = wp.constant(128)
HIST_SCALE = wp.constant(12.0)


@wp.func
def _hist_bin(d_px: float) -> int:
    b = int(wp.floor(HIST_SCALE * wp.log2(1.0 + d_px)))
    return wp.clamp(b, 0, HIST_BINS - 1)


@wp.func
def _bin_value(b: int) -> float:
    # centre of bin b in pixels
    return wp.pow(2.0, (float(b) + 0.5) / HIST_SCALE) - 1.0


@wp.kernel
def contour_rays(
    img_pts: wp.array3d(dtype=wp.vec2),  # (B, C, NI) pixel coordinates (u, v)
    img_count: wp.array2d(dtype=wp.int32),  # (B, C) valid points per camera
    K: wp.array(dtype=wp.mat33),  # (C,)
    dist: wp.array2d(dtype=wp.float32),  # (C, 5)
    R: wp.array(dtype=wp.mat33),  # (C,)
    center: wp.array(dtype=wp.vec3),  # (C,) camera centres, world
    # outputs
    img_n: wp.array3d(dtype=wp.vec3),  # (B, C, NI) unit ray directions, world
    img_m: wp.array3d(dtype=wp.vec3),  # (B, C, NI) moments C x n (3.1)
):
    """Plücker rays of image-contour points. One thread per (problem, camera, point)."""
    b, c, i = wp.tid()
    if i >= img_count[b, c]:
        img_n[b, c, i] = wp.vec3(0.0)
        img_m[b, c, i] = wp.vec3(0.0)
        return
    p = img_pts[b, c, i]
    n = pixel_ray_n(p[0], p[1], K, dist, R, c)
    img_n[b, c, i] = n
    img_m[b, c, i] = wp.cross(center[c], n)


@wp.struct
class RimRule:
    """What ``_rim_pulls`` reads: the rim points' pixels, the image silhouettes, the cameras
    that show parts the (partial) model lacks, and the model's root pose and cut plane."""

    uv: wp.array3d(dtype=wp.vec2)  # (B, C, NR) pixels of the rim points
    mask: wp.array4d(dtype=wp.uint8)  # (B, C, H, W) image silhouettes
    unmodelled: wp.array2d(dtype=wp.int32)  # (B, C) 1: the image shows parts the model lacks
    inside_px: int  # 0: the rule is off
    M_R: wp.array(dtype=wp.mat33)  # (B,) root rotation (model frame of the cut)
    M_t: wp.array(dtype=wp.vec3)  # (B,)
    cut: wp.vec3  # (z_cut, side, reach)


@wp.func
def _rim_pulls(b: int, c: int, j: int, rule: RimRule, rim_point: wp.array3d(dtype=wp.vec3)) -> bool:
    """Whether rim point ``j`` gets a rim -> image pair. Not where the image shows parts the
    (partial) model lacks (``unmodelled[b, c]``, set by the contour clipping), the rim point
    lies beyond or near the model's cut plane (``cut`` = (z_cut, side, reach): model-frame
    height ``side * (z - z_cut) < reach``) and its pixel at least ``inside_px`` inside the
    image silhouette: a hand against the thigh the model does not have has a model rim there
    but no image contour, and its pull would go to whichever contour is nearest. Far from
    the cut (legs crossing, an arm before the chest) the pull stays."""
    inside_px = rule.inside_px
    if rule.unmodelled[b, c] == 0 or inside_px <= 0:
        return True
    R = rule.M_R[b]
    up = wp.vec3(R[0, 2], R[1, 2], R[2, 2])
    cut = rule.cut
    if cut[1] * (wp.dot(rim_point[b, c, j] - rule.M_t[b], up) - cut[0]) >= cut[2]:
        return True
    img_mask = rule.mask
    H = img_mask.shape[2]
    W = img_mask.shape[3]
    uv = rule.uv[b, c, j]
    x = int(wp.round(uv[0]))
    y = int(wp.round(uv[1]))
    if x - inside_px < 0 or x + inside_px >= W or y - inside_px < 0 or y + inside_px >= H:
        return True
    z = wp.uint8(0)
    if (img_mask[b, c, y, x] == z or img_mask[b, c, y, x - inside_px] == z or img_mask[b, c, y, x + inside_px] == z
            or img_mask[b, c, y - inside_px, x] == z or img_mask[b, c, y + inside_px, x] == z):
        return True
    return False


# partners per chunk of the pruned search (match_pairs): rim points in the Z-order of their
# pixels (rim_order), image points along the contour
RIM_CHUNK = wp.constant(8)
LINE_CHUNK = wp.constant(16)
# rim chunks per super-chunk: the image -> rim search bounds these first (match_pairs)
RIM_SUPER = wp.constant(8)
# relative slack of the chunks' lower bounds, far above float32 rounding (~1e-6 relative)
BOUND_SLACK = wp.constant(1.0e-4)
# match_pairs' rim -> image search keeps the first rays' distances of this many line chunks
# (the default image capacity's 600 points are 38 chunks of LINE_CHUNK)
FIRST_KEPT = wp.constant(64)
_first_rays = wp.types.vector(length=int(FIRST_KEPT), dtype=wp.float32)


@wp.func
def _spread_bits(x: int) -> int:
    """The 10 low bits of ``x`` at the even bit positions (Morton code)."""
    x = x & 0x3FF
    x = (x | (x << 8)) & 0x00FF00FF
    x = (x | (x << 4)) & 0x0F0F0F0F
    x = (x | (x << 2)) & 0x33333333
    x = (x | (x << 1)) & 0x55555555
    return x


@wp.kernel
def rim_order(
    rim_uv: wp.array3d(dtype=wp.vec2),  # (B, C, NR) pixels of the rim points
    rim_count: wp.array2d(dtype=wp.int32),  # (B, C)
    # scratch
    keys: wp.array3d(dtype=wp.int32),  # (B, C, NR)
    tmp: wp.array3d(dtype=wp.int32),  # (B, C, NR)
    counts: wp.array3d(dtype=wp.int32),  # (B, C, 128)
    # outputs
    order: wp.array3d(dtype=wp.int32),  # (B, C, NR) rim indices in Z-order of their pixels
):
    """The rim points' indices sorted by the Morton code of their pixel (2-pixel cells,
    coordinates clamped to 2048 pixels), for :func:`match_bounds`' rim chunks: in the rim's
    own row-major order consecutive points hold both edges of a few rows (a chunk radius of
    ~20 cm on the tracker's frames), in Z-order they are neighbours (~2-7 cm). A stable
    least-significant-digit radix sort, 3 passes of 7 bits, so the order is deterministic.
    One thread per (problem, camera): ~3 x (128 + 2 NR) steps."""
    b, c = wp.tid()
    nr = rim_count[b, c]
    for j in range(nr):
        uv = rim_uv[b, c, j]
        x = wp.clamp(int(uv[0] * 0.5), 0, 1023)
        y = wp.clamp(int(uv[1] * 0.5), 0, 1023)
        keys[b, c, j] = _spread_bits(x) | (_spread_bits(y) << 1)
        order[b, c, j] = j
    for pass_ in range(3):
        shift = 7 * pass_
        for k in range(128):
            counts[b, c, k] = 0
        for s in range(nr):
            counts[b, c, (keys[b, c, order[b, c, s]] >> shift) & 127] += 1
        total = int(0)
        for k in range(128):
            n_k = counts[b, c, k]
            counts[b, c, k] = total
            total += n_k
        for s in range(nr):
            j = order[b, c, s]
            digit = (keys[b, c, j] >> shift) & 127
            tmp[b, c, counts[b, c, digit]] = j
            counts[b, c, digit] += 1
        for s in range(nr):
            order[b, c, s] = tmp[b, c, s]


@wp.func
def _rim_ball(rim_point: wp.array3d(dtype=wp.vec3), order: wp.array3d(dtype=wp.int32), b: int, c: int, j0: int,
              j1: int) -> wp.vec4:
    """The centroid of the rim points ``order[b, c, j0:j1]`` and their largest distance from
    it, widened by ``BOUND_SLACK`` of itself and of the centroid's magnitude: (centre, radius)."""
    s = wp.vec3(0.0)
    for q in range(j0, j1):
        s += rim_point[b, c, order[b, c, q]]
    ctr = s / float(j1 - j0)
    r = float(0.0)
    for q in range(j0, j1):
        r = wp.max(r, wp.length(rim_point[b, c, order[b, c, q]] - ctr))
    return wp.vec4(ctr[0], ctr[1], ctr[2], r * (1.0 + BOUND_SLACK) + BOUND_SLACK * wp.length(ctr))


@wp.kernel
def match_bounds(
    img_n: wp.array3d(dtype=wp.vec3),  # (B, C, NI)
    img_m: wp.array3d(dtype=wp.vec3),  # (B, C, NI)
    img_count: wp.array2d(dtype=wp.int32),  # (B, C)
    rim_point: wp.array3d(dtype=wp.vec3),  # (B, C, NR)
    rim_count: wp.array2d(dtype=wp.int32),  # (B, C)
    order: wp.array3d(dtype=wp.int32),  # (B, C, NR) from rim_order
    center: wp.array(dtype=wp.vec3),  # (C,) camera centres, world
    # outputs
    rim_centre: wp.array3d(dtype=wp.vec3),  # (B, C, ceil(NR / RIM_CHUNK))
    rim_radius: wp.array3d(dtype=wp.float32),  # (B, C, ceil(NR / RIM_CHUNK))
    line_spread: wp.array3d(dtype=wp.vec2),  # (B, C, ceil(NI / LINE_CHUNK))
    super_centre: wp.array3d(dtype=wp.vec3),  # (B, C, ceil(NR / (RIM_CHUNK RIM_SUPER)))
    super_radius: wp.array3d(dtype=wp.float32),  # (B, C, ceil(NR / (RIM_CHUNK RIM_SUPER)))
):
    """Bounds of the chunks of partners for :func:`match_pairs`. A rim chunk (``RIM_CHUNK``
    consecutive rim points of ``order``): its centroid and its radius (the largest distance
    of a point from the centroid); a rim super-chunk (``RIM_SUPER`` consecutive chunks) the
    same over its points. A line chunk (``LINE_CHUNK`` consecutive image rays
    (n_i, m_i), first ray i0): ``(a, b)`` with a = max |n_i - n_i0| and
    b = max |c x (n_i - n_i0) - (m_i - m_i0)| for the camera centre c (~0: every ray's moment
    is c x n). Each is widened by ``BOUND_SLACK`` of itself and of the magnitudes its float32
    rounding scales with (|centroid|, |m_i0|). One thread per (problem, camera, chunk)."""
    b, c, k = wp.tid()
    if k < rim_centre.shape[2]:
        j0 = k * RIM_CHUNK
        j1 = wp.min(j0 + RIM_CHUNK, rim_count[b, c])
        if j0 < j1:
            ball = _rim_ball(rim_point, order, b, c, j0, j1)
            rim_centre[b, c, k] = wp.vec3(ball[0], ball[1], ball[2])
            rim_radius[b, c, k] = ball[3]
    if k < super_centre.shape[2]:
        j0 = k * RIM_CHUNK * RIM_SUPER
        j1 = wp.min(j0 + RIM_CHUNK * RIM_SUPER, rim_count[b, c])
        if j0 < j1:
            ball = _rim_ball(rim_point, order, b, c, j0, j1)
            super_centre[b, c, k] = wp.vec3(ball[0], ball[1], ball[2])
            super_radius[b, c, k] = ball[3]
    if k < line_spread.shape[2]:
        i0 = k * LINE_CHUNK
        i1 = wp.min(i0 + LINE_CHUNK, img_count[b, c])
        if i0 < i1:
            n0 = img_n[b, c, i0]
            m0 = img_m[b, c, i0]
            cc = center[c]
            sa = float(0.0)
            sb = float(0.0)
            for i in range(i0 + 1, i1):
                dn = img_n[b, c, i] - n0
                sa = wp.max(sa, wp.length(dn))
                sb = wp.max(sb, wp.length(wp.cross(cc, dn) - (img_m[b, c, i] - m0)))
            line_spread[b, c, k] = wp.vec2(sa * (1.0 + BOUND_SLACK),
                                           sb * (1.0 + BOUND_SLACK) + BOUND_SLACK * wp.length(m0))


@wp.kernel
def match_pairs(
    img_n: wp.array3d(dtype=wp.vec3),  # (B, C, NI)
    img_m: wp.array3d(dtype=wp.vec3),  # (B, C, NI)
    img_count: wp.array2d(dtype=wp.int32),  # (B, C)
    rim_point: wp.array3d(dtype=wp.vec3),  # (B, C, NR) 3D rim points, world, current pose
    rim_count: wp.array2d(dtype=wp.int32),  # (B, C)
    R: wp.array(dtype=wp.mat33),  # (C,)
    t: wp.array(dtype=wp.vec3),  # (C,)
    focal: wp.array(dtype=wp.float32),  # (C,) mean focal length, pixels
    center: wp.array(dtype=wp.vec3),  # (C,) camera centres, world
    order: wp.array3d(dtype=wp.int32),  # (B, C, NR) the rim chunks' points (rim_order)
    rim_centre: wp.array3d(dtype=wp.vec3),  # (B, C, NR / RIM_CHUNK) from match_bounds
    rim_radius: wp.array3d(dtype=wp.float32),  # (B, C, NR / RIM_CHUNK) from match_bounds
    line_spread: wp.array3d(dtype=wp.vec2),  # (B, C, NI / LINE_CHUNK) from match_bounds
    super_centre: wp.array3d(dtype=wp.vec3),  # (B, C, NR / (RIM_CHUNK RIM_SUPER)) from match_bounds
    super_radius: wp.array3d(dtype=wp.float32),  # (B, C, NR / (RIM_CHUNK RIM_SUPER)) from match_bounds
    two_sided: int,  # 1: also rim -> image pairs
    rule: RimRule,  # which rim points get a rim -> image pair (_rim_pulls)
    # outputs
    pair_rim: wp.array3d(dtype=wp.int32),  # (B, C, NI + NR) rim index, -1 = no pair
    pair_n: wp.array3d(dtype=wp.vec3),  # (B, C, NI + NR)
    pair_m: wp.array3d(dtype=wp.vec3),  # (B, C, NI + NR)
    pair_dist: wp.array3d(dtype=wp.float32),  # (B, C, NI + NR) distance in pixels
    hist: wp.array3d(dtype=wp.int32),  # (B, C, HIST_BINS) histogram of pair_dist (accumulated)
):
    """Nearest-neighbour pairs by point-line distance (3.4): the partner of least squared
    distance ``||X x n - m||^2`` (``wp.length`` takes a double-precision square root per
    pair on the CPU backend), the first of equals, exactly as a search over every partner
    finds it (:func:`match_partial`). One thread per (problem, camera, pair slot).

    The search skips chunks of partners that cannot hold a nearer one (``match_bounds``):
    the distance is 1-Lipschitz in X, so no rim point of a chunk is nearer to a ray than its
    centroid's distance less its radius; and for a point X and rays i of a chunk,
    ``|X x n_i - m_i| >= |X x n_i0 - m_i0| - |X - c| a - b``. It first takes a first
    nearest distance (image -> rim: from the first points of the chunks of the super-chunk
    whose centroid is nearest; rim -> image: from every chunk's first ray), then searches each
    chunk (image -> rim: of each super-chunk) whose bound (less a slack far above rounding)
    is below the nearest distance so far, comparing squares (no root per chunk) and ranking
    by (distance, index) so that the order of the search does not matter."""
    b, c, p = wp.tid()
    ni = img_n.shape[2]
    nr_count = rim_count[b, c]
    ni_count = img_count[b, c]
    best = int(-1)
    best_d = float(1.0e30)
    n = wp.vec3(0.0)
    m = wp.vec3(0.0)
    if p < ni:
        if p < ni_count:
            n = img_n[b, c, p]
            m = img_m[b, c, p]
            slack = BOUND_SLACK * wp.length(m)
            n_chunks = (nr_count + RIM_CHUNK - 1) // RIM_CHUNK
            n_super = (n_chunks + RIM_SUPER - 1) // RIM_SUPER
            # a first nearest distance from the first points of the chunks of the super-chunk
            # whose centroid is nearest
            near_s = int(0)
            near_d = float(1.0e30)
            for s in range(n_super):
                d = wp.length_sq(wp.cross(super_centre[b, c, s], n) - m)
                if d < near_d:
                    near_d = d
                    near_s = s
            for k in range(near_s * RIM_SUPER, wp.min(near_s * RIM_SUPER + RIM_SUPER, n_chunks)):
                j = order[b, c, k * RIM_CHUNK]
                d = wp.length_sq(wp.cross(rim_point[b, c, j], n) - m)
                if d < best_d or (d == best_d and j < best):
                    best_d = d
                    best = j
            # ... and the previous contour point's partner, a few pixels away along the
            # contour: on the CPU backend its thread has just run (a launch's threads run in
            # order), so its pair is this search's and usually near this point's nearest; on
            # CUDA it may be an older search's, an index like any other (any candidate only
            # tightens the bounds: the result is the same)
            if p > 0:
                jp = pair_rim[b, c, p - 1]
                if jp >= 0 and jp < nr_count:
                    d = wp.length_sq(wp.cross(rim_point[b, c, jp], n) - m)
                    if d < best_d or (d == best_d and jp < best):
                        best_d = d
                        best = jp
            best_dist = wp.sqrt(best_d)
            for s in range(n_super):
                # a super-chunk, then a chunk, is skipped when |c x n - m| > its radius +
                # slack + the nearest distance so far (squared: no root)
                reach = super_radius[b, c, s] + slack + best_dist
                if wp.length_sq(wp.cross(super_centre[b, c, s], n) - m) > reach * reach:
                    continue
                for k in range(s * RIM_SUPER, wp.min(s * RIM_SUPER + RIM_SUPER, n_chunks)):
                    reach = rim_radius[b, c, k] + slack + best_dist
                    if wp.length_sq(wp.cross(rim_centre[b, c, k], n) - m) > reach * reach:
                        continue
                    # from the chunk's first point: only the nearest super-chunk's were tried
                    # a loop of the chunk's constant length, which the compiler unrolls (the
                    # last chunk's slots past the count skipped; the comparisons in order)
                    for qq in range(RIM_CHUNK):
                        q = k * RIM_CHUNK + qq
                        if q < nr_count:
                            j = order[b, c, q]
                            d = wp.length_sq(wp.cross(rim_point[b, c, j], n) - m)
                            if d < best_d or (d == best_d and j < best):
                                best_d = d
                                best = j
                                best_dist = wp.sqrt(best_d)
    else:
        j = p - ni
        if two_sided != 0 and j < nr_count and _rim_pulls(b, c, j, rule, rim_point):
            X = rim_point[b, c, j]
            far = wp.length(X - center[c])
            slack = BOUND_SLACK * wp.length(X)
            n_chunks = (ni_count + LINE_CHUNK - 1) // LINE_CHUNK
            best_k = int(-1)
            # a first nearest distance from each chunk's first ray; those distances kept for
            # the chunks' bounds below (the first FIRST_KEPT; a larger capacity's others are
            # made again)
            firsts = _first_rays()
            for k in range(n_chunks):
                i = k * LINE_CHUNK
                d = wp.length_sq(wp.cross(X, img_n[b, c, i]) - img_m[b, c, i])
                if k < FIRST_KEPT:
                    firsts[k] = d
                if d < best_d or (d == best_d and i < best_k):
                    best_d = d
                    best_k = i
            best_dist = wp.sqrt(best_d)
            for k in range(n_chunks):
                i0 = k * LINE_CHUNK
                ab = line_spread[b, c, k]
                reach = far * ab[0] + ab[1] + slack + best_dist
                d0 = float(0.0)
                if k < FIRST_KEPT:
                    d0 = firsts[k]
                else:
                    d0 = wp.length_sq(wp.cross(X, img_n[b, c, i0]) - img_m[b, c, i0])
                if d0 > reach * reach:
                    continue
                for ii in range(1, LINE_CHUNK):  # unrolled as above
                    i = i0 + ii
                    if i < ni_count:
                        d = wp.length_sq(wp.cross(X, img_n[b, c, i]) - img_m[b, c, i])
                        if d < best_d or (d == best_d and i < best_k):
                            best_d = d
                            best_k = i
                            best_dist = wp.sqrt(best_d)
            if best_k >= 0:
                best = j
                n = img_n[b, c, best_k]
                m = img_m[b, c, best_k]
    if best < 0:
        pair_rim[b, c, p] = -1
        pair_dist[b, c, p] = 0.0
        pair_n[b, c, p] = wp.vec3(0.0)
        pair_m[b, c, p] = wp.vec3(0.0)
        return
    X = rim_point[b, c, best]
    z = (R[c] @ X + t[c])[2]
    d_px = wp.sqrt(best_d) * focal[c] / wp.max(z, 1.0e-3)
    pair_rim[b, c, p] = best
    pair_n[b, c, p] = n
    pair_m[b, c, p] = m
    pair_dist[b, c, p] = d_px
    wp.atomic_add(hist, b, c, _hist_bin(d_px), 1)


# key of an empty slot of match_partial
NO_KEY = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))


@wp.kernel
def match_partial(
    img_n: wp.array3d(dtype=wp.vec3),  # (B, C, NI)
    img_m: wp.array3d(dtype=wp.vec3),  # (B, C, NI)
    img_count: wp.array2d(dtype=wp.int32),  # (B, C)
    rim_point: wp.array3d(dtype=wp.vec3),  # (B, C, NR)
    rim_count: wp.array2d(dtype=wp.int32),  # (B, C)
    two_sided: int,
    rule: RimRule,  # as match_pairs
    chunk: int,  # partners per thread
    # outputs
    keys: wp.array3d(dtype=wp.uint64),  # (B, C, NI + NR) squared-distance bits << 32 | partner; NO_KEY cleared
):
    """``match_pairs`` split over the partners: one thread per (problem, camera, pair slot,
    chunk of ``chunk`` partners) finds the nearest in its chunk and merges it by an atomic
    minimum of (squared distance, index), so the pair is the one the single loop finds
    (nearest by the same squared distance, then first). The GPU path: ``match_pairs`` gives
    ~8,000 threads 600-1,500 serial steps."""
    b, c, p, k = wp.tid()
    ni = img_n.shape[2]
    lo = k * chunk
    best = int(-1)
    best_d = float(1.0e30)
    if p < ni:
        if p >= img_count[b, c]:
            return
        hi = wp.min(lo + chunk, rim_count[b, c])
        n = img_n[b, c, p]
        m = img_m[b, c, p]
        for j in range(lo, hi):
            d = wp.length_sq(wp.cross(rim_point[b, c, j], n) - m)
            if d < best_d:
                best_d = d
                best = j
    else:
        j = p - ni
        if two_sided == 0 or j >= rim_count[b, c]:
            return
        if not _rim_pulls(b, c, j, rule, rim_point):
            return
        hi = wp.min(lo + chunk, img_count[b, c])
        X = rim_point[b, c, j]
        for q in range(lo, hi):
            d = wp.length_sq(wp.cross(X, img_n[b, c, q]) - img_m[b, c, q])
            if d < best_d:
                best_d = d
                best = q
    if best >= 0:
        wp.atomic_min(keys, b, c, p, (wp.uint64(float_bits(best_d)) << wp.uint64(32)) | wp.uint64(best))


@wp.kernel
def match_finish(
    keys: wp.array3d(dtype=wp.uint64),  # (B, C, NI + NR) from match_partial
    img_n: wp.array3d(dtype=wp.vec3),  # (B, C, NI)
    img_m: wp.array3d(dtype=wp.vec3),  # (B, C, NI)
    rim_point: wp.array3d(dtype=wp.vec3),  # (B, C, NR)
    R: wp.array(dtype=wp.mat33),  # (C,)
    t: wp.array(dtype=wp.vec3),  # (C,)
    focal: wp.array(dtype=wp.float32),  # (C,)
    # outputs: as match_pairs
    pair_rim: wp.array3d(dtype=wp.int32),
    pair_n: wp.array3d(dtype=wp.vec3),
    pair_m: wp.array3d(dtype=wp.vec3),
    pair_dist: wp.array3d(dtype=wp.float32),
    hist: wp.array3d(dtype=wp.int32),
):
    """The pairs of ``match_partial``'s keys, written as ``match_pairs`` writes them. One
    thread per (problem, camera, pair slot). Each key read is put back to ``NO_KEY``, so
    the next search starts from empty keys without a clearing launch (~5 us an ICP
    iteration on an H200, bench/NOTES.md section 53)."""
    b, c, p = wp.tid()
    ni = img_n.shape[2]
    key = keys[b, c, p]
    if key == NO_KEY:
        pair_rim[b, c, p] = -1
        pair_dist[b, c, p] = 0.0
        pair_n[b, c, p] = wp.vec3(0.0)
        pair_m[b, c, p] = wp.vec3(0.0)
        return
    keys[b, c, p] = NO_KEY
    idx = int(key & wp.uint64(0xFFFFFFFF))
    best_d = bits_float(wp.uint32(key >> wp.uint64(32)))
    best = idx
    q = p
    if p >= ni:
        best = p - ni
        q = idx
    X = rim_point[b, c, best]
    z = (R[c] @ X + t[c])[2]
    d_px = wp.sqrt(best_d) * focal[c] / wp.max(z, 1.0e-3)
    pair_rim[b, c, p] = best
    pair_n[b, c, p] = img_n[b, c, q]
    pair_m[b, c, p] = img_m[b, c, q]
    pair_dist[b, c, p] = d_px
    wp.atomic_add(hist, b, c, _hist_bin(d_px), 1)


@wp.kernel
def pair_thresholds(
    hist: wp.array3d(dtype=wp.int32),  # (B, C, HIST_BINS)
    k_median: float,  # reject pairs farther than k * median ...
    floor_px: float,  # ... but never closer than this (DESIGN section 3: fast limbs)
    # outputs
    threshold: wp.array2d(dtype=wp.float32),  # (B, C) pixels
    n_pairs: wp.array2d(dtype=wp.int32),  # (B, C) pairs with a partner
):
    """Outlier threshold from the median pair distance. One thread per (problem, camera).
    (Four running sums for the total measured no faster on an H100, bench/NOTES.md section 51.)
    The histogram is emptied after it is read, for the next iteration's pairs (no memset
    an iteration; ``ChainSolver`` keeps track of it)."""
    b, c = wp.tid()
    total = int(0)
    for i in range(HIST_BINS):
        total += hist[b, c, i]
    n_pairs[b, c] = total
    half = (total + 1) / 2
    acc = int(0)
    med = float(0.0)
    for i in range(HIST_BINS):
        acc += hist[b, c, i]
        if acc >= half and half > 0:
            med = _bin_value(i)
            break
    threshold[b, c] = wp.max(k_median * med, floor_px)
    for i in range(HIST_BINS):
        hist[b, c, i] = 0


@wp.kernel
def silhouette_overlap(
    image_mask: wp.array4d(dtype=wp.uint8),  # (Bi, C, H, W) image silhouette, 0 / nonzero; Bi = B or 1
    face_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W) model node buffer, -1 background
    parts: int,  # threads a row (the launch's last dimension), each a share of its columns
    # outputs
    counts: wp.array3d(dtype=wp.int32),  # (B, C, 3): [intersection, union, image area] (accumulated)
):
    """Overlap of the image and model silhouettes, for camera plausibility and hypothesis
    scores. One thread per (problem, camera, pixel row, part of the row): rows keep atomics
    few; CUDA splits a row into parts (a thread walking a 656-pixel row was 90 us a launch on
    an H100, bench/NOTES.md section 51), the CPU takes a row a thread. With one image mask
    (Bi = 1) every problem (a pose hypothesis) is scored against it."""
    b, c, y, part = wp.tid()
    bi = b % image_mask.shape[0]
    inter = int(0)
    union = int(0)
    area = int(0)
    W = image_mask.shape[3]
    for x in range(part, W, parts):
        a = image_mask[bi, c, y, x] != wp.uint8(0)
        m = face_id[b, c, y, x] >= 0
        if a and m:
            inter += 1
        if a or m:
            union += 1
        if a:
            area += 1
    if union > 0:
        wp.atomic_add(counts, b, c, 0, inter)
        wp.atomic_add(counts, b, c, 1, union)
        wp.atomic_add(counts, b, c, 2, area)


# --- a partial model's contour clipping (Tracker._clip_levels) ---------------------------
@wp.kernel
def faces_beyond_cut(
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) posed vertices, world
    faces: wp.array(dtype=wp.vec3i),  # (F,)
    M_R: wp.array(dtype=wp.mat33),  # (B,) root rotation
    M_t: wp.array(dtype=wp.vec3),  # (B,) root translation
    z_cut: float,  # model-frame height of the cut plane
    side: float,  # +1: the model lies above the cut, -1: below
    margin: float,  # metres beyond the cut that still count as modelled
    # outputs
    beyond: wp.array2d(dtype=wp.uint8),  # (B, F) 1: the face's centroid lies beyond the cut
):
    """Faces of the posed model beyond its own cut plane (a hand hanging below the waist of
    ``upper_torso``). One thread per (problem, face)."""
    b, f = wp.tid()
    R = M_R[b]
    up = wp.vec3(R[0, 2], R[1, 2], R[2, 2])  # the model's vertical axis, world
    fc = faces[f]
    t = M_t[b]
    z = (wp.dot(vertices[b, fc[0]] - t, up) + wp.dot(vertices[b, fc[1]] - t, up)
         + wp.dot(vertices[b, fc[2]] - t, up)) / 3.0
    beyond[b, f] = wp.uint8(0)
    if side * (z - z_cut) < -margin:
        beyond[b, f] = wp.uint8(1)


@wp.kernel
def clip_to_cut(
    pts: wp.array4d(dtype=wp.vec2),  # (L, B, C, NI) image-contour points of every level
    count: wp.array3d(dtype=wp.int32),  # (L, B, C)
    K: wp.array(dtype=wp.mat33),  # (C,)
    dist: wp.array2d(dtype=wp.float32),  # (C, 5)
    R: wp.array(dtype=wp.mat33),  # (C,)
    center: wp.array(dtype=wp.vec3),  # (C,) camera centres, world
    M_R: wp.array(dtype=wp.mat33),  # (B,) root rotation of the pose clipped for
    M_t: wp.array(dtype=wp.vec3),  # (B,)
    z_cut: float,
    side: float,
    margin: float,  # a point is kept when its ray passes the body axis at most this far beyond the cut
    absent_depth: float,  # ... points passing farther than this are counted as "far"
    face_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W) node buffer of that pose
    beyond: wp.array2d(dtype=wp.uint8),  # (B, F) from faces_beyond_cut
    keep_px: int,  # ... and kept within this many pixels of a modelled face beyond the cut
    # outputs
    keep: wp.array4d(dtype=wp.int32),  # (L, B, C, NI) 1: keep the point
    n_far: wp.array2d(dtype=wp.int32),  # (B, C) far points over every level (accumulated)
):
    """Which image-contour points a partial model explains: the ray of the point, in the
    model frame, passes the body's vertical axis (closest approach in the horizontal plane)
    at a height on the modelled side of the cut, or the point lies within ``keep_px`` (a
    disc) of the projection of a modelled face beyond the cut. One thread per (level,
    problem, camera, point)."""
    l, b, c, i = wp.tid()
    keep[l, b, c, i] = 0
    if i >= count[l, b, c]:
        return
    p = pts[l, b, c, i]
    n = pixel_ray_n(p[0], p[1], K, dist, R, c)
    Rt = wp.transpose(M_R[b])
    o = Rt @ (center[c] - M_t[b])  # camera centre, model frame
    d = Rt @ n
    dxy = wp.max(d[0] * d[0] + d[1] * d[1], 1.0e-12)
    s = -(d[0] * o[0] + d[1] * o[1]) / dxy
    h = side * (o[2] + s * d[2] - z_cut)
    if h < -absent_depth:
        wp.atomic_add(n_far, b, c, 1)
    if h >= -margin:
        keep[l, b, c, i] = 1
        return
    if keep_px <= 0:
        return
    H = face_id.shape[2]
    W = face_id.shape[3]
    qx = wp.clamp(int(wp.round(p[0])), 0, W - 1)
    qy = wp.clamp(int(wp.round(p[1])), 0, H - 1)
    for dy in range(-keep_px, keep_px + 1):
        for dx in range(-keep_px, keep_px + 1):
            x = qx + dx
            y = qy + dy
            if dx * dx + dy * dy <= keep_px * keep_px and x >= 0 and x < W and y >= 0 and y < H:
                f = face_id[b, c, y, x]
                if f >= 0:
                    if beyond[b, f] != wp.uint8(0):
                        keep[l, b, c, i] = 1
                        return


@wp.kernel
def compact_clipped(
    keep: wp.array4d(dtype=wp.int32),  # (L, B, C, NI) from clip_to_cut
    n_far: wp.array2d(dtype=wp.int32),  # (B, C)
    absent_share: float,  # a camera with at most this share of far points keeps everything
    # in / out
    pts: wp.array4d(dtype=wp.vec2),  # (L, B, C, NI)
    count: wp.array3d(dtype=wp.int32),  # (L, B, C)
    unmodelled: wp.array2d(dtype=wp.int32),  # (B, C) 1: clipped (the image shows unmodelled parts)
):
    """Drops the points ``clip_to_cut`` rejected, in order, unless the camera's image shows
    (almost) nothing far beyond the cut (a partial render, a person behind a desk). One
    thread per (level, problem, camera)."""
    l, b, c = wp.tid()
    total = int(0)
    for k in range(count.shape[0]):
        total += count[k, b, c]
    if float(n_far[b, c]) <= absent_share * float(total):
        if l == 0:
            unmodelled[b, c] = 0
        return
    if l == 0:
        unmodelled[b, c] = 1
    w = int(0)
    for i in range(count[l, b, c]):
        if keep[l, b, c, i] != 0:
            pts[l, b, c, w] = pts[l, b, c, i]
            w += 1
    count[l, b, c] = w
