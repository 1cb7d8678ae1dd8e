"""Constraint rows, normal equations, solve and update of kinematic chains (3.1.3, 3.2)."""

import dataclasses

import numpy as np
import pytest
import warp as wp

from mocap import geometry
from mocap.kernels import constraints as kc
from mocap.model import apply_update, load_model, pose
from mocap.pose import chain_rows_numpy, solve_damped_numpy, update_root_numpy

# finite differences of float64 residuals: relative 1e-3 is the bound
_FD_REL = 1e-3
# float32 kernels against float64 references on metre-scale rows
_F32_ROWS = 2e-5


def _model(skinning):
    # morph offsets are held fixed within one linear step, so compare without morphs
    return dataclasses.replace(load_model("upper_torso").with_skinning(skinning), morphs=[])


def _random_pose(model, rng, spread=0.5):
    lim = model.joint_limits.astype(np.float64)
    mid, half = lim.mean(axis=1), 0.5 * (lim[:, 1] - lim[:, 0])
    theta = mid + spread * half * rng.uniform(-1, 1, model.n_joints)
    M = geometry.exp_twist(np.concatenate([rng.normal(0, 0.5, 3), rng.normal(0, 0.3, 3)]))
    return M, theta


def _setup(model, rng, n=60):
    M, theta = _random_pose(model, rng)
    posed = pose(model, M, theta)
    faces = rng.choice(np.flatnonzero(~model.face_open.astype(bool)), n, replace=False)
    bary = rng.dirichlet([2, 2, 2], n)
    n_dir = rng.normal(size=(n, 3))
    n_dir /= np.linalg.norm(n_dir, axis=1, keepdims=True)
    origin = rng.normal(0, 2.0, (n, 3))
    m = np.cross(origin, n_dir)
    return M, theta, posed, faces, bary, n_dir, m


def _point(model, M, theta, faces, bary):
    V = pose(model, M, theta).vertices
    return np.einsum("ni,nij->nj", bary, V[model.faces[faces]])


def _rows(model, M, theta, posed, faces, bary, n_dir, m, pivot):
    n = len(faces)
    X = _point(model, M, theta, faces, bary)
    idx, w = model.effective_skin()
    return chain_rows_numpy(
        np.arange(n)[None], n_dir[None], m[None], np.zeros((1, n)), np.array([1.0]), np.array([1.0]),
        X[None], faces[None], bary[None], model.faces, model.face_open, model.rest_vertices,
        posed.T_segment, idx, w, model.chain, posed.solver_axes, posed.points, pivot, model.n_dofs)


@pytest.mark.parametrize("skinning", ["rigid", "blend"])
def test_rows_equal_finite_differences(skinning, rng):
    model = _model(skinning)
    M, theta, posed, faces, bary, n_dir, m = _setup(model, rng)
    pivot = geometry.transform_points(M, model.rest_vertices.mean(axis=0))
    A, r, used = _rows(model, M, theta, posed, faces, bary, n_dir, m, pivot)
    assert used == len(faces)
    T = np.eye(4)
    T[:3, 3] = pivot

    def residual(delta):
        # the root step is a twist about the pivot, as update_pose applies it
        Mn = update_root_numpy(M, delta, pivot)
        _, th = apply_update(model, M, theta, np.concatenate([np.zeros(6), delta[6:]]))
        X = _point(model, Mn, th, faces, bary)
        return (np.cross(X, n_dir) - m).reshape(-1)

    eps = 1e-4  # large enough that the ~3e-8 rad decomposition round-off stays below 1e-3
    fd = np.zeros_like(A)
    for d in range(model.n_dofs):
        e = np.zeros(model.n_dofs)
        e[d] = eps
        fd[:, d] = (residual(e) - residual(-e)) / (2 * eps)
    np.testing.assert_allclose(-r, residual(np.zeros(model.n_dofs)), atol=2e-6)  # float32 group axes: decomposition round-off ~3e-8 rad
    scale = np.abs(fd).max(axis=0) + 1e-12
    err = np.abs(A - fd).max(axis=0) / scale
    assert err.max() < _FD_REL, f"worst DOF {model.dof_names[int(np.argmax(err))]}: {err.max():.2e}"


