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

# forward launches only (nothing differentiates through these kernels): no adjoint code
# to compile, about half of a cold compile
wp.set_module_options({"enable_backward": False})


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


# ---------------------------------------------------------------------------------------
# Kinematic chains: constraint rows, normal equations, solve and pose update (3.1.3, 3.2)
# ---------------------------------------------------------------------------------------
# Every array carries a leading problem axis b (a sequence or a hypothesis). A
# correspondence is (rim point X, image ray (n, m)); its residual is X x n - m (3.2) and
# its three rows (rank 2) hold d(X x n)/d dof = (dX/d dof) x n for the root twist about
# the pivot c (dX/d omega_k = e_k x (X - c), dX/d v_k = e_k) and for every joint on the
# chain of the point's segments: dX/d theta_j = omega'_j x (X - q'_j), the joint's axis and
# point moved to the current pose (4.21). The rim point is the barycentric blend of its
# face's corners, each corner the skin-weighted blend of its segments' transforms, so a
# column is the same blend of omega'_j x (T_s X_rest - q'_j) over the corners' segments whose
# chain holds j (DESIGN section 3 step 4e) — exact for rigid and blended skinning alike.
# Morph offsets move with the pose but are held fixed within one linear step.

MAX_DOFS = wp.constant(64)


@wp.func
def _carried_sum(M_R: wp.array(dtype=wp.mat33), M_t: wp.array(dtype=wp.vec3), R_post: wp.array2d(dtype=wp.mat33),
                 t_post: wp.array2d(dtype=wp.vec3), segment_joint: wp.array(dtype=wp.int32), b: int, seg: int,
                 rest_sum: wp.vec3, weight: float) -> wp.vec3:
    """sum_k w_k (T_seg x_k) for rest points x_k with weights w_k, given their weighted sum
    ``rest_sum`` and ``weight`` = sum_k w_k: segment ``seg``'s transform is affine, so it
    carries the weighted points at the cost of one (the lever arms of its joints)."""
    sj = segment_joint[seg]
    if sj >= 0:
        return R_post[b, sj] @ rest_sum + weight * t_post[b, sj]
    return M_R[b] @ rest_sum + weight * M_t[b]


