"""Rasterise posed triangle meshes into the node look-up buffer F (paper Fig. 11, 3.1.5).

Three kernels, launched by ``mocap.render.NodeBuffer``:

1. ``project_vertices`` — every vertex into every camera with the distorted projection of
   ``mocap.camera.Camera`` (``kernels.common.project``), once per (hypothesis, camera,
   vertex) so that the per-triangle work below does no lens arithmetic.
2. ``raster_faces`` — one thread per (hypothesis, camera, triangle). The triangle's edges are
   straight in the (distorted) image; every pixel centre inside it gets a packed 64-bit key
   ``(float32 bits of depth) << 32 | face`` through an atomic minimum. Positive floats order
   as their bit patterns do, so the minimum key is the front-most face, ties going to the
   lower face id: a correct depth test under any thread order, deterministic on CPU and CUDA.
3. ``resolve`` — one thread per (hypothesis, camera, row, column): decodes the key, recomputes
   the winning face's perspective-correct barycentrics and depth with the same function the
   raster pass used (so the depth is bit-identical to the one that won), and picks the node.

The per-pixel passes visit only the model's boxes (the body covers a fifth of a lab camera's
image): ``model_bounds`` (the CPU backend, a thread a view) or ``project_vertices_bounds`` +
``finish_bounds`` (CUDA, a block reduction within the projection) find each view's box of
projected vertices; ``resolve`` then only visits the union of that box and the previous one
(outside both every buffer already holds background) and hands the keys it read back as
empty, so no full-image clear is needed before the next raster pass. The buffers are the
same as with the full-image passes (``NodeBuffer.CUDA_BOUNDS`` off).

Conventions:
- Pixel (row, col) is sampled at its centre, (u, v) = (col, row) — OpenCV's convention and
  ``Camera``'s, i.e. the "+0.5" of an area grid whose pixel corners are integers.
- A pixel belongs to a triangle when its centre is inside or on the triangle's edges; shared
  edges are claimed by both triangles and the depth test picks one, so closed meshes have no
  cracks. Triangles of zero image area are skipped.
- Near plane: a triangle with any vertex at camera depth z < ``near`` is skipped whole (not
  clipped). Bodies stay metres from lab cameras, so only triangles behind or grazing the
  camera are affected, and nothing projected through z <= 0 reaches the buffer.
- Distortion: vertices are projected with distortion, edges are straight between the
  distorted vertex images. For body-scale triangles (a few pixels) the bowing of a true
  distorted edge is far below a pixel.
- Barycentrics (b0, b1, b2) are perspective-correct, i.e. of the 3D point on the face seen
  through the pixel centre; the buffer stores (b1, b2), b0 = 1 - b1 - b2, and the face's
  vertex order is that of ``faces[face]``. Depth is the camera-frame z of that point.
- ``node_id`` is the face vertex nearest (3D distance) to that point: the paper's node
  C(F(x, y)).
"""

import warp as wp

from .common import bits_float, float_bits, project

# forward launches only (nothing differentiates through these kernels): no adjoint code
# to compile, about half of a cold compile
wp.set_module_options({"enable_backward": False})

# key of a pixel no triangle covers: every real key is smaller
EMPTY_KEY = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))
# below this image area (px^2) a triangle is degenerate and skipped
MIN_AREA = wp.constant(1.0e-12)


@wp.func
def cross2(a: wp.vec2, b: wp.vec2) -> float:
    return a[0] * b[1] - a[1] * b[0]