def test_one_step_recovers_small_perturbation(rng):
    model = _model("blend")
    M_true, th_true = _random_pose(model, rng, spread=0.3)
    faces = rng.choice(np.flatnonzero(~model.face_open.astype(bool)), 400, replace=False)
    bary = rng.dirichlet([2, 2, 2], len(faces))
    X_true = _point(model, M_true, th_true, faces, bary)
    # rays through the true points from four camera centres
    centres = np.array([[3, 0, 1.2], [-3, 0, 1.2], [0, 3, 1.5], [0, -3, 1.5]], float)
    origin = centres[rng.integers(0, 4, len(faces))]
    n_dir, m = geometry.plucker_from_points(origin, X_true)
    # perturb: 2 degrees per joint, 1 cm and 1 degree of the root
    dth = np.radians(2.0) * rng.choice([-1, 1], model.n_joints)
    M0 = geometry.exp_twist(np.concatenate([np.radians(1.0) * rng.normal(size=3) / 1.7, [0.01, -0.005, 0.008]])) @ M_true
    th0 = np.clip(th_true + dth, model.joint_limits[:, 0], model.joint_limits[:, 1])
    err0 = np.abs(th0 - th_true).max()
    M, th = M0, th0
    errs = []
    for step in range(4):
        posed = pose(model, M, th)
        pivot = geometry.transform_points(M, model.rest_vertices.mean(axis=0))
        A, r, used = _rows(model, M, th, posed, faces, bary, n_dir, m, pivot)
        delta = solve_damped_numpy(A, r, used, th, th, 0.0, 1e-9, 0.0, 1.0)
        M = update_root_numpy(M, delta, pivot)
        _, th = apply_update(model, M0, th, np.concatenate([np.zeros(6), delta[6:]]))
        errs.append(np.abs(th - th_true).max())
    # Gauss-Newton on exact pairs converges quadratically once near: the first step can
    # overshoot (2 deg on every joint compounds along the chains; seen: 0.035 -> 0.068 rad),
    # then 2.7e-3, 1.7e-6, 1.7e-12
    assert errs[2] < 1e-3 * err0
    assert np.abs(th - th_true).max() < 1e-5
    np.testing.assert_allclose(M, M_true, atol=1e-6)


def _wp(a, dtype, device):
    return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)


