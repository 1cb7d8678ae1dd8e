"""Rim and image-contour extraction against their NumPy references and their definitions."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp

from mocap.camera import Camera
from mocap.geometry import exp_so3
from mocap.render import (
    ContourBuffer,
    NodeBuffer,
    RenderError,
    RimBuffer,
    boundary_reference,
    rim_reference,
)

# float32 blend of float32 vertices, metres around 1
POINT_ATOL = 1e-5
# a rim point is the surface point seen through the pixel centre: it projects back into it
REPROJECT_PX = 0.5
SIZE = (72, 54)


def _random_masks(rng, n=3, h=40, w=50):
    masks = np.zeros((n, h, w), np.uint8)
    rows, cols = np.mgrid[0:h, 0:w]
    for c in range(n):
        for _ in range(4):
            cy, cx, r = rng.uniform(-5, h + 5), rng.uniform(-5, w + 5), rng.uniform(3, 12)
            masks[c][(rows - cy) ** 2 + (cols - cx) ** 2 < r * r] = rng.integers(1, 256)
        masks[c][rng.random((h, w)) < 0.02] = 255  # isolated pixels are boundary too
    return masks


@pytest.mark.parametrize("capacity", [100000, 37])
def test_mask_boundary_matches_reference(device, rng, capacity):
    masks = _random_masks(rng)
    cb = ContourBuffer(*masks.shape, capacity=capacity, device=device)
    got = cb.extract(wp.array(masks, dtype=wp.uint8, device=device)).to_numpy()
    ref = boundary_reference(masks, capacity)
    total = cb.total.numpy()
    for c in range(len(masks)):
        assert np.array_equal(got[c], ref[c])
        assert len(got[c]) <= capacity
        # stride ceil(total / cap) keeps one point of each of ceil(total / stride) blocks
        stride = max(1, -(-total[c] // capacity))
        assert len(got[c]) == -(-total[c] // stride)
    if capacity < 100:
        assert (total > capacity).all()  # the subsampling path did run


@pytest.mark.parametrize("stride", [2, 3, 4])
def test_subsample_keeps_both_edges_of_every_span(device, stride):
    """Rows crossed by limbs hold two boundary pixels per limb (left and right edge). The
    subsample must not keep one side only: a fixed first-of-every-block rule kept every left
    edge and no right edge of such rows, which biased the fitted pose."""
    h, w = 120, 90
    masks = np.zeros((1, h, w), np.uint8)
    for c0 in (10, 40, 70):  # three upright bars ("limbs"), rows 5..114
        masks[0, 5:115, c0:c0 + 12] = 255
    total = ContourBuffer(1, h, w, capacity=10**6).extract(masks).total.numpy()[0]
    cb = ContourBuffer(1, h, w, capacity=-(-int(total) // stride), device=device)
    uv = cb.extract(wp.array(masks, dtype=wp.uint8, device=device)).to_numpy()[0].astype(int)
    assert cb.total.numpy()[0] == total and len(uv) == -(-int(total) // stride)
    cols, rows = uv[:, 0], uv[:, 1]
    inner = (rows > 5) & (rows < 114)  # the side edges, not the bars' top and bottom rows
    left = np.isin(cols[inner], (10, 40, 70)).sum()
    right = np.isin(cols[inner], (21, 51, 81)).sum()
    assert left + right == inner.sum()
    assert abs(left - right) < 0.2 * (left + right), (left, right)
    assert np.array_equal(uv, boundary_reference(masks, cb.capacity)[0].astype(int))


def test_per_camera_run_scan_equals_numpy(device, rng):
    """The CUDA path's scan of the boundary runs (``scan_camera_runs``, which allocates
    nothing) is each camera's exclusive cumulative sum in row-major order, over several of
    its tiles."""
    from mocap.kernels import contour as kc

    counts = rng.integers(0, 5, (2, 3, 300, 29)).astype(np.int32)  # 8700 runs a view: three tiles
    counts[1, 2] = 0  # an empty camera
    assert counts.shape[2] * counts.shape[3] > 2 * kc.SCAN_CHUNK
    flat = counts.reshape(6, -1)
    run_count = wp.array(flat, dtype=wp.int32, device=device)
    run_offset = wp.full(flat.shape, -1, dtype=wp.int32, device=device)
    wp.launch_tiled(kc.scan_camera_runs, dim=(6,), inputs=[run_count], outputs=[run_offset],
                    block_dim=kc.SCAN_BLOCK, device=device)
    np.testing.assert_array_equal(run_offset.numpy(), np.cumsum(flat, axis=-1) - flat)


def test_mask_boundary_definition(rng):
    """Independent of the reference: foreground with a background 4-neighbour (outside the
    image counts as background), and every such pixel is found."""
    masks = _random_masks(rng, n=1)
    got = ContourBuffer(*masks.shape, capacity=10**6).extract(masks).to_numpy()[0].astype(int)
    m = masks[0] != 0
    h, w = m.shape
    expected = set()
    for r, c in zip(*np.nonzero(m)):
        nbrs = [(r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)]
        if any(not (0 <= y < h and 0 <= x < w) or not m[y, x] for y, x in nbrs):
            expected.add((c, r))
    assert set(map(tuple, got)) == expected


def _scene(rng):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.45)
    box = trimesh.creation.box(extents=[0.3, 0.5, 0.4])
    V = np.concatenate([
        np.asarray(sphere.vertices) @ exp_so3(rng.normal(size=3)).T,
        np.asarray(box.vertices) @ exp_so3(rng.normal(size=3)).T + rng.uniform(-0.5, 0.5, 3),
    ])
    F = np.concatenate([sphere.faces, box.faces + len(sphere.vertices)]).astype(np.int32)
    seg = np.concatenate([np.zeros(len(sphere.vertices)), np.ones(len(box.vertices))]).astype(np.int32)
    # a second segment on the sphere, so faces that straddle segments occur
    seg[: len(sphere.vertices)][sphere.vertices[:, 2] > 0.1] = 2
    return V, F, seg


def _cameras(rng, n=3, dist=None):
    return [
        Camera.look_at(f"c{i}", [3 * np.cos(a), 3 * np.sin(a), rng.uniform(-1, 1)], [0, 0, 0],
                       focal=rng.uniform(60, 80), size=SIZE, dist=dist)
        for i, a in enumerate(rng.uniform(0, 2 * np.pi, n))
    ]


@pytest.mark.parametrize("dist", [None, [-0.1, 0.02, 0.0, 0.0, 0.0]])
def test_rim_properties(device, rng, dist):
    V, F, seg = _scene(rng)
    cams = _cameras(rng, dist=dist)
    nb = NodeBuffer(cams, device=device).rasterize(V, F)
    rim = RimBuffer(nb, capacity=4000).extract(wp.array(seg, dtype=wp.int32, device=device))
    mask = nb.mask()
    node = nb.node_id.numpy()
    h, w = mask.shape[1:]
    for c, r in enumerate(rim.to_numpy()):
        assert len(r["uv"]) > 20  # a sphere of ~10 px radius has ~50 boundary pixels: enough to check
        cols, rows = r["uv"][:, 0].astype(int), r["uv"][:, 1].astype(int)
        assert mask[c, rows, cols].all()
        padded = np.pad(mask[c], 1, constant_values=False)
        bg_nbr = (~padded[rows, cols + 1] | ~padded[rows + 2, cols + 1]
                  | ~padded[rows + 1, cols] | ~padded[rows + 1, cols + 2])
        assert bg_nbr.all()
        uv = cams[c].project(r["points"])
        assert np.abs(uv - r["uv"]).max() < REPROJECT_PX
        assert np.array_equal(r["node"], node[c, rows, cols])
        assert np.array_equal(r["segment"], seg[r["node"]])


@pytest.mark.parametrize("capacity", [4000, 53])
def test_rim_matches_reference(device, rng, capacity):
    V, F, seg = _scene(rng)
    cams = _cameras(rng)
    nb = NodeBuffer(cams, device=device).rasterize(V, F)
    got = RimBuffer(nb, capacity=capacity).extract(seg).to_numpy()
    a = nb.to_numpy()
    ref = rim_reference(a.face_id, a.bary, a.node_id, V.astype(np.float32), F, seg, capacity)
    for g, r in zip(got, ref):
        assert np.array_equal(g["uv"], r["uv"])
        assert np.array_equal(g["node"], r["node"]) and np.array_equal(g["segment"], r["segment"])
        np.testing.assert_allclose(g["points"], r["points"], atol=POINT_ATOL)
        assert len(g["uv"]) <= capacity


@pytest.mark.parametrize("capacity", [4000, 53])
def test_rim_of_a_buffer_without_attributes_equals_a_full_one(device, rng, capacity):
    """A tracker's node buffer resolves face_id and the mask only (``attributes`` off); its
    rim extraction computes the barycentrics and nodes at the rim's pixels, so the rim, and
    the buffer's bary and node_id at those pixels (read by the constraint rows), are the full
    buffer's bit for bit, subsampled rims included."""
    V, F, seg = _scene(rng)
    cams = _cameras(rng)
    segw = wp.array(seg, dtype=wp.int32, device=device)
    full = NodeBuffer(cams, device=device).rasterize(V, F)
    ref = full.to_numpy()
    want = RimBuffer(full, capacity=capacity).extract(segw).to_numpy()
    lazy = NodeBuffer(cams, device=device)
    lazy.attributes = False
    # twice: the second raster pass leaves the first one's attributes in place
    for shift in (0.05, 0.0):
        lazy.rasterize((V + shift).astype(np.float32), F)
        got = RimBuffer(lazy, capacity=capacity).extract(segw).to_numpy()
    assert np.array_equal(lazy.face_id.numpy(), ref.face_id)
    assert np.array_equal(lazy.mask(), full.mask())
    bary, node = lazy.bary.numpy(), lazy.node_id.numpy()
    assert sum(len(r["uv"]) for r in got) > 50
    for c, (g, r) in enumerate(zip(got, want)):
        for name in ("uv", "points", "node", "segment"):
            assert np.array_equal(g[name], r[name]), name
        cols, rows = g["uv"][:, 0].astype(int), g["uv"][:, 1].astype(int)
        assert np.array_equal(bary[c, rows, cols], ref.bary[c, rows, cols])
        assert np.array_equal(node[c, rows, cols], ref.node_id[c, rows, cols])
    with pytest.raises(RenderError, match="attributes"):
        lazy.to_numpy()