@wp.func
def face_sample(p0: wp.vec3, p1: wp.vec3, p2: wp.vec3, u: float, v: float) -> wp.vec4:
    """Perspective-correct barycentrics and depth of pixel centre (u, v) in the projected
    triangle (p_i = (u_i, v_i, z_i)). Returns (b0, b1, b2, depth); depth < 0 when the centre
    is outside the triangle or the triangle is degenerate."""
    a0 = wp.vec2(p0[0], p0[1])
    a1 = wp.vec2(p1[0], p1[1])
    a2 = wp.vec2(p2[0], p2[1])
    area = cross2(a1 - a0, a2 - a0)
    if wp.abs(area) < MIN_AREA:
        return wp.vec4(0.0, 0.0, 0.0, -1.0)
    p = wp.vec2(u, v)
    # screen-space barycentrics: signed sub-areas opposite each vertex over the whole area
    l0 = cross2(a1 - p, a2 - p) / area
    l1 = cross2(a2 - p, a0 - p) / area
    l2 = cross2(a0 - p, a1 - p) / area
    if l0 < 0.0 or l1 < 0.0 or l2 < 0.0:
        return wp.vec4(0.0, 0.0, 0.0, -1.0)
    # 1/z is affine in the image of a plane: perspective-correct interpolation
    w0 = l0 / p0[2]
    w1 = l1 / p1[2]
    w2 = l2 / p2[2]
    inv_z = w0 + w1 + w2
    if inv_z <= 0.0:
        return wp.vec4(0.0, 0.0, 0.0, -1.0)
    depth = 1.0 / inv_z
    return wp.vec4(w0 * depth, w1 * depth, w2 * depth, depth)


@wp.func
def nearest_corner(s: wp.vec4, f: wp.vec3i, X0: wp.vec3, X1: wp.vec3, X2: wp.vec3) -> int:
    """The vertex of face ``f`` (posed corners X0..X2) nearest in 3D to the point of the
    face seen at a pixel (``s``: its ``face_sample``), the first of equals: the node C(F(x, y))."""
    X = s[0] * X0 + s[1] * X1 + s[2] * X2
    d0 = wp.length_sq(X - X0)
    d1 = wp.length_sq(X - X1)
    d2 = wp.length_sq(X - X2)
    node = f[0]
    if d1 < d0 and d1 <= d2:
        node = f[1]
    elif d2 < d0 and d2 < d1:
        node = f[2]
    return node


@wp.kernel
def clear_keys(
    keys: wp.array(dtype=wp.uint64),  # flat view of a key buffer
    value: wp.uint64,
):
    """Fill a 64-bit key buffer with ``value`` (one thread per key). ``array.fill_`` of a
    64-bit value allocates a device temporary for the pattern, which a conditional CUDA
    graph node's body may not do; this launch may."""
    keys[wp.tid()] = value


@wp.kernel
def project_vertices(
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) posed vertices, world, metres
    K: wp.array(dtype=wp.mat33),  # (C,)
    dist: wp.array2d(dtype=wp.float32),  # (C, 5)
    R: wp.array(dtype=wp.mat33),  # (C,)
    t: wp.array(dtype=wp.vec3),  # (C,)
    # outputs
    uvz: wp.array3d(dtype=wp.vec3),  # (B, C, V) pixel (u, v) and camera depth z
):
    """One thread per (hypothesis, camera, vertex)."""
    hyp, cam, vert = wp.tid()
    uvz[hyp, cam, vert] = project(vertices[hyp, vert], K, dist, R, t, cam)


@wp.func
def opening_box(uvz: wp.array3d(dtype=wp.vec3), rim: wp.array(dtype=wp.int32), near: float, hyp: int, cam: int,
                box: wp.array3d(dtype=wp.float32)):
    """The box (u0, u1, v0, v1) of the projected vertices ``rim`` on the mesh's openings, for
    ``raster_faces``' back faces: empty (u0 > u1) without openings, the whole plane when
    one of them is nearer than ``near`` (its projection bounds nothing)."""
    u0 = float(3.0e38)
    u1 = float(-3.0e38)
    v0 = float(3.0e38)
    v1 = float(-3.0e38)
    for k in range(rim.shape[0]):
        p = uvz[hyp, cam, rim[k]]
        if p[2] < near or wp.isnan(p[0]) or wp.isnan(p[1]):
            u0 = float(-3.0e38)
            u1 = float(3.0e38)
            v0 = float(-3.0e38)
            v1 = float(3.0e38)
            break
        u0 = wp.min(u0, p[0])
        u1 = wp.max(u1, p[0])
        v0 = wp.min(v0, p[1])
        v1 = wp.max(v1, p[1])
    box[hyp, cam, 0] = u0
    box[hyp, cam, 1] = u1
    box[hyp, cam, 2] = v0
    box[hyp, cam, 3] = v1