@wp.kernel
def chain_rows(
    pair_rim: wp.array3d(dtype=wp.int32),  # (B, C, NP) rim index, -1 = none
    pair_n: wp.array3d(dtype=wp.vec3),  # (B, C, NP) ray direction
    pair_m: wp.array3d(dtype=wp.vec3),  # (B, C, NP) ray moment
    pair_dist: wp.array3d(dtype=wp.float32),  # (B, C, NP) pixels
    threshold: wp.array2d(dtype=wp.float32),  # (B, C) outlier threshold, pixels
    cam_weight: wp.array2d(dtype=wp.float32),  # (B, C) 0 = camera skipped this frame
    rim_point: wp.array3d(dtype=wp.vec3),  # (B, C, NR) world
    rim_uv: wp.array3d(dtype=wp.vec2),  # (B, C, NR) pixel of the rim point
    face_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W) node buffer: front face, -1 = none
    bary: wp.array4d(dtype=wp.vec2),  # (B, C, H, W) node buffer: (b1, b2), b0 = 1 - b1 - b2
    faces: wp.array(dtype=wp.vec3i),  # (F,)
    face_open: wp.array(dtype=wp.int32),  # (F,) 1 = face on a cut of a partial model
    rest_vertices: wp.array(dtype=wp.vec3),  # (V,) rest pose, model frame
    segment_joint: wp.array(dtype=wp.int32),  # (S,) last joint moving the segment, -1 = root
    R_post: wp.array2d(dtype=wp.mat33),  # (B, J) rotation after each joint (segment transforms)
    t_post: wp.array2d(dtype=wp.vec3),  # (B, J) translation after each joint
    face_seg: wp.array2d(dtype=wp.int32),  # (F, G) distinct skin segments of a face's corners, -1 padded
    face_seg_w: wp.array2d(dtype=wp.vec3),  # (F, G) each one's skin weight at the three corners
    chain: wp.array2d(dtype=wp.int32),  # (S, max_chain) joints root first, -1 padded
    on_chain: wp.array2d(dtype=wp.int32),  # (S, J) 1 where the joint is on the segment's chain
    axis_w: wp.array2d(dtype=wp.vec3),  # (B, J) solver axes at the current pose, world
    point_w: wp.array2d(dtype=wp.vec3),  # (B, J) joint points at the current pose, world
    M_R: wp.array(dtype=wp.mat33),  # (B,) root rotation
    M_t: wp.array(dtype=wp.vec3),  # (B,) root translation
    pivot_rest: wp.vec3,  # centre of the root rotation in the model frame (conditioning)
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) posed vertices (for the rim's surface normal)
    tangent_weight: float,  # weight of the residual along the contour (1 = isotropic (3.2))
    parts: int,  # threads per pair: 1, or J + 1 (the launch's fourth dimension)
    # outputs
    A: wp.array3d(dtype=wp.float32),  # (B, 3 * C * NP, n_dofs) constraint rows
    rhs: wp.array2d(dtype=wp.float32),  # (B, 3 * C * NP) -(X x n - m)
    n_used: wp.array(dtype=wp.int32),  # (B,) correspondences used (accumulated)
):
    """Three constraint rows per correspondence. One thread per (problem, camera, pair,
    part): with one part (the launch's fourth dimension 1, the CPU backend) a thread writes
    the pair's whole rows; with J + 1 parts (CUDA) part 0 writes the right-hand side and the
    root's six columns and part 1 + j joint j's column (``on_chain`` tells which of the
    face's segments it moves). Each entry is the same sum in the same order either way:
    8,400 threads a camera rig walking every skin segment's chain one after another left
    the card mostly idle (68 us a launch on an H200).
    ``A`` and ``rhs`` must be zeroed by the caller (one memset: a thread zeroing its own
    3 x n entries wrote 312-byte strided blocks, the kernel's largest cost on CUDA); the rows
    of a rejected or absent pair stay zero."""
    b, c, p, part = wp.tid()
    n_pairs = pair_rim.shape[2]
    row = (c * n_pairs + p) * 3
    j = pair_rim[b, c, p]
    if j < 0:
        return
    if cam_weight[b, c] <= 0.0 or pair_dist[b, c, p] > threshold[b, c]:
        return
    uv = rim_uv[b, c, j]
    py = int(uv[1] + 0.5)
    px = int(uv[0] + 0.5)
    f = face_id[b, c, py, px]
    if f < 0:
        return
    if face_open[f] != 0:
        return
    w = cam_weight[b, c]
    X = rim_point[b, c, j]
    n = pair_n[b, c, p]
    # Anisotropic weight W = I - (1 - a) N N^T: the offset of X from the ray appears in
    # X x n - m rotated by 90 deg about n, so its component along the contour (tangential,
    # where nearest-point pairs slide) lies along the rim's surface normal N (perpendicular
    # to the ray). a < 1 gives point-to-plane-like rows that converge in fewer iterations.
    fv = faces[f]
    p0 = vertices[b, fv[0]]
    N = wp.cross(vertices[b, fv[1]] - p0, vertices[b, fv[2]] - p0)
    N = N - wp.dot(N, n) * n
    ln = wp.length(N)
    Wm = wp.identity(n=3, dtype=float)
    if ln > 1.0e-12:
        N = N / ln
        Wm = Wm - (1.0 - tangent_weight) * wp.outer(N, N)
    if part == 0:
        res = Wm @ (wp.cross(X, n) - pair_m[b, c, p])
        for r in range(3):
            rhs[b, row + r] = -w * res[r]
        # root twist about the pivot
        Xc = X - (M_R[b] @ pivot_rest + M_t[b])
        for k in range(3):
            e = wp.vec3(0.0)
            e[k] = 1.0
            colr = Wm @ wp.cross(wp.cross(e, Xc), n)
            colt = Wm @ wp.cross(e, n)
            for r in range(3):
                A[b, row + r, k] = w * colr[r]
                A[b, row + r, 3 + k] = w * colt[r]
        wp.atomic_add(n_used, b, 1)
        if parts > 1:
            return
    b12 = bary[b, c, py, px]
    bw = wp.vec3(1.0 - b12[0] - b12[1], b12[0], b12[1])
    # A joint's column is linear in the carried point: sum_k ws_k Wm ((a x (Xs_k - p)) x n)
    # = Wm ((a x T) x n) with T = sum_k ws_k (Xs_k - p) over the corners' skin slots whose
    # chain holds the joint, and a segment's slots together add S - W p, with W their
    # weights' sum and S their carried points' weighted sum (one product, _carried_sum). So
    # each of the face's distinct segments (``face_seg``: ~1.5 a face against ~4 weighted
    # slots) walks its chain once, adding its offset, and each joint's column is made once
    # from its T. Parts 1: the offsets are summed in the rows' own entries (three per joint
    # column), then each touched column replaces its T; else the one joint ``own``'s T, the
    # same terms segment by segment, summed from zero
    own = wp.max(part - 1, 0)
    a0 = float(0.0)
    a1 = float(0.0)
    a2 = float(0.0)
    hit = int(0)
    touched = wp.uint64(0)  # parts 1: the joints (below 64) whose T some segment added to
    x0 = rest_vertices[fv[0]]
    x1 = rest_vertices[fv[1]]
    x2 = rest_vertices[fv[2]]
    for g in range(face_seg.shape[1]):
        seg = face_seg[f, g]
        if seg < 0:
            break
        if parts == 1 or on_chain[seg, own] != 0:
            cw = face_seg_w[f, g]
            # a corner's weight as the slot's ws; those not above zero add nothing
            w0 = wp.max(cw[0] * bw[0] * w, 0.0)
            w1 = wp.max(cw[1] * bw[1] * w, 0.0)
            w2 = wp.max(cw[2] * bw[2] * w, 0.0)
            W = w0 + w1 + w2
            if W > 0.0:
                S = _carried_sum(M_R, M_t, R_post, t_post, segment_joint, b, seg, w0 * x0 + w1 * x1 + w2 * x2, W)
                if parts == 1:
                    for k in range(chain.shape[1]):
                        jj = chain[seg, k]
                        if jj < 0:
                            break
                        if jj < 64:
                            touched = touched | (wp.uint64(1) << wp.uint64(jj))
                        d = S - W * point_w[b, jj]
                        A[b, row, 6 + jj] = A[b, row, 6 + jj] + d[0]
                        A[b, row + 1, 6 + jj] = A[b, row + 1, 6 + jj] + d[1]
                        A[b, row + 2, 6 + jj] = A[b, row + 2, 6 + jj] + d[2]
                else:
                    d = S - W * point_w[b, own]
                    a0 = a0 + d[0]
                    a1 = a1 + d[1]
                    a2 = a2 + d[2]
                    hit = 1
    if parts == 1:
        # a column where some segment added (as ``hit`` for one part); joints from 64 on are
        # not in the mask and are all visited (an untouched one's T is zero, its column too)
        for jj in range(axis_w.shape[1]):
            if jj >= 64 or ((touched >> wp.uint64(jj)) & wp.uint64(1)) != wp.uint64(0):
                T = wp.vec3(A[b, row, 6 + jj], A[b, row + 1, 6 + jj], A[b, row + 2, 6 + jj])
                col = Wm @ wp.cross(wp.cross(axis_w[b, jj], T), n)
                for r in range(3):
                    A[b, row + r, 6 + jj] = col[r]
    elif hit != 0:
        col = Wm @ wp.cross(wp.cross(axis_w[b, own], wp.vec3(a0, a1, a2)), n)
        A[b, row, 6 + own] = col[0]
        A[b, row + 1, 6 + own] = col[1]
        A[b, row + 2, 6 + own] = col[2]