def test_rim_runs_per_thread_do_not_change_it(device, rng):
    """The per-run kernels with several runs a thread (the CPU backend's whole row, or a
    count that does not divide the row) write the rim of one run a thread, bit for bit."""
    V, F, seg = _scene(rng)
    nb = NodeBuffer(_cameras(rng), device=device).rasterize(V, F)
    out = []
    for per in (1, 3, None):
        rim = RimBuffer(nb, capacity=200)
        rim._scan.per = rim._scan._run_count.shape[3] if per is None else per
        out.append(rim.extract(seg).to_numpy())
    assert sum(len(r["uv"]) for r in out[0]) > 50
    for got in out[1:]:
        for g, r in zip(got, out[0]):
            for name in ("uv", "points", "node", "segment"):
                assert np.array_equal(g[name], r[name]), name


def test_rim_batched_equals_single(device, rng):
    V, F, seg = _scene(rng)
    cams = _cameras(rng, n=2)
    poses = np.stack([V + s for s in rng.uniform(-0.2, 0.2, (2, 3))]).astype(np.float32)
    nb = NodeBuffer(cams, batch=2, device=device).rasterize(poses, F)
    batched = RimBuffer(nb, capacity=500).extract(seg)
    assert batched.count.shape == (2, 2)
    got = batched.to_numpy()
    single = NodeBuffer(cams, device=device)
    for b in range(2):
        one = RimBuffer(single.rasterize(poses[b], F), capacity=500).extract(seg).to_numpy()
        for c in range(2):
            assert np.array_equal(got[b * 2 + c]["uv"], one[c]["uv"])
            assert np.array_equal(got[b * 2 + c]["points"], one[c]["points"])


def test_bad_inputs_raise():
    cam = Camera.look_at("a", [3, 0, 0], [0, 0, 0], focal=50, size=(32, 24))
    nb = NodeBuffer([cam])
    with pytest.raises(RenderError, match="rasterize"):
        RimBuffer(nb, capacity=10).extract(np.zeros(3, np.int32))
    with pytest.raises(RenderError, match="capacity"):
        ContourBuffer(1, 24, 32, capacity=0)
    with pytest.raises(RenderError, match=r"\(1, 24, 32\)"):
        ContourBuffer(1, 24, 32, capacity=10).extract(np.zeros((1, 24, 31), np.uint8))