@wp.kernel
def model_bounds(
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) posed vertices (with project_first)
    K: wp.array(dtype=wp.mat33),  # (C,) ... and the cameras, as project_vertices'
    dist: wp.array2d(dtype=wp.float32),  # (C, 5)
    R: wp.array(dtype=wp.mat33),  # (C,)
    t: wp.array(dtype=wp.vec3),  # (C,)
    project_first: int,  # 1: write uvz as project_vertices does, then bound it; 0: uvz is given
    uvz: wp.array3d(dtype=wp.vec3),  # (B, C, V) in, from project_vertices, or out
    width: int,
    height: int,
    near: float,  # vertices nearer than this belong to skipped triangles
    rim: wp.array(dtype=wp.int32),  # (R,) vertices on the mesh's openings (R may be 0)
    # in and out
    bounds: wp.array3d(dtype=wp.int32),  # (B, C, 8): rows [0, 1] and columns [2, 3] of the
    # current box (inclusive; empty: row0 > row1), [4:8] the previous box
    openings: wp.array3d(dtype=wp.float32),  # (B, C, 4) out: opening_box
):
    """One thread per (hypothesis, camera): move the box to the previous slots, then the
    pixel box that raster_faces can write for this projection (the clamped extent of every
    vertex at depth >= near, as raster_faces clamps a triangle's; the whole image when a
    projection is not finite); and the openings' box. With ``project_first`` (the CPU
    backend's render) the thread projects each vertex as it bounds it: one pass over the
    vertices instead of project_vertices' and this one's (bench/NOTES.md section 58)."""
    hyp, cam = wp.tid()
    for k in range(4):
        bounds[hyp, cam, 4 + k] = bounds[hyp, cam, k]
    wf = float(width)
    hf = float(height)
    umin = float(1.0e30)
    umax = float(-1.0e30)
    vmin = float(1.0e30)
    vmax = float(-1.0e30)
    finite = bool(True)
    for i in range(uvz.shape[2]):
        p = wp.vec3(0.0)
        if project_first != 0:
            p = project(vertices[hyp, i], K, dist, R, t, cam)
            uvz[hyp, cam, i] = p
        else:
            p = uvz[hyp, cam, i]
        if p[2] < near:
            continue
        if wp.isnan(p[0]) or wp.isnan(p[1]) or wp.isnan(p[2]):
            finite = False
        umin = wp.min(umin, wp.clamp(p[0], -1.0, wf))
        umax = wp.max(umax, wp.clamp(p[0], -1.0, wf))
        vmin = wp.min(vmin, wp.clamp(p[1], -1.0, hf))
        vmax = wp.max(vmax, wp.clamp(p[1], -1.0, hf))
    if not finite:
        bounds[hyp, cam, 0] = 0
        bounds[hyp, cam, 1] = height - 1
        bounds[hyp, cam, 2] = 0
        bounds[hyp, cam, 3] = width - 1
    elif umin > umax:
        bounds[hyp, cam, 0] = height
        bounds[hyp, cam, 1] = -1
        bounds[hyp, cam, 2] = width
        bounds[hyp, cam, 3] = -1
    else:
        bounds[hyp, cam, 0] = wp.max(int(wp.ceil(vmin)), 0)
        bounds[hyp, cam, 1] = wp.min(int(wp.floor(vmax)), height - 1)
        bounds[hyp, cam, 2] = wp.max(int(wp.ceil(umin)), 0)
        bounds[hyp, cam, 3] = wp.min(int(wp.floor(umax)), width - 1)
    opening_box(uvz, rim, near, hyp, cam, openings)


# threads a block of project_vertices_bounds; the neutral values of its running extremes
BOUNDS_BLOCK = 256
FAR_INT = wp.constant(1 << 30)


@wp.func
def ordered_int(x: float) -> int:
    """An int32 in the order of the float32 ``x`` (its bits for x >= 0, minus its magnitude's
    bits less one below), so that integer atomics keep float extremes: CUDA's float atomic
    minimum is a compare-and-swap loop, which a few dozen threads on one address serialise."""
    u = float_bits(x)
    if u < wp.uint32(0x80000000):
        return int(u)
    return -int(u & wp.uint32(0x7FFFFFFF)) - 1


