"""Silhouette boundaries: the model's 3D rim (paper 3.1.5) and image-contour pixels.

A boundary pixel is a foreground pixel (mask != 0) with at least one background 4-neighbour;
pixels outside the image count as background, so every contour is closed.

Boundary pixels are written into fixed-capacity buffers (cap per camera) in row-major order
with a device-side count, without a host round trip. The image is cut into runs of ``RUN``
pixels of one row, so that every stage is parallel over (batch, camera, row, run):

1. ``count_boundary_runs`` — boundary pixels per run, and which of the run's pixels they are.
2. An exclusive prefix sum over all runs of all cameras (``wp.utils.array_scan`` on the CPU;
   on CUDA each camera's own, ``scan_camera_runs``, which allocates nothing).
3. ``finish_boundary_scan`` — one thread per (batch, camera): the camera's base offset, its
   total, and a stride ``s = ceil(total / cap)`` (1 when everything fits). The ranks are cut
   into blocks of s (the last one may be shorter) and block k keeps one pixel, at slot k: the
   one at offset ``block_pick(k) % len`` within it, a fixed hash of k (``keep_slot``); so
   ``count = ceil(total / s) <= cap``. Not the block's first pixel: a row crossed by one limb
   holds two boundary pixels (its left and right edge) and by two limbs four, so with s = 2
   the first pixel of every block was the left edge of every span and the right edges went
   unsampled (measured on a walking body: 139 left-edge and 610 right-edge rim points kept of
   748 each), which biased the pose by millimetres.
4. ``write_boundary`` (image silhouettes: pixel positions; walking each run from its offset)
   or ``write_rim`` (model silhouette: pixel positions, the 3D surface point, its node and
   segment; visiting the boundary pixels that ``count_boundary_runs`` marked in each run's
   bits).

Row-major order makes the result deterministic (the same on CPU, CUDA and the NumPy
reference). Pixel positions are (u, v) = (col, row), the pixel centre in ``Camera``'s
convention.

The rim point of a pixel is the barycentric blend of the posed vertices of the face seen there
(DESIGN section 2), not its snapped node; its segment is ``vertex_segment`` of the pixel's node
(the face vertex nearest to that point), so a face that straddles two segments is split where
its nodes are.
"""

import warp as wp

from .raster import face_sample, nearest_corner

# forward launches only (nothing differentiates through these kernels): no adjoint code
# to compile, about half of a cold compile
wp.set_module_options({"enable_backward": False})

# pixels of one row handled by one thread
RUN = wp.constant(32)
# Knuth's multiplicative hash constant of block_pick (mocap.render.kept_ranks uses it too)
PICK_MULTIPLIER = wp.constant(wp.uint32(2654435761))  # unsigned: it does not fit an int32


@wp.func
def block_pick(k: int) -> int:
    """A fixed hash of block index k (Knuth's multiplicative hash, the high 16 bits)."""
    return int((wp.uint32(k) * PICK_MULTIPLIER) >> wp.uint32(16))


@wp.func
def keep_slot(rank: int, total: int, s: int) -> int:
    """The slot of the boundary pixel of row-major rank ``rank`` (of ``total``, stride ``s``)
    when the subsample keeps it, else -1 (module docstring)."""
    k = rank / s
    n = wp.min(s, total - k * s)
    if rank - k * s == block_pick(k) % n:
        return k
    return -1


@wp.func
def is_boundary(mask: wp.array4d(dtype=wp.uint8), batch: int, cam: int, row: int, col: int) -> bool:
    if mask[batch, cam, row, col] == wp.uint8(0):
        return False
    height = mask.shape[2]
    width = mask.shape[3]
    if row == 0 or col == 0 or row == height - 1 or col == width - 1:
        return True
    if mask[batch, cam, row - 1, col] == wp.uint8(0):
        return True
    if mask[batch, cam, row + 1, col] == wp.uint8(0):
        return True
    if mask[batch, cam, row, col - 1] == wp.uint8(0):
        return True
    if mask[batch, cam, row, col + 1] == wp.uint8(0):
        return True
    return False


