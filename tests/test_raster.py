"""NodeBuffer rasteriser against trimesh ray casting (the reference) and Camera.project."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp

from mocap.camera import Camera
from mocap.geometry import exp_so3
from mocap.render import NodeBuffer, RenderError, raycast_reference

# a pixel centre this close (px) to a projected triangle edge may go either way
EDGE_PX = 1e-3
# float32 depth (one rounding of 1/sum(l_i/z_i)) against float64 ray casting
DEPTH_RTOL = 1e-4
# float32 screen-space barycentrics of few-pixel triangles lose ~5 digits
BARY_ATOL = 1e-4
# ... and a few pixels of grazing triangles one more: over 150 seeds of the random scene 3 of
# 450 cameras had pixels past 1e-4 (at most 0.15 % of a camera's, 9.4e-4 the worst); a CI run
# failed at 2 of 1686 pixels, 2.0e-4 off
BARY_SHARE = 0.995  # share of a camera's pixels within BARY_ATOL
BARY_ATOL_ALL = 20 * BARY_ATOL  # every pixel
SIZE = (64, 48)


def _scene(rng):
    """Closed primitives at random poses plus a layered triangle soup that overlaps them in
    the images without intersecting anything (so every pixel has a unique front face)."""
    parts = []
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.3, 0.5))
    parts.append((np.asarray(sphere.vertices) @ exp_so3(rng.normal(size=3)).T + [0.0, 0.0, 0.1], sphere.faces))
    box = trimesh.creation.box(extents=rng.uniform(0.2, 0.5, size=3))
    parts.append((np.asarray(box.vertices) @ exp_so3(rng.normal(size=3)).T + [0.9, 0.2, 0.0], box.faces))
    # soup: each triangle in its own slab of x so none intersect; seen by cameras along +-x
    tri = rng.uniform(-0.4, 0.4, size=(12, 3, 3))
    tri[:, :, 0] = 0.05 * tri[:, :, 0] + (-1.6 + 0.12 * np.arange(12))[:, None]
    parts.append((tri.reshape(-1, 3) + [0.0, -0.3, 0.2], np.arange(36).reshape(12, 3)))
    V, F, off = [], [], 0
    for v, f in parts:
        V.append(v)
        F.append(np.asarray(f) + off)
        off += len(v)
    return np.concatenate(V), np.concatenate(F).astype(np.int32)


def _cameras(rng, n=3, dist=None):
    cams = []
    for i in range(n):
        a = rng.uniform(0, 2 * np.pi)
        eye = [3.0 * np.cos(a) - 0.3, 3.0 * np.sin(a), rng.uniform(-0.5, 1.0)]
        cams.append(Camera.look_at(f"cam{i}", eye, [-0.3, 0.0, 0.0], focal=rng.uniform(90, 110),
                                   size=SIZE, dist=dist))
    return cams


def _edge_distance(uv, tri_uv):
    """Distance (n,) from points uv (n, 2) to the nearest edge of triangles tri_uv (n, 3, 2)."""
    best = np.full(len(uv), np.inf)
    for i in range(3):
        a, b = tri_uv[:, i], tri_uv[:, (i + 1) % 3]
        ab = b - a
        s = np.clip(np.einsum("ij,ij->i", uv - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0, 1)
        best = np.minimum(best, np.linalg.norm(uv - (a + s[:, None] * ab), axis=1))
    return best


def _check_against_reference(nb_arrays, cams, V, F, bary_atol=BARY_ATOL, bary_atol_all=BARY_ATOL_ALL):
    checked = 0
    for c, cam in enumerate(cams):
        ref_face, ref_depth, ref_bary = raycast_reference(V, F, cam)
        face = nb_arrays.face_id[c]
        uv_vert = cam.project(V)
        rows, cols = np.nonzero(face != ref_face)
        if rows.size:
            uv = np.stack([cols, rows], axis=-1).astype(float)
            near_edge = np.zeros(rows.size, bool)
            for fid in (face[rows, cols], ref_face[rows, cols]):
                has = fid >= 0
                d = np.full(rows.size, np.inf)
                d[has] = _edge_distance(uv[has], uv_vert[F[fid[has]]])
                near_edge |= d < EDGE_PX
            assert near_edge.all(), f"camera {c}: face ids differ away from edges at {uv[~near_edge][:5]}"
        same = (face == ref_face) & (face >= 0)
        checked += same.sum()
        np.testing.assert_allclose(nb_arrays.depth[c][same], ref_depth[same], rtol=DEPTH_RTOL)
        err = np.abs(nb_arrays.bary[c][same] - ref_bary[same]).max(axis=-1)
        assert np.mean(err <= bary_atol) >= BARY_SHARE, f"camera {c}: barycentrics off by up to {err.max():.2e}"
        np.testing.assert_allclose(nb_arrays.bary[c][same], ref_bary[same], atol=bary_atol_all)
        assert np.all(nb_arrays.depth[c][face < 0] == -1.0)
    return checked


def test_face_ids_and_depths_match_raycast(device, rng):
    V, F = _scene(rng)
    cams = _cameras(rng)
    nb = NodeBuffer(cams, device=device)
    nb.rasterize(wp.array(V.astype(np.float32), dtype=wp.vec3, device=device),
                 wp.array(F, dtype=wp.vec3i, device=device))
    arrays = nb.to_numpy()
    assert arrays.face_id.shape == (3, SIZE[1], SIZE[0])
    # the scene must cover a fair part of the images, or the comparison proves little
    assert _check_against_reference(arrays, cams, V, F) > 0.08 * 3 * SIZE[0] * SIZE[1]


def test_node_is_nearest_face_vertex(device, rng):
    V, F = _scene(rng)
    cams = _cameras(rng, n=2)
    a = NodeBuffer(cams, device=device).rasterize(V, F).to_numpy()
    fg = a.face_id >= 0
    f = F[a.face_id[fg]]
    w = np.concatenate([1 - a.bary[fg].sum(-1, keepdims=True), a.bary[fg]], axis=-1)
    X = np.einsum("nk,nkd->nd", w, V[f])
    nearest = f[np.arange(len(f)), np.argmin(np.linalg.norm(V[f] - X[:, None], axis=-1), axis=1)]
    # exact ties between two vertices are measure zero for random scenes
    assert np.array_equal(a.node_id[fg], nearest)
    assert np.all(a.node_id[~fg] == -1)


def test_batch_axis_equals_separate_launches(device, rng):
    V, F = _scene(rng)
    cams = _cameras(rng, n=2)
    shifts = rng.uniform(-0.2, 0.2, size=(3, 3))
    batched = (V[None] + shifts[:, None]).astype(np.float32)
    nb = NodeBuffer(cams, batch=3, device=device).rasterize(batched, F)
    out = nb.to_numpy()
    assert out.face_id.shape == (3, 2, SIZE[1], SIZE[0])
    single = NodeBuffer(cams, device=device)
    for b in range(3):
        one = single.rasterize(batched[b], F).to_numpy()
        assert np.array_equal(out.face_id[b], one.face_id)
        assert np.array_equal(out.node_id[b], one.node_id)
        # the same kernel arithmetic on the same device: bit-identical
        assert np.array_equal(out.depth[b], one.depth)


def test_triangles_split_over_threads_equal_one_thread_each(device, rng):
    """The raster pass with several threads per triangle (CUDA's default, NodeBuffer.split)
    writes the buffers of one thread per triangle bit for bit, boxes that do not divide
    evenly among the threads included."""
    V, F = _scene(rng)
    cams = _cameras(rng, n=2)
    verts = (V[None] + rng.uniform(-0.1, 0.1, size=(2, 1, 3))).astype(np.float32)
    out = []
    for split in (1, 3, 8):
        nb = NodeBuffer(cams, batch=2, device=device)
        nb.split = split
        out.append(nb.rasterize(verts, F).to_numpy())
    assert (out[0].face_id >= 0).sum() > 100
    for o in out[1:]:
        for name in ("face_id", "node_id", "depth", "bary"):
            assert np.array_equal(getattr(o, name), getattr(out[0], name)), name


def test_cpu_row_spans_keep_every_pixel_of_the_box_walk(device, rng):
    """The CPU's raster pass visits only each row's span of columns that may be inside a
    triangle (``raster_faces``, split 1); the box walk (split > 1) visits every pixel of the
    box. Their keys agree bit for bit on the cases where the span's float64 edges and
    ``face_sample``'s float32 ones could disagree: vertices on pixel centres and on half
    pixels (edges through centres), edges along rows and columns, slivers, and vertices far
    outside the image."""
    from mocap.kernels import raster

    W, H = 48, 40
    n = 300
    pts = []
    pts.append(rng.integers(-2, 50, size=(n, 3, 2)).astype(np.float32))  # on pixel centres
    pts.append(rng.integers(-4, 100, size=(n, 3, 2)).astype(np.float32) / 2)  # half pixels
    axis = rng.uniform(0, 45, size=(n, 3, 2)).astype(np.float32)
    axis[:, 1, 1] = axis[:, 0, 1]  # an edge along a row
    axis[:, 2, 0] = axis[:, 0, 0]  # and one along a column
    pts.append(axis)
    sliver = rng.uniform(0, 45, size=(n, 3, 2)).astype(np.float32)
    sliver[:, 2] = sliver[:, 0] + rng.normal(0, 1e-3, size=(n, 2)).astype(np.float32)
    pts.append(sliver)
    far = rng.uniform(0, 45, size=(n, 3, 2)).astype(np.float32)
    far[:, 0] = rng.uniform(-3e4, 3e4, size=(n, 2)).astype(np.float32)  # one vertex far off
    pts.append(far)
    uv = np.concatenate(pts).reshape(-1, 2)
    z = rng.uniform(1.0, 5.0, size=(len(uv), 1)).astype(np.float32)
    uvz = wp.array(np.concatenate([uv, z], axis=1)[None, None], dtype=wp.vec3, device=device)
    faces = wp.array(np.arange(len(uv), dtype=np.int32).reshape(-1, 3), dtype=wp.vec3i, device=device)
    keys = {}
    none = wp.array(np.array([[[1, 0, 1, 0]]], np.float32), dtype=wp.float32, device=device)  # no openings
    for split in (1, 2):
        for cull in (0, 1, -1):
            k = wp.full((1, 1, H, W), value=raster.EMPTY_KEY, dtype=wp.uint64, device=device)
            # one triangle at a time: the keys of each, not only the front-most
            per_face = []
            for f0 in range(0, faces.shape[0], 50):
                k.fill_(raster.EMPTY_KEY)
                wp.launch(raster.raster_faces, dim=(1, 1, 50, split),
                          inputs=[uvz, faces[f0:f0 + 50], W, H, 0.1, split, cull, none], outputs=[k],
                          device=device)
                per_face.append(k.numpy().copy())
            keys[split, cull] = np.stack(per_face)
    empty = np.uint64(0xFFFFFFFFFFFFFFFF)
    covered = keys[1, 0] != empty
    assert covered.sum() > 1000
    for cull in (0, 1, -1):
        assert np.array_equal(keys[1, cull], keys[2, cull])
    # each side's pass keeps a triangle whole or drops it whole, and the two sides' triangles
    # are apart: their keys' minimum is the unculled keys
    assert np.array_equal(np.minimum(keys[1, 1], keys[1, -1]), keys[1, 0])
    first = (50 * np.arange(len(keys[1, 0]), dtype=np.uint64)).reshape(-1, 1, 1, 1, 1)  # each launch's first face
    ids = {cull: set(((keys[1, cull] & np.uint64(0xFFFFFFFF)) + first)[keys[1, cull] != empty].tolist())
           for cull in (1, -1)}
    assert not ids[1] & ids[-1]
    assert len(ids[1]) > 20 and len(ids[-1]) > 20


def test_reused_buffer_equals_fresh_and_whole_image_passes(device, rng):
    """A buffer rasterising a moving scene again and again (the tracker's ICP) holds what a
    fresh buffer holds, and what the whole-image passes give (the CPU backend visits only the
    boxes of the model, kernels.raster.model_bounds): moving, shrinking, leaving the images
    and coming back, and a batch whose hypotheses move differently."""
    from mocap.render import RimBuffer

    V, F = _scene(rng)
    cams = _cameras(rng, n=2)
    seg = wp.array(np.arange(len(V), dtype=np.int32) % 5, dtype=wp.int32, device=device)
    moves = [np.zeros(3), [0.3, -0.2, 0.1], [0.0, 0.0, 0.0], [0.0, 0.0, 40.0], [-0.2, 0.3, -0.1]]
    scales = [1.0, 1.0, 0.4, 1.0, 1.2]
    for batch in (1, 3):
        reused = NodeBuffer(cams, batch=batch, device=device)
        whole = NodeBuffer(cams, batch=batch, device=device)
        whole.use_bounds = False  # the full-image passes, as on CUDA
        rim_r, rim_w = RimBuffer(reused, capacity=200), RimBuffer(whole, capacity=200)
        seen = []
        for k, (move, scale) in enumerate(zip(moves, scales)):
            shift = np.asarray(move) + 0.05 * np.arange(batch)[:, None] * (k % 2)
            verts = ((V[None] - V.mean(0)) * scale + V.mean(0) + shift[:, None]).astype(np.float32)
            verts = verts[0] if batch == 1 else verts
            a = reused.rasterize(verts, F).to_numpy()
            b = NodeBuffer(cams, batch=batch, device=device).rasterize(verts, F).to_numpy()
            c = whole.rasterize(verts, F).to_numpy()
            seen.append(int((c.face_id >= 0).sum()))
            for x in (b, c):
                for name in ("face_id", "node_id", "depth", "bary"):
                    assert np.array_equal(getattr(a, name), getattr(x, name)), (batch, k, name)
            assert np.array_equal(reused.silhouette.numpy(), whole.silhouette.numpy())
            ra, rw = rim_r.extract(seg).to_numpy(), rim_w.extract(seg).to_numpy()
            for p, q in zip(ra, rw):
                for name in ("uv", "points", "node", "segment"):
                    assert np.array_equal(p[name], q[name]), (batch, k, name)
        # the scene was seen, shrank, left every image (40 m up) and came back
        assert seen[0] > seen[2] > 0 and seen[3] == 0 and seen[4] > 0, seen


def test_faces_as_int32_pairs_equal_vec3i(device, rng):
    V, F = _scene(rng)
    cams = _cameras(rng, n=1)
    nb = NodeBuffer(cams, device=device)
    verts = wp.array(V.astype(np.float32), dtype=wp.vec3, device=device)
    a = nb.rasterize(verts, wp.array(F, dtype=wp.int32, device=device)).to_numpy()
    b = nb.rasterize(verts, wp.array(F, dtype=wp.vec3i, device=device)).to_numpy()
    assert np.array_equal(a.face_id, b.face_id)


def test_near_plane_skips_crossing_triangles(device, rng):
    """A camera inside a large box: the walls beside it cross the near plane and are skipped
    whole; the rest equals the reference under the same rule, and no skipped face shows."""
    V, F = _scene(rng)
    box = trimesh.creation.box(extents=[12.0, 12.0, 12.0])
    V = np.concatenate([V, box.vertices])
    F = np.concatenate([F, box.faces + len(V) - len(box.vertices)]).astype(np.int32)
    cams = _cameras(rng, n=2)
    arrays = NodeBuffer(cams, device=device).rasterize(V, F).to_numpy()
    for c, cam in enumerate(cams):
        z = cam.to_camera(V)[:, 2]
        crossing = np.flatnonzero(np.any(z[F] < 0.01, axis=1))
        assert crossing.size > 0  # the scene does exercise the rule
        assert not np.isin(arrays.face_id[c], crossing).any()
    # the box's walls seen from inside are triangles hundreds of pixels long at grazing
    # angles: their float32 perspective-corrected barycentrics lose one digit more (the worst
    # pixel over 60 seeds is 9.4e-4 off; a CI run's random camera failed 1e-4 at 2 of 6144)
    _check_against_reference(arrays, cams, V, F, bary_atol=20 * BARY_ATOL, bary_atol_all=20 * BARY_ATOL)


def test_distortion_projects_like_camera(device, rng):
    dist = [-0.2, 0.05, 1e-3, -1e-3, 0.0]
    V, F = _scene(rng)
    cams = _cameras(rng, n=2, dist=dist)
    nb = NodeBuffer(cams, device=device).rasterize(V, F)
    uvz = nb.uvz.numpy()[0]
    for c, cam in enumerate(cams):
        uv, z = cam.project(V, return_depth=True)
        # float32 projection of coordinates of ~100 px
        np.testing.assert_allclose(uvz[c, :, :2], uv, atol=2e-3)
        np.testing.assert_allclose(uvz[c, :, 2], z, rtol=1e-6)
    # straight image edges vs curved true edges: only boundary pixels may differ
    a = nb.to_numpy()
    for c, cam in enumerate(cams):
        ref_face, _, _ = raycast_reference(V, F, cam)
        agree = (a.face_id[c] >= 0) == (ref_face >= 0)
        assert agree.mean() > 0.98


def test_bad_inputs_raise(device):
    cams = [Camera.look_at("a", [3, 0, 0], [0, 0, 0], focal=50, size=(32, 24)),
            Camera.look_at("b", [0, 3, 0], [0, 0, 0], focal=50, size=(40, 24))]
    with pytest.raises(RenderError, match="one image size"):
        NodeBuffer(cams, device=device)
    nb = NodeBuffer(cams[:1], batch=2, device=device)
    with pytest.raises(RenderError, match=r"\(2, V\)"):
        nb.rasterize(np.zeros((5, 3), np.float32), np.zeros((1, 3), np.int32))
    with pytest.raises(RenderError, match="faces"):
        nb.rasterize(np.zeros((2, 5, 3), np.float32), np.zeros((4,), np.int32))


def test_camera_groups_on_host_threads_equal_one_launch(rng, monkeypatch):
    """On the CPU device the cameras are drawn in groups on host threads, on views of the
    buffers sliced along the camera axis: bit for bit what one launch over all gives."""
    V, F = _scene(rng)
    cams = _cameras(rng, n=3)
    shifts = rng.uniform(-0.2, 0.2, size=(2, 3))
    verts = (V[None] + shifts[:, None]).astype(np.float32)
    out = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("MOCAP_THREADS", threads)
        nb = NodeBuffer(cams, batch=2, device="cpu")
        assert len(nb._groups) == int(threads)
        for _ in range(2):  # the second call empties the keys of the first (use_bounds)
            a = nb.rasterize(verts[::-1].copy(), F).rasterize(verts, F).to_numpy()
        out[threads] = (a, nb.mask().copy())
    (a1, m1), (a3, m3) = out["1"], out["3"]
    for name in ("face_id", "bary", "depth", "node_id"):
        assert np.array_equal(getattr(a1, name), getattr(a3, name)), name
    assert np.array_equal(m1, m3) and m1.any()


def test_block_bounds_equal_model_bounds(device, rng):
    """CUDA's projection with the boxes of the projected vertices (``project_vertices_bounds``,
    a block reduction, then ``finish_bounds``) gives ``project_vertices``' projections and
    ``model_bounds``' boxes (one thread a view), call after call (the previous box moved
    along, the running extremes emptied again): a cloud partly outside the images, one with
    a non-finite vertex (the whole image), one of a single point (a degenerate box), one
    just behind a camera (that view empty), over several blocks of vertices; and the box of
    the vertices on a mesh's openings (``opening_box``) alike, against NumPy."""
    from mocap.camera import device_cameras
    from mocap.kernels import raster as kr
    from mocap.render import _ordered_int

    # the integer keys of the openings' extremes keep the floats' order
    x = np.sort(np.concatenate([rng.normal(0, 100, 500), [-3e38, 3e38, 0.0, -1e-40, 1e-40]]).astype(np.float32))
    assert np.all(np.diff(_ordered_int(x).astype(np.int64)) > 0)

    cams = [Camera.look_at(f"c{i}", [3.0 * np.cos(a), 3.0 * np.sin(a), 0.5], [0.0, 0.0, 0.0], focal=600.0,
                           size=(656, 490)) for i, a in enumerate((0.0, 2.0, 4.0))]
    W, H = cams[0].size
    B, C, V = 4, len(cams), 2 * kr.BOUNDS_BLOCK + 37
    pts = rng.normal(0.0, 0.6, size=(B, V, 3))
    pts[1, 5] = np.nan
    pts[2] = [0.1, -0.2, 0.3]
    behind = cams[0].center + 0.05 * (cams[0].center / np.linalg.norm(cams[0].center))
    pts[3] = behind + rng.uniform(-0.01, 0.01, size=(V, 3))
    dc = device_cameras(cams, device)
    far = 1 << 30
    start = np.tile(np.arange(8, dtype=np.int32), (B, C, 1))
    ref = wp.array(start, dtype=wp.int32, device=device)
    got = wp.array(start, dtype=wp.int32, device=device)
    extent = wp.array(np.broadcast_to(np.array([far, -far, far, -far, 0, 0], np.int32), (B, C, 6)).copy(),
                      dtype=wp.int32, device=device)
    uvz_ref = wp.zeros((B, C, V), dtype=wp.vec3, device=device)
    uvz = wp.zeros((B, C, V), dtype=wp.vec3, device=device)
    blk = kr.BOUNDS_BLOCK
    # the openings' box of a few vertices (the non-finite one among them), and of none
    rim_np = np.concatenate([[5], rng.choice(np.arange(6, V), size=20, replace=False)]).astype(np.int32)
    rims = [wp.array(rim_np, dtype=wp.int32, device=device), wp.zeros(0, dtype=wp.int32, device=device)]
    flags_np = np.zeros(V, np.int32)
    flags_np[rim_np] = 1
    flags = [wp.array(flags_np, dtype=wp.int32, device=device), rims[1]]
    holes_ref = wp.zeros((B, C, 4), dtype=wp.float32, device=device)
    holes = wp.zeros((B, C, 4), dtype=wp.float32, device=device)
    none = np.float32(3e38) * np.array([1, -1, 1, -1], np.float32)
    hole_extent = wp.array(np.tile(_ordered_int(none), (B, C, 1)), dtype=wp.int32, device=device)
    for k in range(3):
        verts = wp.array((pts + [0.05 * k, 0.0, 0.0]).astype(np.float32), dtype=wp.vec3, device=device)
        cam_args = [dc["K"], dc["dist"], dc["R"], dc["t"]]
        wp.launch(kr.project_vertices, dim=(B, C, V), inputs=[verts] + cam_args, outputs=[uvz_ref], device=device)
        rim = rims[k % 2]
        before = wp.array(ref.numpy(), dtype=wp.int32, device=device)
        wp.launch(kr.model_bounds, dim=(B, C), inputs=[verts] + cam_args + [0, uvz_ref, W, H, 0.1, rim],
                  outputs=[ref, holes_ref], device=device)
        # projecting as it bounds (the CPU's render): the same projections, boxes and openings
        uvz_one, holes_one = wp.zeros_like(uvz_ref), wp.zeros_like(holes_ref)
        wp.launch(kr.model_bounds, dim=(B, C), inputs=[verts] + cam_args + [1, uvz_one, W, H, 0.1, rim],
                  outputs=[before, holes_one], device=device)
        a, b = uvz_one.numpy(), uvz_ref.numpy()
        assert np.array_equal(np.isnan(a), np.isnan(b)) and np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])
        assert np.array_equal(before.numpy(), ref.numpy()) and np.array_equal(holes_one.numpy(), holes_ref.numpy())
        wp.launch(kr.project_vertices_bounds, dim=(B, C, -(-V // blk) * blk),
                  inputs=[verts] + cam_args + [W, H, 0.1, flags[k % 2]], outputs=[uvz, extent, hole_extent],
                  device=device, block_dim=blk)
        wp.launch(kr.finish_bounds, dim=(B, C), inputs=[W, H], outputs=[extent, hole_extent, got, holes],
                  device=device)
        a, b = uvz.numpy(), uvz_ref.numpy()
        assert np.array_equal(np.isnan(a), np.isnan(b)) and np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])
        assert np.array_equal(got.numpy(), ref.numpy()), k
        assert np.all(extent.numpy() == [far, -far, far, -far, 0, 0])
        assert np.all(hole_extent.numpy() == _ordered_int(none))
        assert np.array_equal(holes.numpy(), holes_ref.numpy())
        want = np.tile(none, (B, C, 1))  # none: empty
        if k % 2 == 0:
            q = b[:, :, rim_np]
            bad = np.any(np.isnan(q[..., :2]) | (q[..., 2:] < 0.1), axis=(2, 3))
            with np.errstate(invalid="ignore"):
                want = np.stack([q[..., 0].min(-1), q[..., 0].max(-1), q[..., 1].min(-1), q[..., 1].max(-1)], -1)
            want[bad] = np.float32(3e38) * np.array([-1, 1, -1, 1], np.float32)
        np.testing.assert_array_equal(holes_ref.numpy(), want)
    box = ref.numpy()[:, :, :4]
    assert box[0, 0, 0] == 0 or box[0, 0, 1] == H - 1  # partly outside: clamped
    assert all(list(box[1, c]) == [0, H - 1, 0, W - 1] for c in range(C))  # non-finite: the whole image
    assert box[2, 0, 0] >= box[2, 0, 1] - 1  # a point: at most a pixel's box
    assert box[3, 0, 0] > box[3, 0, 1]  # behind camera 0: empty