@wp.func
def ordered_float(k: int) -> float:
    """The float32 of ``ordered_int`` (-0.0 for 0.0 below zero's key)."""
    if k >= 0:
        return bits_float(wp.uint32(k))
    return bits_float(wp.uint32(-(k + 1)) | wp.uint32(0x80000000))


@wp.kernel
def project_vertices_bounds(
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) posed vertices, world, metres
    K: wp.array(dtype=wp.mat33),  # (C,)
    dist: wp.array2d(dtype=wp.float32),  # (C, 5)
    R: wp.array(dtype=wp.mat33),  # (C,)
    t: wp.array(dtype=wp.vec3),  # (C,)
    width: int,
    height: int,
    near: float,  # vertices nearer than this belong to skipped triangles
    on_opening: wp.array(dtype=wp.int32),  # (V,) 1 at the vertices on the mesh's openings, or (0,): none
    # outputs
    uvz: wp.array3d(dtype=wp.vec3),  # (B, C, V) as project_vertices
    extent: wp.array3d(dtype=wp.int32),  # (B, C, 6) running min row, max row, min col, max col,
    # any vertex, any non-finite one (FAR_INT, -FAR_INT, FAR_INT, -FAR_INT, 0, 0 when empty)
    hole_extent: wp.array3d(dtype=wp.int32),  # (B, C, 4) running opening_box as ordered_int
    # (those of 3e38, -3e38, 3e38, -3e38 when empty)
):
    """``project_vertices`` and ``model_bounds``' box in parallel (CUDA): one thread per
    (hypothesis, camera, vertex), the launch's last dimension padded to whole blocks of
    BOUNDS_BLOCK (a block's vertices are one view's). Each block reduces its vertices' pixel
    extremes (the ceiling of the clamped coordinate for a minimum, its floor for a maximum:
    both monotone, so the extremes are model_bounds' ceil(min) and floor(max)) and its
    first thread adds them atomically; ``finish_bounds`` then writes the box.
    model_bounds' one thread a view walking every vertex took ~0.5 ms a call on an H100
    (bench/NOTES.md section 42). On the CPU (block width 1) every thread is its own block.

    The openings' vertices (a few dozen) add their coordinates to ``opening_box``' running
    extremes by integer atomics of their own on ``ordered_int`` keys (exact in any order, so
    the box is opening_box's bit for bit): finish_bounds' one thread a view walking them was
    a chain of dependent loads (bench/NOTES.md section 57)."""
    hyp, cam, i = wp.tid()
    r0 = FAR_INT
    r1 = -FAR_INT
    c0 = FAR_INT
    c1 = -FAR_INT
    seen = int(0)
    bad = int(0)
    if i < uvz.shape[2]:
        p = project(vertices[hyp, i], K, dist, R, t, cam)
        uvz[hyp, cam, i] = p
        if not (p[2] < near):
            if wp.isnan(p[0]) or wp.isnan(p[1]) or wp.isnan(p[2]):
                bad = 1
            else:
                u = wp.clamp(p[0], -1.0, float(width))
                v = wp.clamp(p[1], -1.0, float(height))
                r0 = int(wp.ceil(v))
                r1 = int(wp.floor(v))
                c0 = int(wp.ceil(u))
                c1 = int(wp.floor(u))
                seen = 1
        if on_opening.shape[0] > 0:
            if on_opening[i] != 0:
                lo = wp.vec2(p[0], p[1])
                hi = lo
                if p[2] < near or wp.isnan(p[0]) or wp.isnan(p[1]):  # opening_box's whole plane
                    lo = wp.vec2(-3.0e38, -3.0e38)
                    hi = wp.vec2(3.0e38, 3.0e38)
                wp.atomic_min(hole_extent, hyp, cam, 0, ordered_int(lo[0]))
                wp.atomic_max(hole_extent, hyp, cam, 1, ordered_int(hi[0]))
                wp.atomic_min(hole_extent, hyp, cam, 2, ordered_int(lo[1]))
                wp.atomic_max(hole_extent, hyp, cam, 3, ordered_int(hi[1]))
    t_r0 = wp.tile_min(wp.tile(r0))
    t_r1 = wp.tile_max(wp.tile(r1))
    t_c0 = wp.tile_min(wp.tile(c0))
    t_c1 = wp.tile_max(wp.tile(c1))
    t_seen = wp.tile_max(wp.tile(seen))
    t_bad = wp.tile_max(wp.tile(bad))
    if i % wp.block_dim() == 0:
        if t_seen[0] != 0:
            wp.atomic_min(extent, hyp, cam, 0, t_r0[0])
            wp.atomic_max(extent, hyp, cam, 1, t_r1[0])
            wp.atomic_min(extent, hyp, cam, 2, t_c0[0])
            wp.atomic_max(extent, hyp, cam, 3, t_c1[0])
            wp.atomic_max(extent, hyp, cam, 4, 1)
        if t_bad[0] != 0:
            wp.atomic_max(extent, hyp, cam, 5, 1)