@wp.kernel
def normal_equations(
    A: wp.array3d(dtype=wp.float32),  # (B, R, n) constraint rows
    rhs: wp.array2d(dtype=wp.float32),  # (B, R)
    chunk: int,  # rows per thread
    # outputs
    H: wp.array3d(dtype=wp.float32),  # (B, n, n + 1): [A^T A | A^T rhs], upper triangle (accumulated)
):
    """A^T A and A^T rhs of all cameras together (3.1.3). One thread per (problem, row chunk,
    i, j) with j >= i (j = n is the right-hand side); partial sums are added atomically."""
    b, ch, i, j = wp.tid()
    n = A.shape[2]
    if j < i:
        return
    r0 = ch * chunk
    r1 = wp.min(r0 + chunk, A.shape[1])
    acc = float(0.0)
    if j < n:
        for r in range(r0, r1):
            acc += A[b, r, i] * A[b, r, j]
    else:
        for r in range(r0, r1):
            acc += A[b, r, i] * rhs[b, r]
    if acc != 0.0:
        wp.atomic_add(H, b, i, j, acc)


# rows of A that one thread of ``normal_equations_tiled`` walks in turn, so a block's time
# grows with them (128: 66 us a launch for one problem on an H100, bench/NOTES.md section 51)
NE_ROWS = 32
# slices of NE_ROWS rows a block takes, each by its own threads (bench/NOTES.md section 53)
NE_SLICES = 4
# columns of [A | rhs] one thread of it sums (its accumulators, unrolled)
NE_COLS = 8
_vec_ne = wp.types.vector(length=NE_COLS, dtype=wp.float32)


@wp.func
def _rows_live(img_count: wp.array2d(dtype=wp.int32), rim_count: wp.array2d(dtype=wp.int32), b: int,
               n_img: int, n_rim: int, r0: int, r1: int) -> bool:
    """Whether rows r0..r1-1 of problem b's A can hold a pair: camera c's rows are 3 (NI + NR)
    from 3 c (NI + NR), three a pair, its NI image slots first, and ``chain_rows`` writes only
    slots below the camera's image count and rim count (every other row stays zero).
    n_img = n_rim = 0: no counts, every row may."""
    live = bool(False)
    if n_img + n_rim == 0:
        live = True
    else:
        blk = 3 * (n_img + n_rim)
        for c in range(r0 / blk, (r1 - 1) / blk + 1):
            base = c * blk
            top = base + 3 * wp.clamp(img_count[b, c], 0, n_img)
            if wp.max(base, r0) < wp.min(top, r1):
                live = True
            lo = base + 3 * n_img
            top = lo + 3 * wp.clamp(rim_count[b, c], 0, n_rim)
            if wp.max(lo, r0) < wp.min(top, r1):
                live = True
    return live