@wp.kernel
def count_boundary_runs(
    mask: wp.array4d(dtype=wp.uint8),  # (B, C, H, W) foreground where != 0
    bounds: wp.array3d(dtype=wp.int32),  # (B, C, >= 4) rows [0, 1], columns [2, 3] holding all foreground
    use_bounds: int,  # 1: runs outside that box have no boundary pixel (kernels.raster.model_bounds)
    per: int,  # runs per thread: 1 on CUDA; a whole row on the CPU backend
    # outputs
    run_count: wp.array4d(dtype=wp.int32),  # (B, C, H, R) boundary pixels per run, R = ceil(W / RUN)
    run_bits: wp.array4d(dtype=wp.uint32),  # (B, C, H, R) bit k: the run's pixel k is a boundary pixel
):
    """One thread per (batch, camera, row, ``per`` runs). The CPU backend runs the grid on one
    thread, where a thread's dispatch costs about as much as a run outside the model's box:
    there a thread takes a whole row. ``run_bits`` lets ``write_rim`` visit a run's boundary
    pixels without testing its pixels again."""
    batch, cam, row, t = wp.tid()
    r1 = wp.min(t * per + per, run_count.shape[3])
    for run in range(t * per, r1):
        n = int(0)
        bits = wp.uint32(0)
        col0 = run * RUN
        start = col0
        col1 = wp.min(col0 + RUN, mask.shape[3])
        if use_bounds != 0:
            if row < bounds[batch, cam, 0] or row > bounds[batch, cam, 1]:
                col1 = col0
            col0 = wp.max(col0, bounds[batch, cam, 2])
            col1 = wp.min(col1, bounds[batch, cam, 3] + 1)
        for col in range(col0, col1):
            if is_boundary(mask, batch, cam, row, col):
                n += 1
                bits = bits | (wp.uint32(1) << wp.uint32(col - start))
        run_count[batch, cam, row, run] = n
        run_bits[batch, cam, row, run] = bits


# runs one step of scan_camera_runs scans (its tile), and the threads of its block
SCAN_CHUNK = 4096
SCAN_BLOCK = 1024


@wp.kernel
def scan_camera_runs(
    run_count: wp.array2d(dtype=wp.int32),  # (B * C, H * R) from count_boundary_runs, a view a row
    # outputs
    run_offset: wp.array2d(dtype=wp.int32),  # (B * C, H * R) each view's exclusive scan
):
    """One block per (batch, camera) view, launched by ``wp.launch_tiled``: the view's runs
    in row-major order in tiles of SCAN_CHUNK, each tile's exclusive scan plus the runs
    before it. The result is each camera's own exclusive scan (its first run at 0), which
    is all that ``finish_boundary_scan`` and the writers use, and it allocates nothing (CUB's
    scan, ``wp.utils.array_scan``, allocates scratch at each call, which the ICP's stop-rule
    loop, a conditional graph node, may not). It replaces a thread per row summing the rows
    before it and walking its runs (37 us for two launches on an H100, bench/NOTES.md
    section 51)."""
    view = wp.tid()
    n = run_count.shape[1]
    carry = int(0)
    for c0 in range(0, n, SCAN_CHUNK):
        t = wp.tile_load(run_count[view], shape=SCAN_CHUNK, offset=c0)
        ex = wp.tile_scan_exclusive(t) + wp.tile_ones(shape=SCAN_CHUNK, dtype=wp.int32) * carry
        wp.tile_store(run_offset[view], ex, offset=c0)
        carry += wp.tile_sum(t)[0]


@wp.kernel
def finish_boundary_scan(
    run_count: wp.array4d(dtype=wp.int32),  # (B, C, H, R)
    run_offset: wp.array4d(dtype=wp.int32),  # (B, C, H, R) exclusive scan over all runs, flattened
    capacity: int,  # slots per camera in the output buffer
    # outputs
    base: wp.array2d(dtype=wp.int32),  # (B, C) run_offset of the camera's first run
    total: wp.array2d(dtype=wp.int32),  # (B, C) boundary pixels in the whole image
    stride: wp.array2d(dtype=wp.int32),  # (B, C) keep every stride-th pixel
    count: wp.array2d(dtype=wp.int32),  # (B, C) pixels written, <= capacity
):
    """One thread per (batch, camera)."""
    batch, cam = wp.tid()
    last_row = run_count.shape[2] - 1
    last_run = run_count.shape[3] - 1
    b0 = run_offset[batch, cam, 0, 0]
    n = run_offset[batch, cam, last_row, last_run] + run_count[batch, cam, last_row, last_run] - b0
    s = int(1)
    if n > capacity:
        s = (n + capacity - 1) / capacity
    base[batch, cam] = b0
    total[batch, cam] = n
    stride[batch, cam] = s
    count[batch, cam] = (n + s - 1) / s