@wp.kernel
def finish_bounds(
    width: int,
    height: int,
    # in and out
    extent: wp.array3d(dtype=wp.int32),  # (B, C, 6) from project_vertices_bounds; emptied for the next call
    hole_extent: wp.array3d(dtype=wp.int32),  # (B, C, 4) from project_vertices_bounds; emptied likewise
    bounds: wp.array3d(dtype=wp.int32),  # (B, C, 8) as model_bounds'
    openings: wp.array3d(dtype=wp.float32),  # (B, C, 4) out: opening_box
):
    """One thread per (hypothesis, camera): ``model_bounds``' box from the extremes of
    ``project_vertices_bounds`` (the same box, the previous one moved to slots 4-7), and
    the openings' box (``opening_box``'s)."""
    hyp, cam = wp.tid()
    for k in range(4):
        openings[hyp, cam, k] = ordered_float(hole_extent[hyp, cam, k])
    hole_extent[hyp, cam, 0] = ordered_int(3.0e38)
    hole_extent[hyp, cam, 1] = ordered_int(-3.0e38)
    hole_extent[hyp, cam, 2] = ordered_int(3.0e38)
    hole_extent[hyp, cam, 3] = ordered_int(-3.0e38)
    for k in range(4):
        bounds[hyp, cam, 4 + k] = bounds[hyp, cam, k]
    if extent[hyp, cam, 5] != 0:  # a non-finite projection: the whole image
        bounds[hyp, cam, 0] = 0
        bounds[hyp, cam, 1] = height - 1
        bounds[hyp, cam, 2] = 0
        bounds[hyp, cam, 3] = width - 1
    elif extent[hyp, cam, 4] == 0:  # no vertex at depth >= near
        bounds[hyp, cam, 0] = height
        bounds[hyp, cam, 1] = -1
        bounds[hyp, cam, 2] = width
        bounds[hyp, cam, 3] = -1
    else:
        bounds[hyp, cam, 0] = wp.max(extent[hyp, cam, 0], 0)
        bounds[hyp, cam, 1] = wp.min(extent[hyp, cam, 1], height - 1)
        bounds[hyp, cam, 2] = wp.max(extent[hyp, cam, 2], 0)
        bounds[hyp, cam, 3] = wp.min(extent[hyp, cam, 3], width - 1)
    extent[hyp, cam, 0] = FAR_INT
    extent[hyp, cam, 1] = -FAR_INT
    extent[hyp, cam, 2] = FAR_INT
    extent[hyp, cam, 3] = -FAR_INT
    extent[hyp, cam, 4] = 0
    extent[hyp, cam, 5] = 0


# float32 rounding, the unit of raster_faces' margin below
EPS32 = wp.constant(wp.float64(5.97e-8))