def test_resolve_by_lanes_equals_resolve_by_runs(device, rng):
    """CUDA's resolve of the boxes by ``lanes`` threads a row (each every lanes-th column of
    the box) writes what the resolve by runs of columns writes, and empties the same keys."""
    from mocap.kernels import raster as kr

    V, F = _scene(rng)
    cams = _cameras(rng, n=2)
    nb = NodeBuffer(cams, batch=1, device=device)
    nb.use_bounds = True
    small = (V - V.mean(0)) * 0.3 + V.mean(0)  # a box inside the image
    verts = wp.array(small.astype(np.float32)[None], dtype=wp.vec3, device=device)
    faces = wp.array(F, dtype=wp.vec3i, device=device)
    for _ in range(2):  # the projections and the boxes (the second: no whole-image first box)
        nb.rasterize(verts, faces)
    B, C, H, W = nb._keys.shape
    outs = []
    for lanes, dim4 in ((0, W), (7, 7)):
        keys = wp.full((B, C, H, W), wp.uint64(0xFFFFFFFFFFFFFFFF), dtype=wp.uint64, device=device)
        wp.launch(kr.raster_faces, dim=(B, C, len(F), 1), inputs=[nb._uvz, faces, W, H, nb.near, 1, 0,
                                                                          nb._openings], outputs=[keys], device=device)
        assert (keys.numpy() != np.uint64(0xFFFFFFFFFFFFFFFF)).any()
        shape = (B, C, H, W)
        bufs = [wp.full(shape, -5, dtype=wp.int32, device=device), wp.zeros(shape, dtype=wp.vec2, device=device),
                wp.zeros(shape, dtype=wp.float32, device=device), wp.full(shape, -5, dtype=wp.int32, device=device),
                wp.zeros(shape, dtype=wp.uint8, device=device)]
        wp.launch(kr.resolve, dim=(B, C, H, dim4), inputs=[keys, nb._uvz, verts, faces, 1, nb._bounds, 1, 1, lanes],
                  outputs=bufs, device=device)
        outs.append([keys.numpy()] + [b.numpy() for b in bufs])
    for a, b in zip(*outs):
        assert np.array_equal(a, b)
    assert (outs[0][1] >= 0).any() and (outs[0][1] == -5).any()  # the boxes only, and something seen


