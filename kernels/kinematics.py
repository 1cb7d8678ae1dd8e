"""Posing along kinematic chains (paper 3.9-3.11, 4.21) with pose-steered morphs (4.23-4.28).

Four kernels, all batched over poses ``B``:

* :func:`morph_weights` -- one thread per (pose, morph): the morphs' weights (4.26), read by
  the three below.
* :func:`joint_transforms` -- one thread per (pose, joint): walks the joint's chain from the
  root motion, ``T_post[j] = M exp(theta_1 xi_1) ... exp(theta_j xi_j)``, and writes the
  world axis / point of the joint (4.21) and the axis a solver uses for three-axis groups.
* :func:`pose_vertices` -- one thread per (pose, vertex): morph offsets, then the linear
  blend of the segment transforms (rigid skinning = one weight of 1).
* :func:`pose_centres` -- one thread per (pose, centre).

Joint points may move with morphs (shoulder migration): ``q_j(theta) = q_j + sum_m w_m dq_mj``.
The NumPy reference is ``mocap.model.body.pose``; the host driver ``mocap.model.poser.Poser``.
Rigid motions are (R: mat33, t: vec3) pairs.
"""

import warp as wp

from mocap.kernels.common import exp_so3

# forward launches only (nothing differentiates through these kernels): no adjoint code
# to compile, about half of a cold compile
wp.set_module_options({"enable_backward": False})


@wp.func
def morph_weight(
    theta: wp.array2d(dtype=wp.float32),  # (B, J) radians
    pose: int,
    dof: int,
    angle_range: wp.vec2,
    weighting: int,
) -> float:
    """omega(t), t = clip((theta[dof] - a0) / (a1 - a0), 0, 1); weighting 0 linear, 1 sqrt, 2 square (4.26)."""
    t = (theta[pose, dof] - angle_range[0]) / (angle_range[1] - angle_range[0])
    t = wp.clamp(t, 0.0, 1.0)
    if weighting == 1:
        return wp.sqrt(t)
    if weighting == 2:
        return t * t
    return t


@wp.kernel
def morph_weights(
    theta: wp.array2d(dtype=wp.float32),  # (B, J) radians
    n_morph: int,
    morph_dof: wp.array(dtype=wp.int32),  # (nM,)
    morph_range: wp.array(dtype=wp.vec2),  # (nM,) radians
    morph_weighting: wp.array(dtype=wp.int32),  # (nM,)
    # outputs
    weights: wp.array2d(dtype=wp.float32),  # (B, slots) omega of each morph, 0 past n_morph
):
    """One thread per (pose, morph slot): the morph's weight (4.26), once for every joint
    and vertex that reads it (each chain step of ``joint_transforms`` made its own, four
    dependent loads a morph, ~37 us a launch on an H200 for 20 threads)."""
    pose, m = wp.tid()
    w = float(0.0)
    if m < n_morph:
        w = morph_weight(theta, pose, morph_dof[m], morph_range[m], morph_weighting[m])
    weights[pose, m] = w


@wp.func
def morphed_point(
    joint_point: wp.array(dtype=wp.vec3),  # (J,) metres
    joint: int,
    weights: wp.array2d(dtype=wp.float32),  # (B, slots) from morph_weights
    pose: int,
    n_morph: int,
    morph_joint_offset: wp.array2d(dtype=wp.vec3),  # (nM, J)
) -> wp.vec3:
    q = joint_point[joint]
    for m in range(n_morph):
        q = q + weights[pose, m] * morph_joint_offset[m, joint]
    return q