@wp.func
def _edge(ax: wp.float64, ay: wp.float64, bx: wp.float64, by: wp.float64, s: wp.float64):
    """The sub-area cross2(a - p, b - p) at pixel centre p = (u, v) as A u + B v + C, times
    ``s`` = sign(area): (A, B, C, 1 / A or 0). Products of float32 values are exact in
    float64, so these are the exact sub-areas to ~1e-16 relative."""
    a = s * (ay - by)
    inv = wp.float64(0.0)
    if a != wp.float64(0.0):
        inv = wp.float64(1.0) / a
    return wp.vec4d(a, s * (bx - ax), s * (ax * by - ay * bx), inv)


@wp.func
def _clip_span(e: wp.vec4d, v: wp.float64, tol: wp.float64, span: wp.vec2d):
    """Narrow the columns ``span`` (first, last) of row v to those where edge ``e``'s exact
    sub-area is >= -tol; an edge parallel to the row empties a row it excludes."""
    t = -tol - (e[1] * v + e[2])
    lo = span[0]
    hi = span[1]
    if e[0] > wp.float64(0.0):
        lo = wp.max(lo, wp.ceil(t * e[3]))
    elif e[0] < wp.float64(0.0):
        hi = wp.min(hi, wp.floor(t * e[3]))
    elif t > wp.float64(0.0):
        hi = lo - wp.float64(1.0)
    return wp.vec2d(lo, hi)