@wp.kernel
def write_boundary(
    mask: wp.array4d(dtype=wp.uint8),  # (B, C, H, W)
    run_count: wp.array4d(dtype=wp.int32),  # (B, C, H, R) from count_boundary_runs
    run_offset: wp.array4d(dtype=wp.int32),  # (B, C, H, R)
    base: wp.array2d(dtype=wp.int32),  # (B, C)
    total: wp.array2d(dtype=wp.int32),  # (B, C) boundary pixels before subsampling
    stride: wp.array2d(dtype=wp.int32),  # (B, C)
    # outputs
    uv: wp.array3d(dtype=wp.vec2),  # (B, C, cap) pixel centres (u, v) = (col, row)
):
    """One thread per (batch, camera, row, run); runs without boundary pixels return at once."""
    batch, cam, row, run = wp.tid()
    if run_count[batch, cam, row, run] == 0:
        return
    rank = run_offset[batch, cam, row, run] - base[batch, cam]
    s = stride[batch, cam]
    n_total = total[batch, cam]
    col0 = run * RUN
    for col in range(col0, wp.min(col0 + RUN, mask.shape[3])):
        if is_boundary(mask, batch, cam, row, col):
            slot = keep_slot(rank, n_total, s)
            if slot >= 0:
                uv[batch, cam, slot] = wp.vec2(float(col), float(row))
            rank += 1


@wp.func
def popcount32(x: wp.uint32) -> int:
    """Set bits of x (the SWAR sum of bit pairs, nibbles and bytes)."""
    x = x - ((x >> wp.uint32(1)) & wp.uint32(0x55555555))
    x = (x & wp.uint32(0x33333333)) + ((x >> wp.uint32(2)) & wp.uint32(0x33333333))
    x = (x + (x >> wp.uint32(4))) & wp.uint32(0x0F0F0F0F)
    return int((x * wp.uint32(0x01010101)) >> wp.uint32(24))


@wp.kernel
def write_rim(
    run_bits: wp.array4d(dtype=wp.uint32),  # (B, C, H, R) from count_boundary_runs
    run_offset: wp.array4d(dtype=wp.int32),  # (B, C, H, R)
    base: wp.array2d(dtype=wp.int32),  # (B, C)
    total: wp.array2d(dtype=wp.int32),  # (B, C) boundary pixels before subsampling
    stride: wp.array2d(dtype=wp.int32),  # (B, C)
    face_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W) from kernels.raster.resolve
    uvz: wp.array3d(dtype=wp.vec3),  # (B, C, V) projected vertices of that raster pass
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) posed vertices, world, metres
    faces: wp.array(dtype=wp.vec3i),  # (F,)
    vertex_segment: wp.array(dtype=wp.int32),  # (V,) dominant segment of each vertex
    per: int,  # runs per thread, as count_boundary_runs
    # outputs
    uv: wp.array3d(dtype=wp.vec2),  # (B, C, cap) pixel centres (u, v)
    points: wp.array3d(dtype=wp.vec3),  # (B, C, cap) 3D rim points, world, metres
    node: wp.array3d(dtype=wp.int32),  # (B, C, cap) node (vertex) of each rim pixel
    segment: wp.array3d(dtype=wp.int32),  # (B, C, cap) segment of each rim point
    bary: wp.array4d(dtype=wp.vec2),  # (B, C, H, W) node buffer (b1, b2), written at the rim's pixels
    node_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W) node buffer nodes, written likewise
):
    """One thread per (batch, camera, row, ``per`` runs); a run's boundary pixels are its set
    ``run_bits``, visited lowest first (its pixels in row-major order), so a run without any
    costs one load and no pixel is tested again (the runs' walk of 32 pixels, each tested
    with its four neighbours, took 43 us a launch on an H100, bench/NOTES.md section 51). A
    kept rim pixel's barycentrics and node are computed here, by the functions of
    ``kernels.raster.resolve`` (so bit for bit its values), and written into the node buffer
    at that pixel too: a buffer made without per-pixel attributes (``NodeBuffer.attributes``
    off) then holds them where the constraint rows read them."""
    batch, cam, row, t = wp.tid()
    s = stride[batch, cam]
    n_total = total[batch, cam]
    r1 = wp.min(t * per + per, run_bits.shape[3])
    for run in range(t * per, r1):
        bits = run_bits[batch, cam, row, run]
        if bits == wp.uint32(0):
            continue
        rank = run_offset[batch, cam, row, run] - base[batch, cam]
        while bits != wp.uint32(0):
            low = bits & (wp.uint32(0) - bits)  # the lowest set bit
            bits = bits ^ low
            col = run * RUN + popcount32(low - wp.uint32(1))
            slot = keep_slot(rank, n_total, s)
            rank += 1
            if slot >= 0:
                f = faces[face_id[batch, cam, row, col]]
                sm = face_sample(uvz[batch, cam, f[0]], uvz[batch, cam, f[1]], uvz[batch, cam, f[2]],
                                 float(col), float(row))
                b = wp.vec2(sm[1], sm[2])
                X0 = vertices[batch, f[0]]
                X1 = vertices[batch, f[1]]
                X2 = vertices[batch, f[2]]
                X = (1.0 - b[0] - b[1]) * X0 + b[0] * X1 + b[1] * X2
                n = nearest_corner(sm, f, X0, X1, X2)
                bary[batch, cam, row, col] = b
                node_id[batch, cam, row, col] = n
                uv[batch, cam, slot] = wp.vec2(float(col), float(row))
                points[batch, cam, slot] = X
                node[batch, cam, slot] = n
                segment[batch, cam, slot] = vertex_segment[n]