def _open_tube():
    """A closed cylinder with its top cap's faces removed (an open, outward-wound tube)."""
    cyl = trimesh.creation.cylinder(radius=0.3, height=1.0, sections=24)
    V, F = np.asarray(cyl.vertices), np.asarray(cyl.faces)
    top = np.all(V[F][:, :, 2] > 0.49, axis=1)
    return V, F[~top].astype(np.int32)


@pytest.mark.parametrize("flip", [False, True])
def test_front_faces_draw_what_both_sides_draw(device, rng, flip):
    """A ``FrontFaces`` skips back faces except where they may show through the mesh's
    openings: an open tube seen from all round, into its opening from above and from below
    (its inside, back faces, fills the opening's pixels), gives the buffers of both sides;
    the same wound inwards (cull -1); the bundled closed and cut models are recognised."""
    from mocap.render import FrontFaces, front_faces

    V, F = _open_tube()
    if flip:
        F = F[:, ::-1].copy()
    ff = front_faces(F, V, device)
    assert ff is not None and ff.cull == (-1 if flip else 1)
    assert ff.opening is not None and len(ff.opening) == 24
    eyes = [[2.5 * np.cos(a), 2.5 * np.sin(a), h] for a, h in zip(rng.uniform(0, 2 * np.pi, 6), (-1, 0, 0.4, 1, 2, 3))]
    eyes += [[0.05, 0.02, 2.5], [0.3, -0.1, 1.8]]  # looking down into the opening
    cams = [Camera.look_at(f"c{i}", e, [0.0, 0.0, 0.0], focal=150.0, size=(96, 80)) for i, e in enumerate(eyes)]
    both = NodeBuffer(cams, device=device).rasterize(V.astype(np.float32), F).to_numpy()
    front = NodeBuffer(cams, device=device).rasterize(V.astype(np.float32), ff).to_numpy()
    np.testing.assert_array_equal(front.face_id >= 0, both.face_id >= 0)
    assert np.array_equal(ff.on_opening.numpy(), np.isin(np.arange(len(V)), ff.opening.numpy()).astype(np.int32))
    # made by hand without the per-vertex flags: the buffer makes them (CUDA reads them)
    hand = NodeBuffer(cams, device=device).rasterize(V.astype(np.float32), FrontFaces(ff.faces, ff.cull, ff.opening))
    np.testing.assert_array_equal(hand.face_id.numpy(), front.face_id)
    # a pixel may change where a front and a back face meet at the same depth (the silhouette)
    assert np.mean(front.face_id != both.face_id) < 1e-3
    # the cameras above see the inside: back faces are what those pixels show
    normal = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]) * (-1 if flip else 1)
    inside = 0
    for c in (6, 7):
        fid = both.face_id[c]
        seen = fid[fid >= 0]
        inside += int(np.sum(np.einsum("ij,ij->i", normal[seen], V[F[seen, 0]] - cams[c].center) > 0))
    assert inside > 200
    # taken for a closed mesh (no openings' box) the tube would show holes there
    blind = NodeBuffer(cams, device=device).rasterize(V.astype(np.float32), FrontFaces(ff.faces, ff.cull, None))
    lost = (both.face_id >= 0) & (blind.face_id.numpy() < 0)
    assert lost[6:].sum() > 200 and not lost[0].any()  # the one from below sees no inside
    cyl = trimesh.creation.cylinder(radius=0.3, height=1.0, sections=24)
    assert front_faces(cyl.faces, cyl.vertices, device).opening is None
    bad = F.copy()
    bad[0] = bad[0, ::-1]  # one face wound the other way
    assert front_faces(bad, V, device) is None
    # a second part wound the other way: no common sense; a flat sheet beside: any sense
    box = trimesh.creation.box(extents=[0.2, 0.2, 0.2])
    other = (np.asarray(box.faces) if flip else np.asarray(box.faces)[:, ::-1]) + len(V)  # against the tube
    V2 = np.concatenate([V, np.asarray(box.vertices) + [1.0, 0.0, 0.0]])
    assert front_faces(np.concatenate([F, other]), V2, device) is None
    assert front_faces(np.concatenate([F, other[:, ::-1]]), V2, device).cull == (-1 if flip else 1)
    sheet = np.array([[0, 1, 2]]) + len(V)
    V3 = np.concatenate([V, [[2.0, 0.0, 0.0], [2.0, 0.3, 0.0], [2.0, 0.0, 0.3]]])
    for s in (sheet, sheet[:, ::-1]):
        assert front_faces(np.concatenate([F, s]), V3, device).cull == (-1 if flip else 1)


def test_front_faces_of_the_bundled_models(device):
    """full_body is closed; upper_torso is open at its cut (two loops of vertices)."""
    import mocap
    from mocap.render import front_faces

    full = mocap.load_model("full_body")
    assert front_faces(full.faces, full.rest_vertices, device).opening is None
    upper = mocap.load_model("upper_torso")
    ff = front_faces(upper.faces, upper.rest_vertices, device)
    rim = ff.opening.numpy()
    assert ff.cull == 1 and len(rim) > 10
    open_faces = np.asarray(upper.faces)[np.asarray(upper.face_open, bool)]
    assert set(rim.tolist()) <= set(open_faces.ravel().tolist())