def test_chain_rows_and_solve_warp_equal_reference(device, rng):
    model = dataclasses.replace(load_model("upper_torso"), morphs=[])
    M, theta, posed, faces, bary, n_dir, m = _setup(model, rng, n=50)
    X = _point(model, M, theta, faces, bary)
    # rays graze the surface as at a rim: perpendicular to the face normal
    P = posed.vertices[model.faces[faces]]
    Nf = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    n_dir = np.cross(Nf, rng.normal(size=Nf.shape))
    n_dir /= np.linalg.norm(n_dir, axis=1, keepdims=True)
    m = np.cross(X + rng.normal(0, 0.01, X.shape), n_dir)
    n = len(faces)
    C, H, W = 1, 4, 64  # rim pixel p sits at (u, v) = (p, 1) of a tiny node buffer
    face_id = -np.ones((1, C, H, W), np.int32)
    b12 = np.zeros((1, C, H, W, 2), np.float32)
    face_id[0, 0, 1, :n] = faces
    b12[0, 0, 1, :n] = bary[:, 1:]
    rim_uv = np.stack([np.arange(n), np.ones(n)], axis=1).astype(np.float32)
    pair_dist = rng.uniform(0, 10, n).astype(np.float32)
    thr = np.array([[7.0]], np.float32)
    idx, w = model.effective_skin()
    pivot = model.rest_vertices.mean(axis=0).astype(np.float64)
    pivot_w = geometry.transform_points(M, pivot)
    n_dofs = model.n_dofs
    Mf = M.astype(np.float32)
    Tseg = posed.T_segment
    from mocap.pose import _face_segments, _on_chain

    face_seg, face_seg_w = _face_segments(model.faces, idx, w)

    def rows(parts):
        A = wp.zeros((1, 3 * C * n, n_dofs), dtype=wp.float32, device=device)
        rhs = wp.zeros((1, 3 * C * n), dtype=wp.float32, device=device)
        used = wp.zeros(1, dtype=wp.int32, device=device)
        wp.launch(kc.chain_rows, dim=(1, C, n, parts), inputs=[
            *row_inputs[:19], _wp(_on_chain(model.chain, model.n_joints), wp.int32, device), *row_inputs[19:], parts,
        ], outputs=[A, rhs, used], device=device)
        return A, rhs, used

    row_inputs = [
        _wp(np.arange(n, dtype=np.int32)[None, None], wp.int32, device),
        _wp(n_dir[None, None].astype(np.float32), wp.vec3, device),
        _wp(m[None, None].astype(np.float32), wp.vec3, device),
        _wp(pair_dist[None, None], wp.float32, device), _wp(thr, wp.float32, device),
        _wp(np.ones((1, C), np.float32), wp.float32, device),
        _wp(X[None, None].astype(np.float32), wp.vec3, device), _wp(rim_uv[None, None], wp.vec2, device),
        _wp(face_id, wp.int32, device), _wp(b12, wp.vec2, device),
        _wp(model.faces.astype(np.int32), wp.vec3i, device), _wp(model.face_open.astype(np.int32), wp.int32, device),
        _wp(model.rest_vertices, wp.vec3, device),
        _wp(model.segment_joint.astype(np.int32), wp.int32, device),
        _wp(posed.T_post[None, :, :3, :3].astype(np.float32), wp.mat33, device),
        _wp(posed.T_post[None, :, :3, 3].astype(np.float32), wp.vec3, device),
        _wp(face_seg, wp.int32, device), _wp(face_seg_w, wp.vec3, device),
        _wp(model.chain.astype(np.int32), wp.int32, device),
        _wp(posed.solver_axes[None].astype(np.float32), wp.vec3, device),
        _wp(posed.points[None].astype(np.float32), wp.vec3, device),
        _wp(Mf[None, :3, :3], wp.mat33, device), _wp(Mf[None, :3, 3], wp.vec3, device),
        wp.vec3(*pivot.astype(np.float32)),
        _wp(posed.vertices[None].astype(np.float32), wp.vec3, device), 0.3,
    ]
    # one thread a pair (the CPU's launch) and one a joint column (CUDA's): the same rows,
    # each entry the same sum in the same order
    A, rhs, used = rows(1)
    A2, rhs2, used2 = rows(model.n_joints + 1)
    assert np.array_equal(A.numpy(), A2.numpy()) and np.array_equal(rhs.numpy(), rhs2.numpy())
    assert int(used2.numpy()[0]) == int(used.numpy()[0])
    A_ref, r_ref, used_ref = chain_rows_numpy(
        np.arange(n)[None], n_dir[None], m[None], pair_dist[None], thr[0], np.ones(1), X[None],
        faces[None], bary[None], model.faces, model.face_open, model.rest_vertices, Tseg, idx, w,
        model.chain, posed.solver_axes, posed.points, pivot_w, n_dofs, vertices=posed.vertices.astype(np.float32),
        tangent_weight=0.3)
    assert int(used.numpy()[0]) == used_ref == int((pair_dist <= 7.0).sum())
    np.testing.assert_allclose(A.numpy()[0], A_ref, atol=_F32_ROWS)
    np.testing.assert_allclose(rhs.numpy()[0], r_ref, atol=_F32_ROWS)

    # normal equations and the damped solve on the device
    Hn = wp.zeros((1, n_dofs, n_dofs + 1), dtype=wp.float32, device=device)
    chunk = 32
    wp.launch(kc.normal_equations, dim=(1, (3 * n + chunk - 1) // chunk, n_dofs, n_dofs + 1),
              inputs=[A, rhs, chunk], outputs=[Hn], device=device)
    Href = A_ref.T @ A_ref
    Hd = Hn.numpy()[0]
    iu = np.triu_indices(n_dofs)
    np.testing.assert_allclose(Hd[:, :n_dofs][iu], Href[iu], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(Hd[:, n_dofs], A_ref.T @ r_ref, rtol=1e-4, atol=1e-5)
    th32 = theta.astype(np.float32)[None]
    prior = (th32 + 0.01).astype(np.float32)
    pw = np.full(model.n_joints, 1e-3, np.float32)
    L = wp.zeros((1, n_dofs, n_dofs), dtype=wp.float32, device=device)
    delta = wp.zeros((1, n_dofs), dtype=wp.float32, device=device)
    # a predicted root 0.02 rad and 3 cm away, with a strong root prior
    Mp = geometry.exp_twist([0.0, 0.02, 0.0, 0.03, 0.0, 0.0]) @ M
    Mpf = Mp.astype(np.float32)
    rw = (0.05, 0.2)
    wp.launch(kc.solve_damped, dim=1, inputs=[Hn, used, _wp(th32, wp.float32, device), _wp(prior, wp.float32, device),
                                              _wp(pw, wp.float32, device), 0.01, 1e-6, 10.0,
                                              _wp(Mf[None, :3, :3], wp.mat33, device), _wp(Mf[None, :3, 3], wp.vec3, device),
                                              _wp(Mpf[None, :3, :3], wp.mat33, device), _wp(Mpf[None, :3, 3], wp.vec3, device),
                                              wp.vec3(*pivot.astype(np.float32)), wp.vec2(*rw)],
              outputs=[L, delta], device=device)
    Rd = Mp[:3, :3] @ M[:3, :3].T
    root_res = np.concatenate([geometry.vee(0.5 * (Rd - Rd.T)) * 1.0,
                               geometry.transform_points(Mp, pivot) - geometry.transform_points(M, pivot)])
    ref = solve_damped_numpy(A_ref, r_ref, used_ref, theta, prior[0], pw, 0.01, 1e-6, 10.0,
                             root_residual=root_res, root_weight=rw)
    np.testing.assert_allclose(delta.numpy()[0], ref, rtol=2e-3, atol=2e-4 * np.abs(ref).max())
    # the tiled solve (CUDA's default): the same system padded to each tile size that holds
    # it (the solver takes the smallest), one block
    sizes = [T for T in kc.TILE_SIZES if T >= n_dofs]
    assert len(sizes) == 2  # upper_torso's 26 fit both
    for T in sizes:
        A_t = wp.zeros((1, T, T), dtype=wp.float32, device=device)
        g_t = wp.zeros((1, T), dtype=wp.float32, device=device)
        d_t = wp.zeros((1, T), dtype=wp.float32, device=device)
        wp.launch(kc.assemble_damped, dim=(1, T, T), inputs=[
            Hn, used, _wp(th32, wp.float32, device), _wp(prior, wp.float32, device), _wp(pw, wp.float32, device),
            0.01, 1e-6, _wp(Mf[None, :3, :3], wp.mat33, device), _wp(Mf[None, :3, 3], wp.vec3, device),
            _wp(Mpf[None, :3, :3], wp.mat33, device), _wp(Mpf[None, :3, 3], wp.vec3, device),
            wp.vec3(*pivot.astype(np.float32)), wp.vec2(*rw)], outputs=[A_t, g_t], device=device)
        solve = kc.solve_tiled_by_size[T]
        # apply 0: the step alone (the pose arguments are not read)
        idle = [wp.vec3(), wp.zeros(1, dtype=wp.vec3, device=device), wp.zeros(1, dtype=wp.int32, device=device),
                wp.zeros((1, 2), dtype=wp.float32, device=device)]
        idle_out = [wp.zeros(1, dtype=wp.mat33, device=device), wp.zeros(1, dtype=wp.vec3, device=device),
                    wp.zeros((1, 1), dtype=wp.float32, device=device), wp.zeros(1, dtype=wp.float32, device=device)]
        wp.launch_tiled(solve, dim=1, inputs=[A_t, g_t, 10.0, 0, *idle], outputs=[d_t, *idle_out], block_dim=T,
                        device=device)
        d = d_t.numpy()[0]
        np.testing.assert_allclose(d[:n_dofs], ref, rtol=2e-3, atol=2e-4 * np.abs(ref).max())
        assert np.all(d[n_dofs:] == 0.0)
        # the step bound applies as in solve_damped
        wp.launch_tiled(solve, dim=1, inputs=[A_t, g_t, 1e-3, 0, *idle], outputs=[d_t, *idle_out], block_dim=T,
                        device=device)
        np.testing.assert_allclose(d_t.numpy()[0][:n_dofs], np.clip(ref, -1e-3, 1e-3), rtol=2e-3, atol=1e-7)


@pytest.mark.parametrize("problems", [1, 3])
def test_solver_normal_equations_equal_float64_reference(device, rng, problems):
    """``ChainSolver.normal_equations`` (CUDA: the tiled kernel, without slot counts here; the
    CPU: NumPy's BLAS on one thread) over rows shaped as ``chain_rows`` leaves them: about half of them zero
    (rejected or absent pairs), the rest non-zero in the root's six columns and a chain's.
    The BLAS thread setting outside the call is left as it was."""
    from threadpoolctl import threadpool_info

    from mocap.model import Poser
    from mocap.pose import ChainSolver

    model = load_model("upper_torso")
    solver = ChainSolver(Poser(model, device=device, batch=problems), n_problems=problems, n_cameras=2,
                         image_capacity=40, rim_capacity=60)
    B, R, n = solver.A.shape
    A = np.zeros((B, R, n), np.float32)
    used = rng.random((B, R)) < 0.5
    for b, r in zip(*np.nonzero(used)):
        cols = np.r_[0:6, 6 + np.sort(rng.choice(n - 6, 7, replace=False))]
        A[b, r, cols] = rng.normal(size=cols.size)
    rhs = (rng.normal(size=(B, R)) * used).astype(np.float32)
    solver.A.assign(A)
    solver.rhs.assign(rhs)
    solver.H.fill_(7.0)  # stale sums of a previous step must not leak into this one
    before = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    solver.normal_equations()
    assert [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"] == before
    A64 = A.astype(np.float64)
    ref = np.concatenate([A64.transpose(0, 2, 1) @ A64, (A64.transpose(0, 2, 1) @ rhs[:, :, None])], axis=2)
    H = solver.H.numpy()
    upper = np.triu(np.ones((n, n + 1), bool))
    upper[:, n] = True
    for b in range(B):
        np.testing.assert_allclose(H[b][upper], ref[b][upper], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("direct", [False, True])
@pytest.mark.parametrize("T,n", [(32, 26), (64, 38)])
def test_tiled_normal_equations_equal_float64_reference(device, rng, T, n, direct):
    """CUDA's normal equations by blocks of rows in shared memory (``normal_equations_tiled``,
    slices meeting in a shared H; ``direct``: the batch's ``normal_equations_direct``)
    against float64 sums. Rows of slots past a camera's image and rim counts are zero, as
    ``chain_rows`` leaves them, except in the blocks that hold no slot in use: there they
    hold values that would show, and with the counts those blocks are skipped; without them
    every row counts. The lower triangle is left alone."""
    B, C, NI, NR = 2, 3, 50, 70
    NP = NI + NR
    R = 3 * C * NP
    img_count = rng.integers(0, NI + 1, (B, C)).astype(np.int32)
    rim_count = rng.integers(0, NR + 1, (B, C)).astype(np.int32)
    img_count[0, 0], rim_count[1, 1], img_count[1, 2] = NI, 0, 0
    live = np.zeros((B, R), bool)
    for b in range(B):
        for c in range(C):
            live[b, 3 * c * NP:3 * (c * NP + img_count[b, c])] = True
            live[b, 3 * (c * NP + NI):3 * (c * NP + NI + rim_count[b, c])] = True
    roles, slices = kc.ne_layout(T)
    if direct:  # the batch's kernel: a slice a block, each thread adding to H
        slices = 1
    rows = kc.NE_ROWS * slices  # a block's rows
    blocks = -(-R // rows)
    dead_block = ~np.pad(live, ((0, 0), (0, blocks * rows - R))).reshape(B, blocks, -1).any(axis=2)
    shown = live | np.repeat(dead_block, rows, axis=1)[:, :R]
    assert dead_block.any() and not dead_block.all()
    A = (rng.normal(size=(B, R, n)) * (rng.random((B, R, 1)) < 0.7) * shown[:, :, None]).astype(np.float32)
    rhs = (rng.normal(size=(B, R)) * shown).astype(np.float32)
    upper = np.triu(np.ones((n, n + 1), bool))
    upper[:, n] = True
    kernel = (kc.normal_equations_direct_by_size if direct else kc.normal_equations_by_size)[T]
    for counted in (True, False):
        H = wp.full((B, n, n + 1), 0.0, dtype=wp.float32, device=device)
        if counted:
            counts = [_wp(img_count, wp.int32, device), _wp(rim_count, wp.int32, device), NI, NR]
        else:
            z = wp.zeros((1, 1), dtype=wp.int32, device=device)
            counts = [z, z, 0, 0]
        wp.launch_tiled(kernel, dim=(B, blocks),
                        inputs=[_wp(A, wp.float32, device), _wp(rhs, wp.float32, device)] + counts, outputs=[H],
                        block_dim=roles * slices, device=device)
        keep = live if counted else np.ones_like(live)
        A64 = np.where(keep[:, :, None], A, 0.0).astype(np.float64)
        r64 = np.where(keep, rhs, 0.0).astype(np.float64)
        ref = np.concatenate([A64.transpose(0, 2, 1) @ A64, A64.transpose(0, 2, 1) @ r64[:, :, None]], axis=2)
        h = H.numpy()
        for b in range(B):
            np.testing.assert_allclose(h[b][upper], ref[b][upper], rtol=1e-5, atol=1e-3)
            assert np.all(h[b][~upper] == 0.0)


@pytest.mark.parametrize("problems", [1, 3])
def test_group_products_equal_normal_equations(rng, problems):
    """The CPU step's normal equations, made by each camera group over the row ranges that
    can hold a pair (image slots below the image count, rim slots below the rim count, each
    problem's own) and summed, equal those of every row."""
    from mocap.model import Poser
    from mocap.pose import ChainSolver

    model = load_model("upper_torso")
    C, NI, NR = 4, 40, 60
    solver = ChainSolver(Poser(model, device="cpu", batch=problems), n_problems=problems, n_cameras=C,
                         image_capacity=NI, rim_capacity=NR)
    B, R, n = solver.A.shape
    img_count = rng.integers(0, NI + 1, (B, C)).astype(np.int32)
    img_count[:, 0] = NI  # a full camera
    rim_count = rng.integers(0, NR + 1, (B, C)).astype(np.int32)
    rim_count[:, 1] = 0  # a camera without rim
    A = np.zeros((B, R, n), np.float32)
    rhs = np.zeros((B, R), np.float32)
    NP = NI + NR
    for b in range(B):
        for c in range(C):
            for lo, cnt in ((0, img_count[b, c]), (NI, rim_count[b, c])):
                r0 = 3 * (c * NP + lo)
                rows = slice(r0, r0 + 3 * cnt)
                A[b, rows] = rng.normal(size=(3 * cnt, n)) * (rng.random((3 * cnt, 1)) < 0.7)
                rhs[b, rows] = rng.normal(size=3 * cnt)
    solver.A.assign(A)
    solver.rhs.assign(rhs)
    solver.normal_equations()
    full = solver.H.numpy().copy()
    ic = wp.array(img_count, dtype=wp.int32, device="cpu")
    rc = wp.array(rim_count, dtype=wp.int32, device="cpu")
    assert len(solver._groups) >= 1
    solver._H_cam.fill(7.0)  # stale sums of a previous step must not leak into this one
    solver.H.fill_(7.0)
    for g, (c0, c1) in enumerate(solver._groups):
        solver._group_products(g, c0, c1, ic, rc)
    solver._sum_products()
    np.testing.assert_allclose(solver.H.numpy(), full, rtol=1e-5, atol=1e-4)
    # the cameras in one group: the same H, bit for bit
    grouped = solver.H.numpy().copy()
    solver._H_cam.fill(7.0)
    solver._group_products(0, 0, C, ic, rc)
    solver._sum_products()
    np.testing.assert_array_equal(solver.H.numpy(), grouped)


def test_update_pose_warp_equals_reference(device, rng):
    model = load_model("upper_torso")
    M, theta = _random_pose(model, rng, spread=0.4)
    delta = np.concatenate([rng.normal(0, 0.05, 6), rng.normal(0, 0.05, model.n_joints)])
    pivot = model.rest_vertices.mean(axis=0).astype(np.float64)
    M_R = _wp(M[None, :3, :3].astype(np.float32), wp.mat33, device)
    M_t = _wp(M[None, :3, 3].astype(np.float32), wp.vec3, device)
    th = _wp(theta[None].astype(np.float32), wp.float32, device)
    step = wp.zeros(1, dtype=wp.float32, device=device)
    wp.launch(kc.update_pose, dim=(1, model.n_joints + 1), inputs=[
        _wp(delta[None].astype(np.float32), wp.float32, device), wp.vec3(*pivot.astype(np.float32)),
        _wp(model.joint_axis, wp.vec3, device), _wp(model.joint_group.astype(np.int32), wp.int32, device),
        _wp(model.joint_limits, wp.float32, device)], outputs=[M_R, M_t, th, step], device=device)
    M_ref = update_root_numpy(M, delta, geometry.transform_points(M, pivot))
    _, th_ref = apply_update(model, M, theta, np.concatenate([np.zeros(6), delta[6:]]))
    np.testing.assert_allclose(M_R.numpy()[0], M_ref[:3, :3], atol=2e-6)
    np.testing.assert_allclose(M_t.numpy()[0], M_ref[:3, 3], atol=2e-6)
    np.testing.assert_allclose(th.numpy()[0], th_ref, atol=2e-5)
    assert step.numpy()[0] == pytest.approx(np.abs(delta).max(), rel=1e-6)


@pytest.mark.parametrize("name", ["upper_torso", "full_body"])
def test_tiled_solve_applies_the_step_as_update_pose(device, rng, name):
    """``solve_tiled`` with ``apply`` (CUDA's ICP step) leaves the pose, the joint angles and
    the step's norm as ``solve_tiled`` then ``update_pose`` do, bit for bit."""
    model = load_model(name)
    n = 6 + model.n_joints
    T = next(t for t in kc.TILE_SIZES if t >= n)
    B = 2
    Q = rng.normal(size=(B, T, T)).astype(np.float32)
    A = np.einsum("bij,bkj->bik", Q, Q) + T * np.eye(T, dtype=np.float32)
    g = rng.normal(0, 0.3, (B, T)).astype(np.float32)
    g[:, n:] = 0.0
    A[:, n:, :n] = A[:, :n, n:] = 0.0
    poses = [_random_pose(model, rng, spread=0.4) for _ in range(B)]
    Ms = np.stack([p[0] for p in poses])
    pivot = wp.vec3(*model.rest_vertices.mean(axis=0).astype(np.float32))
    axes = _wp(model.joint_axis, wp.vec3, device)
    group = _wp(model.joint_group.astype(np.int32), wp.int32, device)
    limits = _wp(model.joint_limits, wp.float32, device)

    def state():
        return (_wp(Ms[:, :3, :3].astype(np.float32), wp.mat33, device), _wp(Ms[:, :3, 3].astype(np.float32), wp.vec3, device),
                _wp(np.stack([p[1] for p in poses]).astype(np.float32), wp.float32, device),
                wp.zeros(B, dtype=wp.float32, device=device), wp.zeros((B, T), dtype=wp.float32, device=device))

    A_d, g_d = _wp(A, wp.float32, device), _wp(g, wp.float32, device)
    solve = kc.solve_tiled_by_size[T]
    ref = state()
    wp.launch_tiled(solve, dim=B, inputs=[A_d, g_d, 0.05, 0, pivot, axes, group, limits],
                    outputs=[ref[4], *ref[:3], ref[3]], block_dim=T, device=device)
    wp.launch(kc.update_pose, dim=(B, model.n_joints + 1), inputs=[ref[4], pivot, axes, group, limits],
              outputs=list(ref[:4]), device=device)
    got = state()
    wp.launch_tiled(solve, dim=B, inputs=[A_d, g_d, 0.05, 1, pivot, axes, group, limits],
                    outputs=[got[4], *got[:3], got[3]], block_dim=T, device=device)
    assert np.abs(ref[4].numpy()).max() > 0.0
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(b.numpy(), a.numpy())


def test_outlier_floor_holds_over_the_lowpass_then_falls():
    """The floor of ``pair_thresholds`` per iteration: ``floor_px`` while the schedule
    band-limits the contours and at its first unfiltered iteration, then falling
    geometrically to ``floor_final_px``; a shorter round runs the tail, and switching the
    low-pass off changes the contours only."""
    from mocap.pose import SolverOptions
    from mocap.tracker import TrackerConfig

    o = SolverOptions(floor_px=20.0, floor_final_px=4.0, floor_decay=4)
    f = o.floors([8, 12, None, None, None, None, None, None, None])
    assert f[:3] == [20.0, 20.0, 20.0]
    assert all(a > b for a, b in zip(f[2:6], f[3:7]))  # strictly falling over floor_decay
    assert f[6:] == pytest.approx([4.0, 4.0, 4.0]) and min(f) >= 4.0
    assert o.floors([None] * 3)[0] == 20.0  # a round that starts unfiltered starts at the full floor
    assert SolverOptions(floor_px=3.0, floor_final_px=4.0).floors([None] * 5) == [3.0] * 5  # never above floor_px
    cfg = TrackerConfig(solver=o)
    full = cfg.floors()
    assert len(full) == cfg.iterations and cfg.floors(10) == full[-10:]
    assert TrackerConfig(solver=o, lowpass=False).floors() == full


def test_face_segments_groups_weighted_slots_by_segment():
    """chain_rows' per-face table: the distinct segments with a weight above zero in order of
    first appearance, each one's weights at the corners (a corner's slots of one segment
    summed); padded with -1 and zeros to the most any face has."""
    from mocap.pose import _face_segments

    faces = np.array([[0, 1, 2], [2, 3, 3]])
    skin_index = np.array([[4, 1], [1, 4], [7, 7], [2, 0]])
    skin_weight = np.array([[0.75, 0.25], [1.0, 0.0], [0.5, 0.5], [0.0, 1.0]], np.float32)
    seg, seg_w = _face_segments(faces, skin_index, skin_weight)
    assert seg.tolist() == [[4, 1, 7], [7, 0, -1]]
    np.testing.assert_array_equal(seg_w[0], [[0.75, 0, 0], [0.25, 1.0, 0], [0, 0, 1.0]])
    np.testing.assert_array_equal(seg_w[1], [[1.0, 0, 0], [0, 1.0, 1.0], [0, 0, 0]])


def test_face_segments_cached_by_content():
    """The solver's per-face segment tables, kept by the mesh's and skinning's content: the
    same tables as made afresh, the same object for an equal copy, others for another
    skinning; read-only."""
    from mocap.model import Poser
    from mocap.pose import _face_segments, _face_segments_cached

    model = load_model("upper_torso")
    poser = Poser(model, device="cpu")
    si, sw = poser.skin_index.numpy(), poser.skin_weight.numpy()
    fresh = _face_segments(model.faces, si, sw)
    first = _face_segments_cached(model.faces, si, sw)
    again = _face_segments_cached(np.array(model.faces), si.copy(), sw.copy())
    assert again is first
    assert all(np.array_equal(a, b) for a, b in zip(first, fresh))
    assert not first[0].flags.writeable
    w2 = sw.copy()
    w2[0] = w2[0][::-1]  # another skinning of one vertex
    other = _face_segments_cached(model.faces, si, w2)
    assert other is not first
    assert all(np.array_equal(a, b) for a, b in zip(other, _face_segments(model.faces, si, w2)))