# --- Fourier low-pass of traced boundaries (mocap.lowpass.ContourLevels, paper 3.15) ------
#
# One row of ``table`` per (boundary, level) segment: 0 point offset, 1 closed point count n
# (the boundary with its first point repeated), 2 samples m (0: the level is unfiltered), 3
# cut-off h (-1: unfiltered), 4 sample offset, 5 coefficient offset, 6 points out, 7 offset
# out, 8 level, 9 mask. A filtered level is the boundary resampled at m points of equal arc
# length, its DFT coefficients |k| <= h (the transform of only the kept harmonics: 2h + 1 sums
# of m terms), the band-limited curve synthesised at the m samples (and the first again, to
# close it), and that curve resampled at its share of points of equal arc length; as NumPy's
# FFT path in mocap.lowpass does, in float64.

TWO_PI = wp.constant(wp.float64(6.283185307179586))


@wp.func
def arc_point(p: wp.array(dtype=wp.vec2d), s: wp.array(dtype=wp.float64), off: int, n: int, q: wp.float64):
    """The point at arc length q of the closed polyline p[off : off + n] (its last point the
    first again) with cumulative arc lengths s[off : off + n]: np.interp's rule."""
    lo = off
    hi = off + n - 2
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if s[mid] <= q:
            lo = mid
        else:
            hi = mid - 1
    d = s[lo + 1] - s[lo]
    t = wp.float64(0.0)
    if d > wp.float64(0.0):
        t = (q - s[lo]) / d
    return p[lo] + (p[lo + 1] - p[lo]) * t


@wp.kernel
def lowpass_resample(
    p: wp.array(dtype=wp.vec2d),
    s: wp.array(dtype=wp.float64),
    table: wp.array2d(dtype=wp.int32),
    z: wp.array(dtype=wp.vec2d),
    twiddle: wp.array(dtype=wp.vec2d),
    out: wp.array3d(dtype=wp.vec2),
):
    """Thread (segment, j): sample j of the boundary at equal arc length; for a filtered level
    one of its m samples and the twiddle (cos, sin)(2 pi j / m), for an unfiltered one the
    output point itself."""
    i, j = wp.tid()
    off = table[i, 0]
    n = table[i, 1]
    m = table[i, 2]
    total = s[off + n - 1]
    if table[i, 3] < 0:
        n_out = table[i, 6]
        if j < n_out:
            q = wp.float64(j) * (total / wp.float64(n_out))
            out[table[i, 8], table[i, 9], table[i, 7] + j] = wp.vec2(arc_point(p, s, off, n, q))
        return
    if j < m:
        z[table[i, 4] + j] = arc_point(p, s, off, n, wp.float64(j) * (total / wp.float64(m)))
        a = TWO_PI * wp.float64(j) / wp.float64(m)
        twiddle[table[i, 4] + j] = wp.vec2d(wp.cos(a), wp.sin(a))