@wp.kernel
def raster_faces(
    uvz: wp.array3d(dtype=wp.vec3),  # (B, C, V) from project_vertices
    faces: wp.array(dtype=wp.vec3i),  # (F,) vertex indices
    width: int,
    height: int,
    near: float,  # metres; triangles with a vertex nearer than this are skipped
    split: int,  # threads per triangle: the launch's fourth dimension
    cull: int,  # 0: both sides; 1: skip triangles whose image area is > 0 (back faces of an
    # outward-wound mesh), -1: those whose area is < 0 (an inward-wound one) ...
    openings: wp.array3d(dtype=wp.float32),  # (B, C, 4) ... unless their extent meets this box
    # (u0, u1, v0, v1) of the mesh's openings (opening_bounds); u0 > u1: none
    # outputs
    keys: wp.array4d(dtype=wp.uint64),  # (B, C, H, W) depth bits << 32 | face; EMPTY_KEY cleared
):
    """One thread per (hypothesis, camera, triangle, part): visit the pixel centres of the
    triangle's clamped bounding box and atomically keep the minimum (depth, face) key. With
    ``split`` > 1 part s takes the box's pixels s, s + split, ... in row-major order: on CUDA
    a body triangle's box holds ~10-30 pixels, and one thread per triangle (7,000 a camera)
    walking its box left the card mostly idle. The keys do not depend on split: the atomic
    minimum makes the order of the writes moot.

    The CPU backend runs split 1, and visits in each row of the box only the columns that
    may be inside: two thirds of a body triangle's box are outside it, and ``face_sample``
    was most of the pass's time there. The span is cut by each edge's exact sub-area (float64)
    less ``tol``, a bound on ``face_sample``'s float32 rounding of the same sub-area (products
    of coordinates within the box's extent D of the pixel, and their subtractions from
    coordinates up to Mx); ``face_sample`` still decides every pixel visited, so the keys
    are those of the whole box, bit for bit (a test against split > 1).

    With ``cull`` the pass skips back faces (half the samples): on a consistently wound mesh
    the front-most surface along a ray from outside is a front face unless the ray entered
    the inside through an opening (a partial model's cut), which it crosses within the
    convex hull of the opening's vertices; so a back face is kept where its extent meets the
    box of the openings' projected vertices, and the keys are those of both sides."""
    hyp, cam, face, part = wp.tid()
    f = faces[face]
    p0 = uvz[hyp, cam, f[0]]
    p1 = uvz[hyp, cam, f[1]]
    p2 = uvz[hyp, cam, f[2]]
    if p0[2] < near or p1[2] < near or p2[2] < near:
        return
    # clamp before converting to int: projections of vertices near the camera plane are huge
    wf = float(width)
    hf = float(height)
    umin = wp.clamp(wp.min(wp.min(p0[0], p1[0]), p2[0]), -1.0, wf)
    umax = wp.clamp(wp.max(wp.max(p0[0], p1[0]), p2[0]), -1.0, wf)
    vmin = wp.clamp(wp.min(wp.min(p0[1], p1[1]), p2[1]), -1.0, hf)
    vmax = wp.clamp(wp.max(wp.max(p0[1], p1[1]), p2[1]), -1.0, hf)
    col0 = wp.max(int(wp.ceil(umin)), 0)
    col1 = wp.min(int(wp.floor(umax)), width - 1)
    row0 = wp.max(int(wp.ceil(vmin)), 0)
    row1 = wp.min(int(wp.floor(vmax)), height - 1)
    area = cross2(wp.vec2(p1[0], p1[1]) - wp.vec2(p0[0], p0[1]), wp.vec2(p2[0], p2[1]) - wp.vec2(p0[0], p0[1]))
    if float(cull) * area > 0.0:
        u0 = openings[hyp, cam, 0]
        u1 = openings[hyp, cam, 1]
        if u0 > u1:
            return
        if wp.max(wp.max(p0[0], p1[0]), p2[0]) < u0 or wp.min(wp.min(p0[0], p1[0]), p2[0]) > u1:
            return
        if wp.max(wp.max(p0[1], p1[1]), p2[1]) < openings[hyp, cam, 2] or \
                wp.min(wp.min(p0[1], p1[1]), p2[1]) > openings[hyp, cam, 3]:
            return
    face_bits = wp.uint64(face)
    if split == 1:
        if col1 < col0 or row1 < row0:
            return
        if wp.abs(area) < MIN_AREA:  # face_sample rejects every pixel
            return
        sgn = wp.float64(1.0)
        if area < 0.0:
            sgn = wp.float64(-1.0)
        x0 = wp.float64(p0[0])
        y0 = wp.float64(p0[1])
        x1 = wp.float64(p1[0])
        y1 = wp.float64(p1[1])
        x2 = wp.float64(p2[0])
        y2 = wp.float64(p2[1])
        e0 = _edge(x1, y1, x2, y2, sgn)
        e1 = _edge(x2, y2, x0, y0, sgn)
        e2 = _edge(x0, y0, x1, y1, sgn)
        D = wp.float64(col1 - col0 + row1 - row0 + 2)
        Mx = wp.float64(wp.max(wp.max(wp.max(wp.abs(p0[0]), wp.abs(p1[0])), wp.max(wp.abs(p2[0]), wp.abs(p0[1]))),
                               wp.max(wp.max(wp.abs(p1[1]), wp.abs(p2[1])), wf + hf)))
        tol = wp.float64(8.0) * EPS32 * (D * D + Mx * D)
        for row in range(row0, row1 + 1):
            v = wp.float64(row)
            span = wp.vec2d(wp.float64(col0), wp.float64(col1))
            span = _clip_span(e2, v, tol, _clip_span(e1, v, tol, _clip_span(e0, v, tol, span)))
            for col in range(int(span[0]), int(span[1]) + 1):
                s4 = face_sample(p0, p1, p2, float(col), float(row))
                if s4[3] > 0.0:
                    key = (wp.uint64(float_bits(s4[3])) << wp.uint64(32)) | face_bits
                    wp.atomic_min(keys, hyp, cam, row, col, key)
        return
    ncols = col1 - col0 + 1
    if ncols <= 0 or row1 < row0:
        return
    n = ncols * (row1 - row0 + 1)
    for k in range(part, n, split):
        row = row0 + k / ncols
        col = col0 + k % ncols
        s = face_sample(p0, p1, p2, float(col), float(row))
        if s[3] > 0.0:
            key = (wp.uint64(float_bits(s[3])) << wp.uint64(32)) | face_bits
            wp.atomic_min(keys, hyp, cam, row, col, key)


@wp.kernel
def opening_bounds(
    uvz: wp.array3d(dtype=wp.vec3),  # (B, C, V) from project_vertices
    rim: wp.array(dtype=wp.int32),  # (R,) vertices on the mesh's openings
    near: float,
    # outputs
    openings: wp.array3d(dtype=wp.float32),  # (B, C, 4) opening_box
):
    """``opening_box`` a view, where no bounds kernel makes it (``use_bounds`` off)."""
    hyp, cam = wp.tid()
    opening_box(uvz, rim, near, hyp, cam, openings)