@wp.kernel
def joint_transforms(
    M_R: wp.array(dtype=wp.mat33),  # (B,) root rotation
    M_t: wp.array(dtype=wp.vec3),  # (B,) root translation, metres
    theta: wp.array2d(dtype=wp.float32),  # (B, J) radians
    joint_axis: wp.array(dtype=wp.vec3),  # (J,) unit rest axes
    joint_point: wp.array(dtype=wp.vec3),  # (J,) rest points, metres
    joint_chain: wp.array2d(dtype=wp.int32),  # (J, D) root .. joint, -1 padded
    joint_group: wp.array(dtype=wp.int32),  # (J,) first joint of the joint's group
    n_morph: int,
    weights: wp.array2d(dtype=wp.float32),  # (B, slots) from morph_weights
    morph_joint_offset: wp.array2d(dtype=wp.vec3),  # (nM, J) metres
    # outputs
    R_post: wp.array2d(dtype=wp.mat33),  # (B, J) rotation after the joint
    t_post: wp.array2d(dtype=wp.vec3),  # (B, J) translation after the joint, metres
    axes: wp.array2d(dtype=wp.vec3),  # (B, J) world axis R_pre a_j (4.21)
    points: wp.array2d(dtype=wp.vec3),  # (B, J) world point T_pre q_j, metres
    solver_axes: wp.array2d(dtype=wp.vec3),  # (B, J) R_pre[group first] a_j
):
    """One thread per (pose, joint): walk the chain, product of exponentials (3.11)."""
    pose, joint = wp.tid()
    R = M_R[pose]
    t = M_t[pose]
    R_pre = R
    t_pre = t
    R_first = R
    q_own = joint_point[joint]
    first = joint_group[joint]
    for d in range(joint_chain.shape[1]):
        k = joint_chain[joint, d]
        if k >= 0:
            if k == first:
                R_first = R
            q = morphed_point(joint_point, k, weights, pose, n_morph, morph_joint_offset)
            if k == joint:
                R_pre = R
                t_pre = t
                q_own = q
            Rk = exp_so3(joint_axis[k] * theta[pose, k])
            # exp(theta xi) with xi = (a, -a x q) is (Rk, (I - Rk) q) (3.9)
            t = R @ (q - Rk @ q) + t
            R = R @ Rk
    R_post[pose, joint] = R
    t_post[pose, joint] = t
    axes[pose, joint] = R_pre @ joint_axis[joint]
    points[pose, joint] = R_pre @ q_own + t_pre
    solver_axes[pose, joint] = R_first @ joint_axis[joint]


@wp.kernel
def pose_vertices(
    rest: wp.array(dtype=wp.vec3),  # (V,) rest vertices, metres
    skin_index: wp.array2d(dtype=wp.int32),  # (V, K) segment of each weight
    skin_weight: wp.array2d(dtype=wp.float32),  # (V, K) weights, rows sum to 1
    segment_joint: wp.array(dtype=wp.int32),  # (S,) last joint moving the segment, -1 = M
    M_R: wp.array(dtype=wp.mat33),  # (B,)
    M_t: wp.array(dtype=wp.vec3),  # (B,)
    R_post: wp.array2d(dtype=wp.mat33),  # (B, J)
    t_post: wp.array2d(dtype=wp.vec3),  # (B, J)
    n_morph: int,
    weights: wp.array2d(dtype=wp.float32),  # (B, slots) from morph_weights
    morph_vertex_offset: wp.array2d(dtype=wp.vec3),  # (nM, V) metres
    # outputs
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) world, metres
):
    """One thread per (pose, vertex): morphs (4.26, 4.28), then blended segment motions."""
    pose, vertex = wp.tid()
    x = rest[vertex]
    for m in range(n_morph):
        x = x + weights[pose, m] * morph_vertex_offset[m, vertex]
    out = wp.vec3(0.0, 0.0, 0.0)
    for k in range(skin_index.shape[1]):
        wk = skin_weight[vertex, k]
        if wk > 0.0:
            j = segment_joint[skin_index[vertex, k]]
            if j < 0:
                out = out + wk * (M_R[pose] @ x + M_t[pose])
            else:
                out = out + wk * (R_post[pose, j] @ x + t_post[pose, j])
    vertices[pose, vertex] = out


@wp.kernel
def pose_centres(
    centre_rest: wp.array(dtype=wp.vec3),  # (N,) metres
    centre_segment: wp.array(dtype=wp.int32),  # (N,) carrying segment
    centre_joint: wp.array(dtype=wp.int32),  # (N,) joint whose (morphed) point it is, -1
    segment_joint: wp.array(dtype=wp.int32),  # (S,)
    joint_point: wp.array(dtype=wp.vec3),  # (J,)
    M_R: wp.array(dtype=wp.mat33),  # (B,)
    M_t: wp.array(dtype=wp.vec3),  # (B,)
    R_post: wp.array2d(dtype=wp.mat33),  # (B, J)
    t_post: wp.array2d(dtype=wp.vec3),  # (B, J)
    n_morph: int,
    weights: wp.array2d(dtype=wp.float32),  # (B, slots) from morph_weights
    morph_joint_offset: wp.array2d(dtype=wp.vec3),  # (nM, J)
    # outputs
    centres: wp.array2d(dtype=wp.vec3),  # (B, N) world, metres
):
    """One thread per (pose, centre)."""
    pose, centre = wp.tid()
    c = centre_rest[centre]
    jc = centre_joint[centre]
    if jc >= 0:
        c = morphed_point(joint_point, jc, weights, pose, n_morph, morph_joint_offset)
    j = segment_joint[centre_segment[centre]]
    if j < 0:
        centres[pose, centre] = M_R[pose] @ c + M_t[pose]
    else:
        centres[pose, centre] = R_post[pose, j] @ c + t_post[pose, j]