@wp.kernel
def lowpass_coefficients(
    z: wp.array(dtype=wp.vec2d),
    twiddle: wp.array(dtype=wp.vec2d),
    table: wp.array2d(dtype=wp.int32),
    coef: wp.array(dtype=wp.vec2d),
):
    """Thread (segment, t): the DFT coefficient k = t - h of the m samples,
    sum_j z_j exp(-2 pi i k j / m) (the forward transform's sign of numpy.fft.fft)."""
    i, t = wp.tid()
    h = table[i, 3]
    if h < 0 or t > 2 * h:
        return
    m = table[i, 2]
    zo = table[i, 4]
    k = t - h
    if k < 0:
        k += m
    re = wp.float64(0.0)
    im = wp.float64(0.0)
    r = int(0)
    for j in range(m):
        v = z[zo + j]
        w = twiddle[zo + r]
        re += v[0] * w[0] + v[1] * w[1]
        im += v[1] * w[0] - v[0] * w[1]
        r += k
        if r >= m:
            r -= m
    coef[table[i, 5] + t] = wp.vec2d(re, im)


@wp.kernel
def lowpass_synthesis(
    coef: wp.array(dtype=wp.vec2d),
    twiddle: wp.array(dtype=wp.vec2d),
    table: wp.array2d(dtype=wp.int32),
    zs: wp.array(dtype=wp.vec2d),
):
    """Thread (segment, j), j <= m: the band-limited curve at sample j (j = m: sample 0 again,
    which closes it), (1 / m) sum_{|k| <= h} c_k exp(2 pi i k j / m)."""
    i, j = wp.tid()
    h = table[i, 3]
    m = table[i, 2]
    if h < 0 or j > m:
        return
    zo = table[i, 4]
    co = table[i, 5]
    jj = j % m
    # the phase index of k = -h, then stepping k by one adds jj
    r = (m - (h * jj) % m) % m
    re = wp.float64(0.0)
    im = wp.float64(0.0)
    for t in range(2 * h + 1):
        c = coef[co + t]
        w = twiddle[zo + r]
        re += c[0] * w[0] - c[1] * w[1]
        im += c[0] * w[1] + c[1] * w[0]
        r += jj
        if r >= m:
            r -= m
    zs[zo + j] = wp.vec2d(re, im) / wp.float64(m)


@wp.kernel
def lowpass_arc(zs: wp.array(dtype=wp.vec2d), table: wp.array2d(dtype=wp.int32), arc: wp.array(dtype=wp.float64)):
    """Thread per filtered segment: the cumulative arc length of its closed curve (m + 1
    values), summed in order. Eight steps at a time, their nine points loaded before the
    sums: a loop of one load, add and store per step waits out the memory latency at every
    step (433 us a launch on an H100 for ~1,200 steps)."""
    i = wp.tid()
    if table[i, 3] < 0:
        return
    zo = table[i, 4]
    m = table[i, 2]
    acc = wp.float64(0.0)
    arc[zo] = acc
    j = int(0)
    while j + 8 <= m:
        q0 = zs[zo + j]
        q1 = zs[zo + j + 1]
        q2 = zs[zo + j + 2]
        q3 = zs[zo + j + 3]
        q4 = zs[zo + j + 4]
        q5 = zs[zo + j + 5]
        q6 = zs[zo + j + 6]
        q7 = zs[zo + j + 7]
        q8 = zs[zo + j + 8]
        acc += wp.length(q1 - q0)
        arc[zo + j + 1] = acc
        acc += wp.length(q2 - q1)
        arc[zo + j + 2] = acc
        acc += wp.length(q3 - q2)
        arc[zo + j + 3] = acc
        acc += wp.length(q4 - q3)
        arc[zo + j + 4] = acc
        acc += wp.length(q5 - q4)
        arc[zo + j + 5] = acc
        acc += wp.length(q6 - q5)
        arc[zo + j + 6] = acc
        acc += wp.length(q7 - q6)
        arc[zo + j + 7] = acc
        acc += wp.length(q8 - q7)
        arc[zo + j + 8] = acc
        j += 8
    while j < m:
        acc += wp.length(zs[zo + j + 1] - zs[zo + j])
        arc[zo + j + 1] = acc
        j += 1


@wp.kernel
def lowpass_output(
    zs: wp.array(dtype=wp.vec2d),
    arc: wp.array(dtype=wp.float64),
    table: wp.array2d(dtype=wp.int32),
    out: wp.array3d(dtype=wp.vec2),
):
    """Thread (filtered segment, j): output point j of the band-limited curve, at equal arc
    length."""
    i, j = wp.tid()
    if table[i, 3] < 0 or j >= table[i, 6]:
        return
    m = table[i, 2]
    zo = table[i, 4]
    n_out = table[i, 6]
    q = arc[zo + m] * (wp.float64(j) / wp.float64(n_out))
    out[table[i, 8], table[i, 9], table[i, 7] + j] = wp.vec2(arc_point(zs, arc, zo, m + 1, q))
