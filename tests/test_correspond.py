"""Contour correspondences (kernels/correspond.py) against NumPy references."""

import numpy as np
import pytest
import warp as wp

from mocap.camera import Camera, device_cameras
from mocap.kernels import correspond as kk
from mocap.pose import match_pairs_numpy

# float32 distances of points a few metres away: ~1e-6 relative
_DIST_TOL = 1e-4  # pixels


def _cams():
    return [
        Camera.look_at("a", [3.0, 0.2, 1.2], [0, 0, 1.0], focal=500.0, size=(160, 120),
                       dist=[-0.1, 0.02, 0.001, 0.0005, 0.0]),
        Camera.look_at("b", [-0.3, 3.2, 1.5], [0, 0, 1.0], focal=520.0, size=(160, 120)),
    ]


def _match_pairs(img_n, img_m, icount, X, rc, dc, two_sided, rule, outs, hist, device):
    """``rim_order``, ``match_bounds``, then the pruned ``match_pairs``, as
    ``ChainSolver.match`` runs them (the rim points' pixels from ``rule.uv``). Returns the
    order."""
    B, C, NI = img_n.shape
    NR = X.shape[2]
    n_super = -(-(-(-NR // kk.RIM_CHUNK)) // kk.RIM_SUPER)
    bounds = (wp.zeros((B, C, -(-NR // kk.RIM_CHUNK)), dtype=wp.vec3, device=device),
              wp.zeros((B, C, -(-NR // kk.RIM_CHUNK)), dtype=wp.float32, device=device),
              wp.zeros((B, C, -(-NI // kk.LINE_CHUNK)), dtype=wp.vec2, device=device),
              wp.zeros((B, C, n_super), dtype=wp.vec3, device=device),
              wp.zeros((B, C, n_super), dtype=wp.float32, device=device))
    keys, tmp, order = (wp.zeros((B, C, NR), dtype=wp.int32, device=device) for _ in range(3))
    wp.launch(kk.rim_order, dim=(B, C), inputs=[rule.uv, rc],
              outputs=[keys, tmp, wp.zeros((B, C, 128), dtype=wp.int32, device=device), order], device=device)
    ins = [img_n, img_m, icount, X, rc]
    wp.launch(kk.match_bounds, dim=(B, C, max(bounds[0].shape[2], bounds[2].shape[2])),
              inputs=ins + [order, dc["center"]], outputs=list(bounds), device=device)
    wp.launch(kk.match_pairs, dim=(B, C, NI + NR),
              inputs=ins + [dc["R"], dc["t"], dc["focal"], dc["center"], order, *bounds, two_sided, rule],
              outputs=list(outs) + [hist], device=device)
    return order


def _partial_pairs(img_n, img_m, icount, X, rc, dc, rule, chunk, device):
    """The chunked search of CUDA (``match_partial`` + ``match_finish``): outputs and histogram."""
    B, C, NI = img_n.shape
    NR = X.shape[2]
    keys = wp.zeros((B, C, NI + NR), dtype=wp.uint64, device=device)
    keys.fill_(kk.NO_KEY)
    outs = [wp.zeros((B, C, NI + NR), dtype=t, device=device) for t in (wp.int32, wp.vec3, wp.vec3, wp.float32)]
    hist = wp.zeros((B, C, kk.HIST_BINS), dtype=wp.int32, device=device)
    wp.launch(kk.match_partial, dim=(B, C, NI + NR, (max(NI, NR) + chunk - 1) // chunk),
              inputs=[img_n, img_m, icount, X, rc, 1, rule, chunk], outputs=[keys], device=device)
    wp.launch(kk.match_finish, dim=(B, C, NI + NR), inputs=[keys, img_n, img_m, X, dc["R"], dc["t"], dc["focal"]],
              outputs=outs + [hist], device=device)
    return outs, hist


def test_match_pairs_equals_reference(device, rng):
    cams = _cams()
    C, NI, NR = len(cams), 40, 60
    dc = device_cameras(cams, device)
    # image points: projections of random points near the body plus noise
    X = rng.normal([0, 0, 1.0], 0.3, size=(C, NR, 3)).astype(np.float32)
    img = np.zeros((1, C, NI, 2), np.float32)
    for c, cam in enumerate(cams):
        img[0, c] = cam.project(rng.normal([0, 0, 1.0], 0.3, size=(NI, 3)))
    img_count = np.array([[NI - 5, NI]], np.int32)
    rim_count = np.array([[NR, NR - 7]], np.int32)
    img_n = wp.zeros((1, C, NI), dtype=wp.vec3, device=device)
    img_m = wp.zeros((1, C, NI), dtype=wp.vec3, device=device)
    wp_img = wp.array(img, dtype=wp.vec2, device=device)
    wp_icount = wp.array(img_count, dtype=wp.int32, device=device)
    wp.launch(kk.contour_rays, dim=(1, C, NI),
              inputs=[wp_img, wp_icount, dc["K"], dc["dist"], dc["R"], dc["center"]],
              outputs=[img_n, img_m], device=device)
    # rays agree with Camera.pixel_rays
    for c, cam in enumerate(cams):
        n_ref, m_ref = cam.pixel_rays(img[0, c, : img_count[0, c]].astype(np.float64))
        np.testing.assert_allclose(img_n.numpy()[0, c, : img_count[0, c]], n_ref, atol=1e-5)
        np.testing.assert_allclose(img_m.numpy()[0, c, : img_count[0, c]], m_ref, atol=1e-4)
    NP = NI + NR
    # rim pixels and image silhouettes for the partial-model rule (off here: unmodelled = 0)
    rim_uv = np.stack([cam.project(X[c]) for c, cam in enumerate(cams)]).astype(np.float32)
    sil = np.zeros((1, C, 120, 160), np.uint8)
    sil[..., 20:100, 40:120] = 255
    unmod = np.zeros((1, C), np.int32)
    # the cut plane at model-frame height 1.0 (identity root): rim points up to 0.15 m above
    # it and everything below may lose their pull
    M = np.eye(4)
    cut = (1.0, 1.0, 0.15)
    rule = kk.RimRule()
    rule.uv = wp.array(rim_uv[None], dtype=wp.vec2, device=device)
    rule.mask = wp.array(sil, dtype=wp.uint8, device=device)
    rule.unmodelled = wp.array(unmod, dtype=wp.int32, device=device)
    rule.inside_px = 3
    rule.M_R = wp.array(M[None, :3, :3].astype(np.float32), dtype=wp.mat33, device=device)
    rule.M_t = wp.array(M[None, :3, 3].astype(np.float32), dtype=wp.vec3, device=device)
    rule.cut = wp.vec3(*cut)
    outs = [wp.zeros((1, C, NP), dtype=t, device=device) for t in (wp.int32, wp.vec3, wp.vec3, wp.float32)]
    hist = wp.zeros((1, C, kk.HIST_BINS), dtype=wp.int32, device=device)
    _match_pairs(img_n, img_m, wp_icount, wp.array(X[None], dtype=wp.vec3, device=device),
                 wp.array(rim_count, dtype=wp.int32, device=device), dc, 1, rule, outs, hist, device)
    rim, n, m, d = (o.numpy()[0] for o in outs)
    ref = match_pairs_numpy(img_n.numpy()[0], img_m.numpy()[0], img_count[0], X, rim_count[0],
                            np.stack([c.R for c in cams]), np.stack([c.t for c in cams]),
                            dc["focal"].numpy())
    valid = ref[0] >= 0
    np.testing.assert_array_equal(rim >= 0, valid)
    # nearest indices agree except for float32 near-ties; distances always agree
    np.testing.assert_allclose(d[valid], ref[3][valid], atol=_DIST_TOL, rtol=1e-4)
    assert np.mean(rim[valid] == ref[0][valid]) > 0.98
    assert hist.numpy().sum() == valid.sum()

    # the chunked search (CUDA's path) finds exactly the single loop's pairs, at chunk
    # sizes that split both partner lists unevenly and that hold them whole
    for chunk in (7, 64):
        outs2, hist2 = _partial_pairs(img_n, img_m, wp_icount, wp.array(X[None], dtype=wp.vec3, device=device),
                                      wp.array(rim_count, dtype=wp.int32, device=device), dc, rule, chunk, device)
        for a, b in zip(outs, outs2):
            np.testing.assert_array_equal(a.numpy(), b.numpy())
        np.testing.assert_array_equal(hist.numpy(), hist2.numpy())

    # camera 1 shows parts the model lacks: its rim points well inside the silhouette pull
    # no more (both searches), the others keep their pairs; the reference agrees
    unmod[0, 1] = 1
    rule.unmodelled = wp.array(unmod, dtype=wp.int32, device=device)
    ref2 = match_pairs_numpy(img_n.numpy()[0], img_m.numpy()[0], img_count[0], X, rim_count[0],
                             np.stack([c.R for c in cams]), np.stack([c.t for c in cams]), dc["focal"].numpy(),
                             rim_uv=rim_uv, img_mask=sil[0], unmodelled=unmod[0], inside_px=3, M=M, cut=cut)
    dropped = (ref[0][1, NI:] >= 0) & (ref2[0][1, NI:] < 0)
    assert 5 < dropped.sum() < rim_count[0, 1] - 5
    assert np.all(X[1, np.flatnonzero(dropped), 2] < 1.15)  # none far above the cut
    np.testing.assert_array_equal(ref2[0][0], ref[0][0])
    Xw = wp.array(X[None], dtype=wp.vec3, device=device)
    rc = wp.array(rim_count, dtype=wp.int32, device=device)
    for chunk in (0, 16):
        if chunk == 0:
            outs3 = [wp.zeros((1, C, NP), dtype=t, device=device) for t in (wp.int32, wp.vec3, wp.vec3, wp.float32)]
            _match_pairs(img_n, img_m, wp_icount, Xw, rc, dc, 1, rule, outs3,
                         wp.zeros((1, C, kk.HIST_BINS), dtype=wp.int32, device=device), device)
        else:
            outs3, _ = _partial_pairs(img_n, img_m, wp_icount, Xw, rc, dc, rule, chunk, device)
        got = outs3[0].numpy()[0]
        np.testing.assert_array_equal(got[:, NI:] >= 0, ref2[0][:, NI:] >= 0)
        np.testing.assert_array_equal(got[0], outs[0].numpy()[0, 0])
    # rim_inside_px = 0 turns the rule off, as documented (and as the reference does)
    rule.inside_px = 0
    off = [wp.zeros((1, C, NP), dtype=t, device=device) for t in (wp.int32, wp.vec3, wp.vec3, wp.float32)]
    _match_pairs(img_n, img_m, wp_icount, Xw, rc, dc, 1, rule, off, wp.zeros_like(hist), device)
    np.testing.assert_array_equal(off[0].numpy(), outs[0].numpy())


def test_pruned_search_equals_the_exhaustive_one(device, rng):
    # contours as the tracker has them: rim points of a closed 3D curve in the row-major order
    # of their pixels (as write_rim writes them), image points along another sample of it, so
    # the chunks are compact and most are skipped; exact ties (a repeated rim point, a repeated
    # image point, in chunks far apart) must go to the first index, as in the exhaustive search
    cams = _cams()
    C, NI, NR = len(cams), 120, 300
    dc = device_cameras(cams, device)

    def ring(k, noise):
        a = np.sort(rng.uniform(0.0, 2.0 * np.pi, k))
        pts = np.stack([0.3 * np.cos(a), 0.15 * np.sin(a), 1.0 + 0.7 * np.sin(a)], axis=1)
        return pts + rng.normal(0.0, noise, pts.shape)

    X = np.zeros((1, C, NR, 3), np.float32)
    img = np.zeros((1, C, NI, 2), np.float32)
    for c, cam in enumerate(cams):
        P = ring(NR, 0.005)
        uv = np.rint(cam.project(P))
        X[0, c] = P[np.lexsort((uv[:, 0], uv[:, 1]))]
        img[0, c] = cam.project(ring(NI, 0.01))
        X[0, c, 200] = X[0, c, 37]
        img[0, c, 50] = cam.project(X[0, c, 37].astype(np.float64)[None])[0]  # its ray meets both
        img[0, c, 90] = img[0, c, 10]
    img_count = np.array([[NI - 3, NI]], np.int32)
    rim_count = np.array([[NR - 10, NR]], np.int32)
    img_n = wp.zeros((1, C, NI), dtype=wp.vec3, device=device)
    img_m = wp.zeros((1, C, NI), dtype=wp.vec3, device=device)
    icount = wp.array(img_count, dtype=wp.int32, device=device)
    wp.launch(kk.contour_rays, dim=(1, C, NI),
              inputs=[wp.array(img, dtype=wp.vec2, device=device), icount, dc["K"], dc["dist"], dc["R"],
                      dc["center"]], outputs=[img_n, img_m], device=device)
    rule = kk.RimRule()
    uv = np.stack([cam.project(X[0, c]) for c, cam in enumerate(cams)]).astype(np.float32)
    rule.uv = wp.array(uv[None], dtype=wp.vec2, device=device)
    rule.mask = wp.zeros((1, C, 1, 1), dtype=wp.uint8, device=device)
    rule.unmodelled = wp.zeros((1, C), dtype=wp.int32, device=device)
    rule.inside_px = 0
    rule.M_R = wp.array(np.eye(3, dtype=np.float32)[None], dtype=wp.mat33, device=device)
    rule.M_t = wp.zeros(1, dtype=wp.vec3, device=device)
    rule.cut = wp.vec3(0.0, 1.0, 0.0)
    Xw = wp.array(X, dtype=wp.vec3, device=device)
    rc = wp.array(rim_count, dtype=wp.int32, device=device)
    outs = [wp.zeros((1, C, NI + NR), dtype=t, device=device) for t in (wp.int32, wp.vec3, wp.vec3, wp.float32)]
    hist = wp.zeros((1, C, kk.HIST_BINS), dtype=wp.int32, device=device)
    order = _match_pairs(img_n, img_m, icount, Xw, rc, dc, 1, rule, outs, hist, device).numpy()[0]
    # the chunks' order: the rim indices sorted stably by the Morton code of 2-pixel cells
    for c in range(C):
        cell = np.clip((uv[c, : rim_count[0, c]] * 0.5).astype(int), 0, 1023)
        code = np.zeros(len(cell), np.int64)
        for bit in range(10):
            code |= ((cell[:, 0] >> bit) & 1) << (2 * bit) | ((cell[:, 1] >> bit) & 1) << (2 * bit + 1)
        np.testing.assert_array_equal(order[c, : rim_count[0, c]], np.argsort(code, kind="stable"))
    ref, ref_hist = _partial_pairs(img_n, img_m, icount, Xw, rc, dc, rule, 7, device)
    for a, b in zip(outs, ref):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    np.testing.assert_array_equal(hist.numpy(), ref_hist.numpy())
    rim = outs[0].numpy()[0]
    # the tie: the ray through the repeated rim point pairs with its first index
    np.testing.assert_array_equal(rim[:, 50], [37, 37])
    assert not np.any(rim[:, :NI] == 200)
    assert np.all(rim[0, :NI - 3] >= 0) and np.all(rim[1, NI:] == np.arange(NR))
    # the pairs are the NumPy reference's (up to float32 near-ties)
    npref = match_pairs_numpy(img_n.numpy()[0], img_m.numpy()[0], img_count[0], X[0], rim_count[0],
                              np.stack([c.R for c in cams]), np.stack([c.t for c in cams]), dc["focal"].numpy())
    valid = npref[0] >= 0
    np.testing.assert_array_equal(rim >= 0, valid)
    assert np.mean(rim[valid] == npref[0][valid]) > 0.98


def test_threshold_is_floored_median(device, rng):
    d = rng.exponential(4.0, size=(1, 2, 500)).astype(np.float32)
    hist = np.zeros((1, 2, kk.HIST_BINS), np.int32)
    bins = np.clip(np.floor(12.0 * np.log2(1.0 + d)), 0, kk.HIST_BINS - 1).astype(int)
    for c in range(2):
        np.add.at(hist[0, c], bins[0, c], 1)
    thr = wp.zeros((1, 2), dtype=wp.float32, device=device)
    cnt = wp.zeros((1, 2), dtype=wp.int32, device=device)
    wp.launch(kk.pair_thresholds, dim=(1, 2), inputs=[wp.array(hist, dtype=wp.int32, device=device), 3.0, 5.0],
              outputs=[thr, cnt], device=device)
    med = np.median(d, axis=2)[0]
    # the histogram median is within one log bin (2^(1/12) - 1 ~ 6 %) of the true median
    np.testing.assert_allclose(thr.numpy()[0], np.maximum(3.0 * med, 5.0), rtol=0.08)
    np.testing.assert_array_equal(cnt.numpy()[0], [500, 500])
    wp.launch(kk.pair_thresholds, dim=(1, 2), inputs=[wp.array(hist, dtype=wp.int32, device=device), 3.0, 500.0],
              outputs=[thr, cnt], device=device)
    np.testing.assert_allclose(thr.numpy()[0], [500.0, 500.0])


@pytest.mark.parametrize("parts", [1, 8])
def test_silhouette_overlap_counts(device, rng, parts):
    """The counts, a row a thread (the CPU's) and a row in parts (CUDA's)."""
    img = (rng.random((2, 3, 20, 30)) > 0.5).astype(np.uint8)
    face = np.where(rng.random((2, 3, 20, 30)) > 0.4, 7, -1).astype(np.int32)
    counts = wp.zeros((2, 3, 3), dtype=wp.int32, device=device)
    wp.launch(kk.silhouette_overlap, dim=(2, 3, 20, parts),
              inputs=[wp.array(img, dtype=wp.uint8, device=device), wp.array(face, dtype=wp.int32, device=device),
                      parts], outputs=[counts], device=device)
    a, m = img > 0, face >= 0
    ref = np.stack([(a & m).sum((2, 3)), (a | m).sum((2, 3)), a.sum((2, 3))], axis=-1)
    np.testing.assert_array_equal(counts.numpy(), ref)


def test_silhouette_overlap_shared_image(device, rng):
    img = (rng.random((1, 2, 12, 16)) > 0.5).astype(np.uint8)
    face = np.where(rng.random((3, 2, 12, 16)) > 0.5, 1, -1).astype(np.int32)
    counts = wp.zeros((3, 2, 3), dtype=wp.int32, device=device)
    wp.launch(kk.silhouette_overlap, dim=(3, 2, 12, 1),
              inputs=[wp.array(img, dtype=wp.uint8, device=device), wp.array(face, dtype=wp.int32, device=device), 1],
              outputs=[counts], device=device)
    a, m = img > 0, face >= 0
    np.testing.assert_array_equal(counts.numpy()[..., 0], (a & m).sum((2, 3)))
    np.testing.assert_array_equal(counts.numpy()[..., 2], np.broadcast_to(a.sum((2, 3)), (3, 2)))