def ne_layout(T: int, slices: int | None = None) -> tuple[int, int]:
    """(roles, slices) of ``normal_equations_tiled`` for tile size T: a role is one row i of
    H's upper triangle and NE_COLS of its columns; a slice is NE_ROWS of the block's rows.
    A block has roles x slices threads and NE_ROWS x slices rows (``slices`` default
    NE_SLICES, fewer where the threads would pass 1024). ``normal_equations_direct`` is
    one slice of roles threads."""
    roles = ((T + 1 + NE_COLS - 1) // NE_COLS) * T
    want = NE_SLICES if slices is None else int(slices)
    return roles, max(1, min(want, 1024 // roles))


def _tiled_products(T: int, slices: int | None = None):
    """``normal_equations`` for n <= T unknowns by blocks of NE_ROWS x slices rows staged in
    shared memory (the tile shapes are compile-time constants)."""
    W = ((T + 1 + NE_COLS - 1) // NE_COLS) * NE_COLS  # columns of [A | rhs] the roles cover
    ROLES, S = ne_layout(T, slices)
    ROWS = NE_ROWS * S
    HS = T * W  # the block's copy of H, row-major T x W

    @wp.kernel
    def normal_equations_tiled(
        A: wp.array3d(dtype=wp.float32),  # (B, R, n) constraint rows, n <= T
        rhs: wp.array2d(dtype=wp.float32),  # (B, R)
        img_count: wp.array2d(dtype=wp.int32),  # (B, C) image slots in use (with n_img > 0)
        rim_count: wp.array2d(dtype=wp.int32),  # (B, C) rim slots in use
        n_img: int,  # image slots a camera (NI); 0 with n_rim 0: every row may be used
        n_rim: int,  # rim slots a camera (NR)
        # outputs
        H: wp.array3d(dtype=wp.float32),  # (B, n, n + 1): [A^T A | A^T rhs], upper triangle (accumulated)
    ):
        """One block per (problem, ROWS rows), launched by ``wp.launch_tiled`` with ROLES x S
        threads: the rows and their right-hand sides are loaded into shared memory once (one
        coalesced load, where ``normal_equations``' thread per (i, j) read every row of
        columns i and j from global memory: 41 us a launch on an H100 for one problem, 497 us
        for 16, bench/NOTES.md section 51); each thread sums NE_COLS columns j >= i of one row
        i of the upper triangle over one slice of NE_ROWS rows, the slices' sums meet in a
        shared copy of H, and the block adds that to H with one atomic an entry. (A block of
        one slice added its sums straight to H: ~400 blocks' atomics on the same ~400
        entries, a few cache slices' worth of addresses, section 53.) A block whose rows
        cannot hold a pair (``_rows_live``) returns before loading them; inside a block every
        row is summed, so rows of slots past the counts must be zero (as ``chain_rows`` leaves
        them). On the CPU (block width 1) the one thread takes every task in turn."""
        b, ch, lane = wp.tid()
        n = A.shape[2]
        r0 = ch * ROWS
        r1 = wp.min(r0 + ROWS, A.shape[1])
        if not _rows_live(img_count, rim_count, b, n_img, n_rim, r0, r1):
            return
        bd = wp.block_dim()
        a = wp.tile_load(A[b], shape=(ROWS, T), offset=(r0, 0), storage="shared")
        g = wp.tile_load(rhs[b], shape=ROWS, offset=r0, storage="shared")
        hs = wp.tile_zeros(shape=HS, dtype=wp.float32, storage="shared")
        for t0 in range(0, ROLES * S, bd):
            task = t0 + lane
            role = task % ROLES
            i = role % T
            j0 = (role / T) * NE_COLS
            q0 = (task / ROLES) * NE_ROWS
            q1 = wp.min(q0 + NE_ROWS, r1 - r0)
            acc = _vec_ne()
            if task < ROLES * S and i < n and j0 + NE_COLS > i and j0 <= n:
                for r in range(q0, q1):
                    ai = a[r, i]
                    if ai != 0.0:
                        for k in range(NE_COLS):
                            j = j0 + k
                            v = float(0.0)
                            if j < n:
                                v = a[r, j]
                            elif j == n:
                                v = g[r]
                            acc[k] = acc[k] + ai * v
            for k in range(NE_COLS):
                wp.tile_scatter_add(hs, i * W + j0 + k, acc[k], acc[k] != 0.0)
        for e0 in range(0, HS, bd):
            e = e0 + lane
            if e < HS:
                i = e / W
                j = e % W
                if i < n and j >= i and j <= n:
                    v = hs[e]
                    if v != 0.0:
                        wp.atomic_add(H, b, i, j, v)

    return normal_equations_tiled


def _direct_products(T: int):
    """``normal_equations`` for n <= T unknowns by blocks of NE_ROWS rows staged in shared
    memory, each thread adding its sums to H itself (the tile shape is a compile-time
    constant). The batch's kernel: for 16 problems it measured faster than the sliced one
    (bench/NOTES.md section 53); one problem's ~400 blocks all add to the same few hundred
    entries, and there the sliced one halves the time."""
    NJ = (T + 1 + NE_COLS - 1) // NE_COLS  # column blocks of [A | rhs]
    ROLES = NJ * T

    @wp.kernel
    def normal_equations_direct(
        A: wp.array3d(dtype=wp.float32),  # (B, R, n) constraint rows, n <= T
        rhs: wp.array2d(dtype=wp.float32),  # (B, R)
        img_count: wp.array2d(dtype=wp.int32),  # (B, C) image slots in use (with n_img > 0)
        rim_count: wp.array2d(dtype=wp.int32),  # (B, C) rim slots in use
        n_img: int,  # image slots a camera (NI); 0 with n_rim 0: every row may be used
        n_rim: int,  # rim slots a camera (NR)
        # outputs
        H: wp.array3d(dtype=wp.float32),  # (B, n, n + 1): [A^T A | A^T rhs], upper triangle (accumulated)
    ):
        """One block per (problem, NE_ROWS rows), launched by ``wp.launch_tiled``: the rows and
        their right-hand sides are loaded into shared memory once (one coalesced load, where
        ``normal_equations``' thread per (i, j) read every row of columns i and j from global
        memory: 41 us a launch on an H100 for one problem, 497 us for 16, bench/NOTES.md
        section 51), then each thread sums NE_COLS columns j >= i of one row i of the upper
        triangle over them and adds its sums atomically. A block whose rows cannot hold a
        pair (``_rows_live``) returns before loading them; inside a block every row is summed,
        so rows of slots past the counts must be zero (as ``chain_rows`` leaves them). On the
        CPU (block width 1) the one thread takes every (i, column block) in turn."""
        b, ch, lane = wp.tid()
        n = A.shape[2]
        r0 = ch * NE_ROWS
        r1 = wp.min(r0 + NE_ROWS, A.shape[1])
        if not _rows_live(img_count, rim_count, b, n_img, n_rim, r0, r1):
            return
        a = wp.tile_load(A[b], shape=(NE_ROWS, T), offset=(r0, 0), storage="shared")
        g = wp.tile_load(rhs[b], shape=NE_ROWS, offset=r0, storage="shared")
        for role in range(lane, ROLES, wp.block_dim()):
            i = role % T
            j0 = (role / T) * NE_COLS
            if i < n and j0 + NE_COLS > i and j0 <= n:
                acc = _vec_ne()
                for r in range(r1 - r0):
                    ai = a[r, i]
                    if ai != 0.0:
                        for k in range(NE_COLS):
                            j = j0 + k
                            v = float(0.0)
                            if j < n:
                                v = a[r, j]
                            elif j == n:
                                v = g[r]
                            acc[k] = acc[k] + ai * v
                for k in range(NE_COLS):
                    j = j0 + k
                    if j >= i and j <= n and acc[k] != 0.0:
                        wp.atomic_add(H, b, i, j, acc[k])

    return normal_equations_direct


@wp.kernel
def solve_damped(
    H: wp.array3d(dtype=wp.float32),  # (B, n, n + 1) upper triangle + rhs column
    n_used: wp.array(dtype=wp.int32),  # (B,)
    theta: wp.array2d(dtype=wp.float32),  # (B, J) current joint angles
    theta_prior: wp.array2d(dtype=wp.float32),  # (B, J) predicted joint angles
    prior_weight: wp.array(dtype=wp.float32),  # (J,) temporal-smoothness weight per joint
    damping: float,  # Levenberg-Marquardt factor on the diagonal
    damping_abs: float,  # absolute diagonal floor (keeps unobserved joints constant)
    max_step: float,  # largest angle / metre change per step
    M_R: wp.array(dtype=wp.mat33),  # (B,) current root rotation
    M_t: wp.array(dtype=wp.vec3),  # (B,) current root translation
    prior_R: wp.array(dtype=wp.mat33),  # (B,) predicted root rotation
    prior_t: wp.array(dtype=wp.vec3),  # (B,) predicted root translation
    pivot_rest: wp.vec3,  # centre of the root rotation, model frame
    root_weight: wp.vec2,  # temporal prior weights of the root (rotation, translation)
    # outputs
    L: wp.array3d(dtype=wp.float32),  # (B, n, n) scratch: Cholesky factor
    delta: wp.array2d(dtype=wp.float32),  # (B, n) update [omega, v, dtheta]
):
    """Damped normal equations with the temporal prior, solved by Cholesky on the device.
    One thread per problem. The data term is averaged over the correspondences so the
    prior weights do not depend on how many cameras or pixels there are."""
    b = wp.tid()
    n = H.shape[1]
    used = n_used[b]
    scale = 1.0 / float(wp.max(used, 1))
    # assemble H + damping into L (lower triangle), g into delta
    for i in range(n):
        for j in range(i + 1):
            L[b, i, j] = H[b, j, i] * scale
        hii = H[b, i, i] * scale
        L[b, i, i] = hii * (1.0 + damping) + damping_abs
        delta[b, i] = H[b, i, n] * scale
    for jj in range(n - 6):
        wgt = prior_weight[jj]
        L[b, 6 + jj, 6 + jj] = L[b, 6 + jj, 6 + jj] + wgt
        delta[b, 6 + jj] = delta[b, 6 + jj] + wgt * (theta_prior[b, jj] - theta[b, jj])
    # root prior: the rotation to the predicted one (small-angle rotation vector) and the
    # move of the pivot to its predicted place; it pins directions no camera constrains
    # (depth along the optical axis of a single camera, paper Fig. 16)
    Rd = prior_R[b] @ wp.transpose(M_R[b])
    rv = 0.5 * wp.vec3(Rd[2, 1] - Rd[1, 2], Rd[0, 2] - Rd[2, 0], Rd[1, 0] - Rd[0, 1])
    tv = (prior_R[b] @ pivot_rest + prior_t[b]) - (M_R[b] @ pivot_rest + M_t[b])
    for k in range(3):
        L[b, k, k] = L[b, k, k] + root_weight[0]
        delta[b, k] = delta[b, k] + root_weight[0] * rv[k]
        L[b, 3 + k, 3 + k] = L[b, 3 + k, 3 + k] + root_weight[1]
        delta[b, 3 + k] = delta[b, 3 + k] + root_weight[1] * tv[k]
    # Cholesky in place (lower)
    for k in range(n):
        s = L[b, k, k]
        for q in range(k):
            s -= L[b, k, q] * L[b, k, q]
        s = wp.sqrt(wp.max(s, 1.0e-20))
        L[b, k, k] = s
        for i in range(k + 1, n):
            v = L[b, i, k]
            for q in range(k):
                v -= L[b, i, q] * L[b, k, q]
            L[b, i, k] = v / s
    # forward substitution L y = g
    for i in range(n):
        v = delta[b, i]
        for q in range(i):
            v -= L[b, i, q] * delta[b, q]
        delta[b, i] = v / L[b, i, i]
    # back substitution L^T x = y
    for ii in range(n):
        i = n - 1 - ii
        v = delta[b, i]
        for q in range(i + 1, n):
            v -= L[b, q, i] * delta[b, q]
        delta[b, i] = v / L[b, i, i]
    for i in range(n):
        delta[b, i] = wp.clamp(delta[b, i], -max_step, max_step)


# padded sizes of the tiled solve (CUDA): the smallest that holds the model's degrees of
# freedom (upper_torso's 26 in 32, full_body's 38 in 64); models of up to TILE_DOFS
TILE_SIZES = (32, 64)
TILE_DOFS = wp.constant(TILE_SIZES[-1])


@wp.kernel
def assemble_damped(
    H: wp.array3d(dtype=wp.float32),  # (B, n, n + 1) upper triangle + rhs column
    n_used: wp.array(dtype=wp.int32),  # (B,)
    theta: wp.array2d(dtype=wp.float32),  # (B, J)
    theta_prior: wp.array2d(dtype=wp.float32),  # (B, J)
    prior_weight: wp.array(dtype=wp.float32),  # (J,)
    damping: float,
    damping_abs: float,
    M_R: wp.array(dtype=wp.mat33),  # (B,)
    M_t: wp.array(dtype=wp.vec3),  # (B,)
    prior_R: wp.array(dtype=wp.mat33),  # (B,)
    prior_t: wp.array(dtype=wp.vec3),  # (B,)
    pivot_rest: wp.vec3,
    root_weight: wp.vec2,
    # outputs
    A: wp.array3d(dtype=wp.float32),  # (B, T, T) the damped system, padded by identity (T: a TILE_SIZES)
    g: wp.array2d(dtype=wp.float32),  # (B, T) its right-hand side, padded by 0
):
    """The system that ``solve_damped`` factors (same terms, full symmetric matrix), for the
    tiled solve. One thread per (problem, row, column): a thread per row walking its T
    columns waited out each load of H in turn (18 us a launch on an H100 for 32 x 32,
    bench/NOTES.md section 51); the diagonal's thread also writes the right-hand side."""
    b, i, j = wp.tid()
    n = H.shape[1]
    if i >= n:
        v = float(0.0)
        if j == i:
            v = 1.0
            g[b, i] = 0.0
        A[b, i, j] = v
        return
    scale = 1.0 / float(wp.max(n_used[b], 1))
    if j != i:
        v = float(0.0)
        if j < i:
            v = H[b, j, i] * scale
        elif j < n:
            v = H[b, i, j] * scale
        A[b, i, j] = v
        return
    diag = H[b, i, i] * scale * (1.0 + damping) + damping_abs
    rhs = H[b, i, n] * scale
    if i >= 6:
        wgt = prior_weight[i - 6]
        diag += wgt
        rhs += wgt * (theta_prior[b, i - 6] - theta[b, i - 6])
    else:
        Rd = prior_R[b] @ wp.transpose(M_R[b])
        rv = 0.5 * wp.vec3(Rd[2, 1] - Rd[1, 2], Rd[0, 2] - Rd[2, 0], Rd[1, 0] - Rd[0, 1])
        tv = (prior_R[b] @ pivot_rest + prior_t[b]) - (M_R[b] @ pivot_rest + M_t[b])
        if i < 3:
            diag += root_weight[0]
            rhs += root_weight[0] * rv[i]
        else:
            diag += root_weight[1]
            rhs += root_weight[1] * tv[i - 3]
    A[b, i, i] = diag
    g[b, i] = rhs


@wp.func
def _clamp_abs(v: float, m: float) -> float:
    return wp.clamp(v, -m, m)


def _tiled_solver(T: int):
    """The tiled solve of a T x T padded system (the tile shape is a compile-time constant)."""

    @wp.kernel
    def solve_tiled(
        A: wp.array3d(dtype=wp.float32),  # (B, T, T) from assemble_damped
        g: wp.array2d(dtype=wp.float32),  # (B, T)
        max_step: float,
        apply: int,  # 1: apply the step as update_pose does (the arguments below); 0: delta only
        pivot_rest: wp.vec3,
        joint_axis: wp.array(dtype=wp.vec3),  # (J,)
        joint_group: wp.array(dtype=wp.int32),  # (J,)
        joint_limits: wp.array2d(dtype=wp.float32),  # (J, 2)
        # outputs
        delta: wp.array2d(dtype=wp.float32),  # (B, T) update (padding 0)
        M_R: wp.array(dtype=wp.mat33),  # (B,) with apply: updated in place
        M_t: wp.array(dtype=wp.vec3),  # (B,)
        theta: wp.array2d(dtype=wp.float32),  # (B, J)
        step_norm: wp.array(dtype=wp.float32),  # (B,)
    ):
        """Cholesky solve of the damped system by one thread block per problem (cooperative
        tile Cholesky: cuSolverDx where Warp has it). Launched with ``wp.launch_tiled``. With
        ``apply`` the block then applies the step (``update_pose``'s roles, the same
        functions, the step read from shared memory): one launch less an iteration (the
        separate kernel was ~10 us an ICP iteration on an H100/H200, bench/NOTES.md
        section 53)."""
        b, lane = wp.tid()
        a = wp.tile_load(A[b], shape=(T, T))
        r = wp.tile_load(g[b], shape=T)
        L = wp.tile_cholesky(a)
        x = wp.tile_cholesky_solve(L, r)
        m = wp.tile_ones(shape=T, dtype=float) * max_step
        xs = wp.tile_map(_clamp_abs, x, m)
        wp.tile_store(delta[b], xs)
        if apply != 0:
            d = wp.tile_zeros(shape=T, dtype=wp.float32, storage="shared")
            wp.tile_assign(d, xs, offset=(0,))
            J = theta.shape[1]
            for j in range(lane, J + 1, wp.block_dim()):
                if j == J:
                    _update_root(b, wp.vec3(d[0], d[1], d[2]), wp.vec3(d[3], d[4], d[5]), pivot_rest, M_R, M_t)
                    mx = float(0.0)
                    for i in range(T):
                        mx = wp.max(mx, wp.abs(d[i]))
                    step_norm[b] = mx
                elif joint_group[j] == j:
                    gr = _joint_is_group(j, joint_group)
                    d2 = float(0.0)
                    d3 = float(0.0)
                    if gr != 0:
                        d2 = d[7 + j]
                        d3 = d[8 + j]
                    _update_joint(b, j, gr, d[6 + j], d2, d3, joint_axis, joint_limits, theta)

    return solve_tiled


# one kernel per tile size: a 64-wide tile for upper_torso's 26 unknowns was 50 us a solve on
# an H200, most of it the factorisation's 64 column steps
solve_tiled_by_size = {T: _tiled_solver(T) for T in TILE_SIZES}
solve_tiled = solve_tiled_by_size[TILE_SIZES[-1]]
# the normal equations by blocks of rows in shared memory, one kernel per tile size: sliced
# blocks summing in a shared H (one problem), and blocks adding to H directly (batches)
normal_equations_by_size = {T: _tiled_products(T) for T in TILE_SIZES}
normal_equations_direct_by_size = {T: _direct_products(T) for T in TILE_SIZES}


@wp.func
def _axis_rotation(a: wp.vec3, angle: float) -> wp.mat33:
    return exp_so3(a * angle)


@wp.func
def _update_root(b: int, w: wp.vec3, v: wp.vec3, pivot_rest: wp.vec3, M_R: wp.array(dtype=wp.mat33),
                 M_t: wp.array(dtype=wp.vec3)):
    """Root M <- exp(xi^) M about the pivot (3.9), xi = (w, v)."""
    Rw = exp_so3(w)
    c = M_R[b] @ pivot_rest + M_t[b]
    M_R[b] = Rw @ M_R[b]
    M_t[b] = Rw @ (M_t[b] - c) + c + v


@wp.func
def _joint_is_group(j: int, joint_group: wp.array(dtype=wp.int32)) -> int:
    """1 where joint j is the first of a three-axis group (j, j + 1, j + 2)."""
    if j + 2 < joint_group.shape[0]:
        if joint_group[j + 1] == j and joint_group[j + 2] == j:
            return 1
    return 0


@wp.func
def _update_joint(b: int, j: int, is_group: int, d1: float, d2: float, d3: float,
                  joint_axis: wp.array(dtype=wp.vec3), joint_limits: wp.array2d(dtype=wp.float32),
                  theta: wp.array2d(dtype=wp.float32)):
    """Joint j's step (d1; a group's d1, d2, d3 for j, j + 1, j + 2): clamped to its limits,
    a group by a rotation increment about its rest axes."""
    if is_group == 0:
        theta[b, j] = wp.clamp(theta[b, j] + d1, joint_limits[j, 0], joint_limits[j, 1])
        return
    a1 = joint_axis[j]
    a2 = joint_axis[j + 1]
    a3 = joint_axis[j + 2]
    Rl = (
        _axis_rotation(a1, theta[b, j])
        @ _axis_rotation(a2, theta[b, j + 1])
        @ _axis_rotation(a3, theta[b, j + 2])
    )
    inc = a1 * d1 + a2 * d2 + a3 * d3
    Rn = exp_so3(inc) @ Rl
    Bm = wp.matrix_from_cols(a1, a2, a3)
    Rp = wp.transpose(Bm) @ Rn @ Bm  # = Rx(t1) Ry(t2) Rz(t3)
    t2 = wp.asin(wp.clamp(Rp[0, 2], -1.0, 1.0))
    t1 = wp.atan2(-Rp[1, 2], Rp[2, 2])
    t3 = wp.atan2(-Rp[0, 1], Rp[0, 0])
    theta[b, j] = wp.clamp(t1, joint_limits[j, 0], joint_limits[j, 1])
    theta[b, j + 1] = wp.clamp(t2, joint_limits[j + 1, 0], joint_limits[j + 1, 1])
    theta[b, j + 2] = wp.clamp(t3, joint_limits[j + 2, 0], joint_limits[j + 2, 1])


@wp.kernel
def update_pose(
    delta: wp.array2d(dtype=wp.float32),  # (B, n)
    pivot_rest: wp.vec3,  # centre of the root rotation in the model frame
    joint_axis: wp.array(dtype=wp.vec3),  # (J,) rest axes
    joint_group: wp.array(dtype=wp.int32),  # (J,) first joint of the 3-axis group, or self
    joint_limits: wp.array2d(dtype=wp.float32),  # (J, 2) radians
    # outputs (updated in place)
    M_R: wp.array(dtype=wp.mat33),  # (B,) root rotation
    M_t: wp.array(dtype=wp.vec3),  # (B,) root translation
    theta: wp.array2d(dtype=wp.float32),  # (B, J)
    step_norm: wp.array(dtype=wp.float32),  # (B,) max |delta| of this update
):
    """Apply one linear step: root M <- exp(xi^) M about the pivot (3.9), revolute joints
    theta + dtheta clamped to their limits, three-axis groups by a rotation increment about
    their rest axes re-expressed as the group's three angles (no gimbal lock in the solve).
    One thread per (problem, joint + 1): thread J takes the root and the step's norm, thread
    j < J joint j when it is a single joint or the first of a three-axis group (the group's
    other members return). One thread a problem walking every joint waited out each joint's
    loads in turn (17 us a launch on an H100, bench/NOTES.md section 51). CUDA's tiled solve
    applies the same step itself (``solve_tiled``'s ``apply``)."""
    b, j = wp.tid()
    J = theta.shape[1]
    if j == J:
        _update_root(b, wp.vec3(delta[b, 0], delta[b, 1], delta[b, 2]), wp.vec3(delta[b, 3], delta[b, 4], delta[b, 5]),
                     pivot_rest, M_R, M_t)
        # four running maxima, so that four loads are in flight at a time (max is exact:
        # the same norm as one running maximum)
        n = delta.shape[1]
        m0 = float(0.0)
        m1 = float(0.0)
        m2 = float(0.0)
        m3 = float(0.0)
        n4 = n - n % 4
        for i in range(0, n4, 4):
            m0 = wp.max(m0, wp.abs(delta[b, i]))
            m1 = wp.max(m1, wp.abs(delta[b, i + 1]))
            m2 = wp.max(m2, wp.abs(delta[b, i + 2]))
            m3 = wp.max(m3, wp.abs(delta[b, i + 3]))
        for i in range(n4, n):
            m0 = wp.max(m0, wp.abs(delta[b, i]))
        step_norm[b] = wp.max(wp.max(m0, m1), wp.max(m2, m3))
        return
    if joint_group[j] != j:
        return  # members 2 and 3 are handled with their group's first joint
    g = _joint_is_group(j, joint_group)
    d2 = float(0.0)
    d3 = float(0.0)
    if g != 0:
        d2 = delta[b, 7 + j]
        d3 = delta[b, 8 + j]
    _update_joint(b, j, g, delta[b, 6 + j], d2, d3, joint_axis, joint_limits, theta)


@wp.kernel
def icp_continue(
    step_norm: wp.array(dtype=wp.float32),  # (B,) from update_pose
    active: wp.array(dtype=wp.int32),  # (B,) 1 where a problem's update counts for the stop
    tol: wp.float64,  # rad / m
    start: int,  # > 0: the iteration just run; 0: the one after counter's
    n_total: int,  # iterations of the schedule
    # in and out
    counter: wp.array(dtype=wp.int32),  # (1,) iterations run so far
    go: wp.array(dtype=wp.int32),  # (1,) 1: run another iteration (a while node's condition)
):
    """The ICP's stop rule after an iteration, on the device, so that a captured schedule
    can end early (``wp.capture_while``): count the iteration; stop after the last one or,
    at every third, once every active problem's update is below ``tol`` (NaN counts as not
    converged, as NumPy's max does). One thread."""
    it = start
    if start == 0:
        it = counter[0] + 1
    counter[0] = it
    keep = int(1)
    if it >= n_total:
        keep = 0
    elif it % 3 == 0:
        done = int(1)
        for b in range(step_norm.shape[0]):
            if active[b] != 0:
                s = step_norm[b]
                if wp.isnan(s) or wp.float64(s) >= tol:
                    done = 0
        if done == 1:
            keep = 0
    go[0] = keep