# The four kernels above as one launch (``pose_all``): a block per (pose, POSE_ITEMS vertices
# and centres), each block making the morph weights and the chain's transforms in shared
# memory before posing its items. On CUDA the four were ~41 us an ICP iteration for one
# pose, mostly their dependent loads one after the other (bench/NOTES.md section 53).
POSE_BLOCK = 256  # threads a block on CUDA
POSE_ITEMS = 256  # vertices (then centres) a block
POSE_MAX_JOINTS = 64  # models with more joints, or more morphs, use the four kernels
POSE_MAX_MORPHS = 16


def _has_builtin(name: str) -> bool:
    """Whether this Warp's kernels know the built-in ``name`` (kernel built-ins are not
    attributes of the ``warp`` module)."""
    try:
        from warp._src.context import builtin_functions
    except ImportError:  # an older layout
        from warp.context import builtin_functions
    return name in builtin_functions


HAS_POSE_ALL = _has_builtin("tile_scatter_masked")  # Warp >= 1.18


if HAS_POSE_ALL:

    @wp.kernel
    def pose_all(
        M_R: wp.array(dtype=wp.mat33),  # (B,)
        M_t: wp.array(dtype=wp.vec3),  # (B,)
        theta: wp.array2d(dtype=wp.float32),  # (B, J) radians
        joint_axis: wp.array(dtype=wp.vec3),  # (J,) J <= POSE_MAX_JOINTS
        joint_point: wp.array(dtype=wp.vec3),  # (J,)
        joint_chain: wp.array2d(dtype=wp.int32),  # (J, D)
        joint_group: wp.array(dtype=wp.int32),  # (J,)
        n_morph: int,  # <= POSE_MAX_MORPHS
        morph_dof: wp.array(dtype=wp.int32),
        morph_range: wp.array(dtype=wp.vec2),
        morph_weighting: wp.array(dtype=wp.int32),
        morph_joint_offset: wp.array2d(dtype=wp.vec3),  # (nM, J)
        morph_vertex_offset: wp.array2d(dtype=wp.vec3),  # (nM, V)
        rest: wp.array(dtype=wp.vec3),  # (V,)
        skin_index: wp.array2d(dtype=wp.int32),  # (V, K)
        skin_weight: wp.array2d(dtype=wp.float32),  # (V, K)
        segment_joint: wp.array(dtype=wp.int32),  # (S,)
        centre_rest: wp.array(dtype=wp.vec3),  # (N,)
        centre_segment: wp.array(dtype=wp.int32),  # (N,)
        centre_joint: wp.array(dtype=wp.int32),  # (N,)
        # outputs
        R_post: wp.array2d(dtype=wp.mat33),  # (B, J)
        t_post: wp.array2d(dtype=wp.vec3),  # (B, J)
        axes: wp.array2d(dtype=wp.vec3),  # (B, J)
        points: wp.array2d(dtype=wp.vec3),  # (B, J)
        solver_axes: wp.array2d(dtype=wp.vec3),  # (B, J)
        vertices: wp.array2d(dtype=wp.vec3),  # (B, V)
        centres: wp.array2d(dtype=wp.vec3),  # (B, N)
    ):
        """``morph_weights``, ``joint_transforms``, ``pose_vertices`` and ``pose_centres`` in
        one launch (``wp.launch_tiled``, dim (B, blocks)), the same values bit for bit: a
        block makes the weights (4.26) and every joint's own motion, walks each joint's
        chain over them by the same products as ``joint_transforms`` (3.9-3.11), and poses
        its POSE_ITEMS vertices and centres (4.28) from the results in shared memory;
        block 0 writes the joints' outputs. Every thread takes part in each shared write
        (``tile_scatter_masked`` holds the block's barrier). On the CPU (block width 1)
        the one thread takes every role in turn."""
        pose, blk, lane = wp.tid()
        bd = wp.block_dim()
        J = joint_axis.shape[0]
        V = rest.shape[0]
        N = centre_rest.shape[0]
        R = M_R[pose]
        t = M_t[pose]
        w_tile = wp.tile_zeros(shape=POSE_MAX_MORPHS, dtype=wp.float32, storage="shared")
        for r in range((POSE_MAX_MORPHS + bd - 1) // bd):
            m = r * bd + lane
            w = float(0.0)
            if m < n_morph:
                w = morph_weight(theta, pose, morph_dof[m], morph_range[m], morph_weighting[m])
            wp.tile_scatter_masked(w_tile, m, w, m < POSE_MAX_MORPHS)
        # each joint's (morphed) point q and own motion exp(theta_j xi_j) = (Rk, q - Rk q)
        # (3.9) at once, into shared memory; then each joint's thread walks its chain from
        # the root over them, the chain walk's products (joint_transforms) without its loads
        # and exponentials inside (a depth at a time with a barrier each was 17.8 us a launch
        # on an H100); the joints' outputs and the centres read the same points
        qs = wp.tile_zeros(shape=POSE_MAX_JOINTS, dtype=wp.vec3, storage="shared")
        Rl = wp.tile_zeros(shape=POSE_MAX_JOINTS, dtype=wp.mat33, storage="shared")
        tl = wp.tile_zeros(shape=POSE_MAX_JOINTS, dtype=wp.vec3, storage="shared")
        rounds = (J + bd - 1) // bd
        for r in range(rounds):
            j = r * bd + lane
            q = wp.vec3(0.0, 0.0, 0.0)
            Rk = wp.identity(n=3, dtype=float)
            tk = wp.vec3(0.0, 0.0, 0.0)
            if j < J:
                q = joint_point[j]
                for m in range(n_morph):
                    q = q + w_tile[m] * morph_joint_offset[m, j]
                Rk = exp_so3(joint_axis[j] * theta[pose, j])
                tk = q - Rk @ q
            wp.tile_scatter_masked(qs, j, q, j < J)
            wp.tile_scatter_masked(Rl, j, Rk, j < J)
            wp.tile_scatter_masked(tl, j, tk, j < J)
        Rs = wp.tile_zeros(shape=POSE_MAX_JOINTS, dtype=wp.mat33, storage="shared")
        ts = wp.tile_zeros(shape=POSE_MAX_JOINTS, dtype=wp.vec3, storage="shared")
        for r in range(rounds):
            j = r * bd + lane
            Rw = R
            tw = t
            if j < J:
                R_pre = R
                t_pre = t
                R_first = R
                first = joint_group[j]
                for d in range(joint_chain.shape[1]):
                    k = joint_chain[j, d]
                    if k >= 0:
                        if k == first:
                            R_first = Rw
                        if k == j:
                            R_pre = Rw
                            t_pre = tw
                        tw = Rw @ tl[k] + tw
                        Rw = Rw @ Rl[k]
                if blk == 0:
                    R_post[pose, j] = Rw
                    t_post[pose, j] = tw
                    axes[pose, j] = R_pre @ joint_axis[j]
                    points[pose, j] = R_pre @ qs[j] + t_pre
                    solver_axes[pose, j] = R_first @ joint_axis[j]
            wp.tile_scatter_masked(Rs, j, Rw, j < J)
            wp.tile_scatter_masked(ts, j, tw, j < J)
        i0 = blk * POSE_ITEMS
        for i in range(i0 + lane, wp.min(i0 + POSE_ITEMS, V + N), bd):
            if i < V:
                x = rest[i]
                for m in range(n_morph):
                    x = x + w_tile[m] * morph_vertex_offset[m, i]
                out = wp.vec3(0.0, 0.0, 0.0)
                for k in range(skin_index.shape[1]):
                    wk = skin_weight[i, k]
                    if wk > 0.0:
                        j = segment_joint[skin_index[i, k]]
                        if j < 0:
                            out = out + wk * (R @ x + t)
                        else:
                            out = out + wk * (Rs[j] @ x + ts[j])
                vertices[pose, i] = out
            else:
                c = i - V
                x = centre_rest[c]
                jc = centre_joint[c]
                if jc >= 0:
                    x = qs[jc]
                j = segment_joint[centre_segment[c]]
                if j < 0:
                    centres[pose, c] = R @ x + t
                else:
                    centres[pose, c] = Rs[j] @ x + ts[j]