@wp.kernel
def resolve(
    keys: wp.array4d(dtype=wp.uint64),  # (B, C, H, W) from raster_faces
    uvz: wp.array3d(dtype=wp.vec3),  # (B, C, V)
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) posed vertices, world, metres
    faces: wp.array(dtype=wp.vec3i),  # (F,)
    run: int,  # columns per thread
    bounds: wp.array3d(dtype=wp.int32),  # (B, C, 8) from model_bounds
    use_bounds: int,  # 1: visit only the union of the current and previous box, emptying keys
    attributes: int,  # 1: bary, depth and node_id at every pixel; 0: face_id and mask only
    lanes: int,  # > 0 (with use_bounds): the last launch dimension is lanes, each taking every
    # lanes-th column of its row's box from its own
    # outputs
    face_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W) front-most face, -1 = background
    bary: wp.array4d(dtype=wp.vec2),  # (B, C, H, W) (b1, b2); (0, 0) on background
    depth: wp.array4d(dtype=wp.float32),  # (B, C, H, W) camera z, metres; -1 on background
    node_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W) nearest face vertex, -1 = background
    mask: wp.array4d(dtype=wp.uint8),  # (B, C, H, W) 255 where a face is seen, else 0
):
    """One thread per (hypothesis, camera, row, run of ``run`` columns): 1 on CUDA; on the
    CPU backend, where a thread costs tens of nanoseconds and most pixels are background,
    a row segment per thread, and only inside the boxes of ``model_bounds`` (module
    docstring). CUDA with the boxes: ``lanes`` threads a row, side by side along the box's
    columns (coalesced), so the launch is not a thread per pixel of the image (16 problems'
    20 million threads, most of them outside the boxes, were 251 us a launch on an H100,
    bench/NOTES.md section 51)."""
    hyp, cam, row, chunk = wp.tid()
    c0 = chunk * run
    c1 = wp.min(c0 + run, keys.shape[3])
    step = int(1)
    if use_bounds != 0:
        # the union of the current and the previous box
        r0 = wp.min(bounds[hyp, cam, 0], bounds[hyp, cam, 4])
        r1 = wp.max(bounds[hyp, cam, 1], bounds[hyp, cam, 5])
        if row < r0 or row > r1:
            return
        b0 = wp.max(wp.min(bounds[hyp, cam, 2], bounds[hyp, cam, 6]), 0)
        b1 = wp.min(wp.max(bounds[hyp, cam, 3], bounds[hyp, cam, 7]) + 1, keys.shape[3])
        if lanes > 0:
            c0 = b0 + chunk
            c1 = b1
            step = lanes
        else:
            c0 = wp.max(c0, b0)
            c1 = wp.min(c1, b1)
    for col in range(c0, c1, step):
        key = keys[hyp, cam, row, col]
        if use_bounds != 0:
            keys[hyp, cam, row, col] = EMPTY_KEY
        if key == EMPTY_KEY:
            face_id[hyp, cam, row, col] = -1
            mask[hyp, cam, row, col] = wp.uint8(0)
            if attributes != 0:
                bary[hyp, cam, row, col] = wp.vec2(0.0, 0.0)
                depth[hyp, cam, row, col] = -1.0
                node_id[hyp, cam, row, col] = -1
            continue
        face = int(key & wp.uint64(0xFFFFFFFF))
        face_id[hyp, cam, row, col] = face
        mask[hyp, cam, row, col] = wp.uint8(255)
        if attributes != 0:
            f = faces[face]
            s = face_sample(uvz[hyp, cam, f[0]], uvz[hyp, cam, f[1]], uvz[hyp, cam, f[2]], float(col), float(row))
            bary[hyp, cam, row, col] = wp.vec2(s[1], s[2])
            depth[hyp, cam, row, col] = s[3]
            node_id[hyp, cam, row, col] = nearest_corner(s, f, vertices[hyp, f[0]], vertices[hyp, f[1]],
                                                         vertices[hyp, f[2]])
