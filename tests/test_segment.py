"""Level-set segmentation: each kernel of mocap.kernels.levelset against a NumPy reference,
then the Segmenter on small synthetic scenes and degenerate inputs."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import warp as wp
from scipy import ndimage

from mocap.kernels import levelset as K
from mocap.segment import SegmentConfig, SegmentError, Segmenter

# float32 evaluation of the same formulas as the float64 references; Phi is O(10) pixels
_STEP_RTOL = 1e-5
_STEP_ATOL = 2e-5
# histogram counts are sums of ~10^3 ones (exact in float32), the blur adds a few float32 roundings
_HIST_RTOL = 1e-5
# energy sums ~10^4 float32 terms of O(10) by atomic adds in arbitrary order
_ENERGY_RTOL = 1e-4
# signed distances are float32 lengths of at most ~100 pixels
_SDF_ATOL = 1e-4


# -- NumPy references ------------------------------------------------------------------------
def ref_heaviside(s, eps):
    return 0.5 + np.arctan(s / eps) / np.pi


def ref_heaviside_prime(s, eps):
    return eps / (np.pi * (eps * eps + s * s))


def _pad(phi):
    return np.pad(phi, ((0, 0), (1, 1), (1, 1)), mode="edge")


def ref_curvature(phi, kappa_max=1.0):
    p = _pad(phi.astype(np.float64))
    c0 = p[:, 1:-1, 1:-1]
    xm, xp = p[:, 1:-1, :-2], p[:, 1:-1, 2:]
    ym, yp = p[:, :-2, 1:-1], p[:, 2:, 1:-1]
    fx, fy = 0.5 * (xp - xm), 0.5 * (yp - ym)
    fxx, fyy = xp - 2 * c0 + xm, yp - 2 * c0 + ym
    fxy = 0.25 * (p[:, 2:, 2:] - p[:, :-2, 2:] - p[:, 2:, :-2] + p[:, :-2, :-2])
    g2 = fx * fx + fy * fy + 1e-8
    k = (fxx * fy * fy - 2 * fx * fy * fxy + fyy * fx * fx) / g2**1.5
    return np.clip(k, -kappa_max, kappa_max)


def ref_bins(image, bins):
    im = image.astype(np.int64) * bins // 256
    if image.ndim == 4:
        return ((im[..., 0] * bins + im[..., 1]) * bins + im[..., 2]).astype(np.int32)
    return im.astype(np.int32)


def ref_log_density(bin_index, phi, bins, n_bins, sigma, floor, colour, margin, band):
    C = phi.shape[0]
    hist = np.zeros((C, 2, n_bins))
    w = np.minimum(np.abs(phi.astype(np.float64)) / margin, 1.0) if margin > 0 else np.ones(phi.shape)
    if band > 0:
        w = np.where(phi < -band, 0.0, w)
    for c in range(C):
        inside = phi[c] > 0
        hist[c, 0] = np.bincount(bin_index[c][inside], weights=w[c][inside], minlength=n_bins)
        hist[c, 1] = np.bincount(bin_index[c][~inside], weights=w[c][~inside], minlength=n_bins)
    if sigma > 0:
        shape = (C, 2, bins, bins, bins) if colour else (C, 2, bins)
        h = hist.reshape(shape)
        radius = int(math.ceil(3 * sigma))
        x = np.arange(-radius, radius + 1)
        taps = np.exp(-0.5 * (x / sigma) ** 2)
        taps /= taps.sum()
        for axis in range(2, h.ndim):
            h = ndimage.convolve1d(h, taps, axis=axis, mode="constant", cval=0.0)
        hist = h.reshape(C, 2, n_bins)
    total = hist.sum(axis=2, keepdims=True)
    p = np.where(total > 0.5, (1 - floor) * hist / np.maximum(total, 1e-30) + floor / n_bins, 1.0 / n_bins)
    return np.log(p)


def ref_log_p2(log_p, bin_index, bg):
    C = bin_index.shape[0]
    cam = np.arange(C)[:, None, None]
    lp2 = log_p[cam, 1, bin_index]
    if bg is None:
        return lp2
    return np.logaddexp(bg[..., 0].astype(np.float64), lp2 + bg[..., 1])


def ref_local_stats(colour, phi, margin, band, block, radius, reg, min_weight):
    """Local Gaussians per block and region (levelset.local_accumulate + local_density):
    mean (C, GH, GW, 2, 3), the inverse of the covariance's Cholesky factor (..., 3, 3),
    -log det / 2 (NO_LOCAL where the window holds too little of the region)."""
    C, H, W = phi.shape
    GH, GW = -(-H // block), -(-W // block)
    w = np.minimum(np.abs(phi.astype(np.float64)) / margin, 1.0) if margin > 0 else np.ones(phi.shape)
    if band > 0:
        w = np.where(phi < -band, 0.0, w)
    x = colour.astype(np.float64)
    k = 2 * radius + 1
    mean = np.zeros((C, GH, GW, 2, 3))
    inv = np.tile(np.eye(3), (C, GH, GW, 2, 1, 1))
    norm = np.full((C, GH, GW, 2), -1.0e30)
    for region, side in enumerate((phi > 0, phi <= 0)):
        wr = np.where(side, w, 0.0)
        terms = [wr] + [wr * x[..., i] for i in range(3)] + [wr * x[..., i] * x[..., j] for i in range(3)
                                                               for j in range(3)]
        sums = []
        for t in terms:
            pad = np.zeros((C, GH * block, GW * block))
            pad[:, :H, :W] = t
            blocks = pad.reshape(C, GH, block, GW, block).sum(axis=(2, 4))
            sums.append(ndimage.convolve(blocks, np.ones((1, k, k)), mode="constant", cval=0.0))
        n = sums[0]
        ok = n >= max(min_weight, 1e-6)
        mu = np.stack(sums[1:4], -1) / np.maximum(n, 1e-30)[..., None]
        cov = np.stack(sums[4:], -1).reshape(C, GH, GW, 3, 3) / np.maximum(n, 1e-30)[..., None, None]
        cov = cov - mu[..., :, None] * mu[..., None, :] + reg * np.eye(3)
        mean[..., region, :] = np.where(ok[..., None], mu, 0.0)
        chol = np.linalg.cholesky(np.where(ok[..., None, None], cov, np.eye(3)))
        inv[..., region, :, :] = np.where(ok[..., None, None], np.linalg.inv(chol), np.eye(3))
        norm[..., region] = np.where(ok, -0.5 * np.log(np.linalg.det(np.where(ok[..., None, None], cov, np.eye(3)))),
                                     -1.0e30)
    return mean, inv, norm


def ref_local_densities(colour, mean, inv, norm, block):
    """(C, H, W) bilinear local log q1, log q2 (known centres' weighted sums) and the share
    known (levelset.local_log_densities)."""
    C, H, W = colour.shape[:3]
    GH, GW = norm.shape[1:3]
    fy = (np.arange(H) + 0.5) / block - 0.5
    fx = (np.arange(W) + 0.5) / block - 0.5
    y0, x0 = np.floor(fy).astype(int), np.floor(fx).astype(int)
    ty, tx = fy - y0, fx - x0
    x = colour.astype(np.float64)
    acc = np.zeros((2, C, H, W))
    known = np.zeros((C, H, W))
    cam = np.arange(C)[:, None, None]
    for dy in (0, 1):
        by = np.clip(y0 + dy, 0, GH - 1)[None, :, None]
        wy = (ty if dy else 1 - ty)[None, :, None]
        for dx in (0, 1):
            bx = np.clip(x0 + dx, 0, GW - 1)[None, None, :]
            wgt = wy * (tx if dx else 1 - tx)[None, None, :] * np.ones((C, 1, 1))
            ok = (norm[cam, by, bx, 0] > -1.0e30) & (norm[cam, by, bx, 1] > -1.0e30) & (wgt > 0)
            for region in (0, 1):
                e = x - mean[cam, by, bx, region]
                q = (np.einsum("...ij,...j->...i", inv[cam, by, bx, region], e) ** 2).sum(-1)
                acc[region] += np.where(ok, wgt * (norm[cam, by, bx, region] - 0.5 * q), 0.0)
            known += np.where(ok, wgt, 0.0)
    return acc[0], acc[1], known


def ref_data_ratio(log_p, bin_index, bg, clip, local=None):
    """Clipped log p1/p2 of the histograms (and background model), pooled with the local
    ratio (the background model mixed into q2) when ``local`` = (colour, mean, inv, norm,
    block, weight, log_bin) is given."""
    C = bin_index.shape[0]
    cam = np.arange(C)[:, None, None]
    f = np.clip(log_p[cam, 0, bin_index] - ref_log_p2(log_p, bin_index, bg), -clip, clip)
    if local is not None and local[5] > 0:
        a1, a2, known = ref_local_densities(*local[:5])
        a = local[5] * known
        k = np.maximum(known, 1e-30)
        lq1, lq2 = a1 / k + local[6], a2 / k + local[6]
        if bg is not None:
            lq2 = np.logaddexp(bg[..., 0].astype(np.float64), lq2 + bg[..., 1])
        f = np.where(known > 0, (1 - a) * f + a * np.clip(lq1 - lq2, -clip, clip), f)
    return f


def ref_evolve_step(phi, bin_index, log_p, prior_phi, dt, nu, eps, clip, lam, band=0.0, bg=None, local=None):
    phi64 = phi.astype(np.float64)
    C = phi.shape[0]
    ratio = ref_data_ratio(log_p, bin_index, bg, clip, local)
    force = ratio + nu * ref_curvature(phi)
    if lam > 0:
        force += np.clip(lam * prior_phi, -clip, clip)
    out = phi64 + dt * ref_heaviside_prime(phi64, eps) * force
    return np.where((band > 0) & (np.abs(phi64) > band), phi64, out)


def ref_energy(phi, bin_index, log_p, prior_phi, nu, eps, clip, lam, bg=None, local=None):
    phi64 = phi.astype(np.float64)
    C = phi.shape[0]
    lp2 = ref_log_p2(log_p, bin_index, bg)
    ratio = ref_data_ratio(log_p, bin_index, bg, clip, local)
    p = _pad(phi64)
    fx = 0.5 * (p[:, 1:-1, 2:] - p[:, 1:-1, :-2])
    fy = 0.5 * (p[:, 2:, 1:-1] - p[:, :-2, 1:-1])
    hp = ref_heaviside(phi64, eps)
    e = -(hp * ratio + lp2) + nu * ref_heaviside_prime(phi64, eps) * np.hypot(fx, fy)
    if lam > 0:
        e -= np.clip(lam * prior_phi, -clip, clip) * hp
    return e.reshape(C, -1).sum(axis=1)


def ref_nucleate_holes(phi, bin_index, log_p, prior_phi, bg, clip, lam, threshold, radius, local=None):
    C, H, W = phi.shape
    force = ref_data_ratio(log_p, bin_index, bg, clip, local)
    if lam > 0:
        force = force + np.clip(lam * prior_phi, -clip, clip)
    k = 2 * radius + 1
    # window sums and counts inside the image (no padding values)
    total = ndimage.uniform_filter(force, size=(1, k, k), mode="constant", cval=0.0) * k * k
    count = ndimage.uniform_filter(np.ones_like(force), size=(1, k, k), mode="constant", cval=0.0) * k * k
    out = phi.astype(np.float64).copy()
    out[(phi > 0) & (total < -threshold * count)] = -1.0
    return out


def ref_seeds(phi):
    """Sub-pixel zero crossings of each contour pixel, as jfa_seed."""
    C, H, W = phi.shape
    seed = np.full((C, H, W, 2), -1e9)
    for c in range(C):
        for r in range(H):
            for q in range(W):
                p = float(phi[c, r, q])
                inside = p > 0
                tx, sx, ty, sy = 2.0, 0, 2.0, 0
                for d in (-1, 1):
                    if 0 <= q + d < W and (phi[c, r, q + d] > 0) != inside:
                        t = p / (p - float(phi[c, r, q + d]))
                        if t < tx:
                            tx, sx = t, d
                    if 0 <= r + d < H and (phi[c, r + d, q] > 0) != inside:
                        t = p / (p - float(phi[c, r + d, q]))
                        if t < ty:
                            ty, sy = t, d
                if sx and sy:
                    if tx < 1e-6 or ty < 1e-6:
                        off = (0.0, 0.0)
                    else:
                        ix, iy = 1 / tx, 1 / ty
                        off = (sy * iy / (ix * ix + iy * iy), sx * ix / (ix * ix + iy * iy))
                elif sx:
                    off = (0.0, sx * tx)
                elif sy:
                    off = (sy * ty, 0.0)
                else:
                    continue
                seed[c, r, q] = (r + off[0], q + off[1])
    return seed


def ref_signed_distance(phi):
    """Jump flooding with the same steps as SegmentState, then the signed distance."""
    C, H, W = phi.shape
    seed = ref_seeds(phi)
    steps = []
    step = 1 << max(0, int(math.ceil(math.log2(max(H, W)))) - 1)
    while step >= 1:
        steps.append(step)
        step //= 2
    steps.append(1)
    rows, cols = np.mgrid[:H, :W]
    here = np.stack([rows, cols], axis=-1).astype(np.float64)
    for step in steps:
        best = seed.copy()
        d2 = np.where(best[..., 0] > -1e9, ((best - here) ** 2).sum(-1), 1e30)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                r = rows + dy * step
                q = cols + dx * step
                ok = (r >= 0) & (r < H) & (q >= 0) & (q < W)
                cand = np.full_like(seed, -1e9)
                cand[:, ok] = seed[:, r[ok], q[ok]]
                cd2 = np.where(cand[..., 0] > -1e9, ((cand - here) ** 2).sum(-1), 1e30)
                better = cd2 < d2
                best[better] = cand[better]
                d2 = np.where(better, cd2, d2)
        seed = best
    dist = np.where(seed[..., 0] > -1e9, np.sqrt(((seed - here) ** 2).sum(-1)), H + W)
    dist = np.minimum(dist, H + W)
    return np.where(phi > 0, dist, -dist)


# -- helpers -----------------------------------------------------------------------------------
def _blobs(rng, C, H, W, n=3):
    """Random union of ellipses per camera (bool (C, H, W)), never touching the border."""
    yy, xx = np.mgrid[:H, :W]
    out = np.zeros((C, H, W), bool)
    for c in range(C):
        for _ in range(n):
            cy, cx = rng.uniform(0.35, 0.65) * H, rng.uniform(0.35, 0.65) * W
            ay, ax = rng.uniform(0.12, 0.25) * H, rng.uniform(0.12, 0.25) * W
            out[c] |= ((yy - cy) / ay) ** 2 + ((xx - cx) / ax) ** 2 < 1
    return out


def _scene(rng, C, H, W, grey=False, noise=12.0):
    truth = _blobs(rng, C, H, W)
    bg = ndimage.uniform_filter(rng.uniform(0, 255, (C, H, W, 3)), size=(1, 3, 3, 1)) * 0.6
    fg = np.array([210.0, 150.0, 40.0]) + rng.normal(0, 15, (C, H, W, 3))
    img = np.where(truth[..., None], fg, bg) + rng.normal(0, noise, (C, H, W, 3))
    img = np.clip(img, 0, 255).astype(np.uint8)
    if grey:
        img = img.mean(axis=-1).astype(np.uint8)
    return img, truth


def _background_terms(rng, C, H, W):
    """Per-pixel background terms (C, H, W, 2) as BackgroundModel.terms makes them: learnt
    pixels with a log probability and log(1 - w), the others -1e4 and 0."""
    bg = np.zeros((C, H, W, 2), np.float32)
    learnt = rng.random((C, H, W)) < 0.7
    bg[..., 0] = np.where(learnt, rng.uniform(-12.0, -1.0, (C, H, W)), -1.0e4)
    bg[..., 1] = np.where(learnt, math.log(0.5), 0.0)
    return bg


def _local_case(rng, C, H, W, weight, block=4):
    """Random centred colours and the local statistics of a random Phi (the reference's),
    as (reference tuple for ref_data_ratio, Warp LocalStats on ``device`` made by _local_struct)."""
    colour = rng.uniform(-128.0, 127.0, (C, H, W, 3)).astype(np.float32)
    phi = _sdf(_blobs(rng, C, H, W))
    mean, inv, norm = ref_local_stats(colour.astype(np.float64), phi, 2.0, 0.0, block, 1, 40.0, 5.0)
    # camera 1: one region has no density in part of the grid (the left-out corners)
    norm[1, :, : norm.shape[2] // 2, 1] = -1.0e30
    mean, inv, norm = mean.astype(np.float32), inv.astype(np.float32), norm.astype(np.float32)
    log_bin = -7.3  # a value away from 0, so that it matters where the background model mixes in
    return (colour, mean.astype(np.float64), inv.astype(np.float64), norm.astype(np.float64), block, weight,
            log_bin), (colour, mean, inv, norm, block, weight, log_bin)


def _local_struct(device, colour, mean, inv, norm, block, weight, log_bin=0.0):
    st = K.LocalStats()
    st.colour = wp.array(colour, dtype=wp.vec3, device=device)
    st.mean = wp.array(mean, dtype=wp.vec3, device=device)
    st.inv = wp.array(inv, dtype=wp.mat33, device=device)
    st.norm = wp.array(norm, dtype=wp.float32, device=device)
    st.block = int(block)
    st.weight = float(weight)
    st.log_bin = float(log_bin)
    st.background = wp.array(np.ones(colour.shape[0], np.int32), dtype=wp.int32, device=device)
    return st


def _no_local(device, C, H, W):
    return _local_struct(device, np.zeros((C, H, W, 3), np.float32), np.zeros((C, 1, 1, 2, 3), np.float32),
                         np.tile(np.eye(3, dtype=np.float32), (C, 1, 1, 2, 1, 1)),
                         np.full((C, 1, 1, 2), -1.0e30, np.float32), 8, 0.0)


def _iou(a, b):
    a, b = a.astype(bool), b.astype(bool)
    return (a & b).sum() / max((a | b).sum(), 1)


def _sdf(mask):
    return np.where(mask, ndimage.distance_transform_edt(mask), -ndimage.distance_transform_edt(~mask)).astype(
        np.float32
    )


# -- kernels against references -------------------------------------------------------------------
def test_evolve_step_matches_numpy(device, rng):
    C, H, W, nb = 2, 24, 30, 64
    phi = (_sdf(_blobs(rng, C, H, W)) + rng.normal(0, 0.3, (C, H, W))).astype(np.float32)
    prior = _sdf(_blobs(rng, C, H, W))
    bin_index = rng.integers(0, nb, (C, H, W)).astype(np.int32)
    log_p = np.log(rng.dirichlet(np.ones(nb), size=(C, 2))).astype(np.float32)
    dt, nu, eps, clip, lam = 0.8, 0.7, 1.5, 3.0, 0.4
    bg = _background_terms(rng, C, H, W)
    ref_local, local = _local_case(rng, C, H, W, 0.6)
    none = _no_local(device, C, H, W)
    # one pixel per thread, and row segments per thread (8 does not divide W = 30); without
    # and with a narrow band (1.5 px leaves most pixels of the random blobs outside it);
    # without and with a per-pixel background model in p2; without and with local statistics
    for run, band, use_bg, use_local in ((1, 0.0, 0, 0), (8, 0.0, 0, 0), (1, 1.5, 0, 0), (8, 1.5, 0, 0),
                                         (1, 0.0, 1, 0), (8, 1.5, 1, 0), (1, 0.0, 0, 1), (8, 1.5, 1, 1)):
        ref = ref_evolve_step(phi, bin_index, log_p.astype(np.float64), prior.astype(np.float64), dt, nu, eps,
                              clip, lam, band, bg if use_bg else None, ref_local if use_local else None)
        if band:
            assert 0.2 < np.mean(np.abs(phi) > band) < 0.9
        out = wp.zeros((C, H, W), dtype=wp.float32, device=device)
        dim = (C, H, (W + run - 1) // run)
        phi_wp = wp.array(phi, device=device)
        # the data force at the band's pixels (all without a band); the step must not read
        # the others, which keep NaN
        force = wp.array(np.full((C, H, W), np.nan, np.float32), device=device)
        wp.launch(K.force_map, dim=dim,
                  inputs=[wp.array(bin_index, device=device), wp.array(log_p, device=device),
                          wp.array(prior, device=device), wp.array(bg, dtype=wp.vec2, device=device), use_bg,
                          _local_struct(device, *local) if use_local else none, clip, lam, phi_wp,
                          -band if band else -3.0e38, 0, run, 0, 0],
                  outputs=[force], device=device)
        assert np.isnan(force.numpy()).any() == (band > 0)
        wp.launch(K.evolve_step, dim=dim, inputs=[phi_wp, force, dt, nu, eps, band, run], outputs=[out],
                  device=device)
        np.testing.assert_allclose(out.numpy(), ref, rtol=_STEP_RTOL, atol=_STEP_ATOL)


def test_nucleate_holes_matches_numpy(device, rng):
    C, H, W, nb = 2, 26, 31, 40
    phi = _sdf(_blobs(rng, C, H, W))
    prior = _sdf(_blobs(rng, C, H, W))
    bin_index = rng.integers(0, nb, (C, H, W)).astype(np.int32)
    log_p = np.log(rng.dirichlet(np.ones(nb) * 0.3, size=(C, 2))).astype(np.float32)
    bg = _background_terms(rng, C, H, W)
    clip, lam, threshold, radius = 3.0, 0.2, 0.8, 2
    # a block deep inside camera 0's foreground whose colour bin says background, outside
    # the prior's pull: it must open whatever the random draws did elsewhere
    r0, q0 = np.unravel_index(np.argmax(phi[0]), phi[0].shape)
    blk = (0, slice(max(r0 - 4, 0), r0 + 5), slice(max(q0 - 4, 0), q0 + 5))
    bin_index[blk] = 0
    log_p[0, 0, 0], log_p[0, 1, 0] = -8.0, -1.0
    prior[blk] = 0.0
    bg[blk] = (-1.0e4, 0.0)
    ref_local, local = _local_case(rng, C, H, W, 0.3)
    for use_bg, use_local in ((0, 0), (1, 0), (1, 1)):
        ref = ref_nucleate_holes(phi, bin_index, log_p.astype(np.float64), prior.astype(np.float64),
                                 bg if use_bg else None, clip, lam, threshold, radius,
                                 ref_local if use_local else None)
        opened = (phi > 0) & (ref < 0)
        assert 0 < opened.sum() < (phi > 0).sum()  # the case opens some holes, not all
        out = wp.array(phi, device=device)
        # pixels the map skips keep garbage that no window may read
        force = wp.array(np.full((C, H, W), np.nan, np.float32), device=device)
        run = 8  # a run of columns per thread that does not divide W = 31
        dim = (C, H, (W + run - 1) // run)
        wp.launch(K.force_map, dim=dim,
                  inputs=[wp.array(bin_index, device=device), wp.array(log_p, device=device),
                          wp.array(prior, device=device), wp.array(bg, dtype=wp.vec2, device=device), use_bg,
                          _local_struct(device, *local) if use_local else _no_local(device, C, H, W), clip, lam,
                          out, 0.0, radius, run, 0, 0],
                  outputs=[force], device=device)
        assert np.isnan(force.numpy()).any()  # some run was far from every inside pixel
        wp.launch(K.nucleate_holes, dim=dim, inputs=[force, threshold, radius, run, 0, 0, W], outputs=[out],
                  device=device)
        np.testing.assert_array_equal(out.numpy(), ref.astype(np.float32))
        # over a box holding every inside pixel only (the CPU's force box): the same holes
        rows, cols = np.flatnonzero((phi > 0).any(axis=(0, 2))), np.flatnonzero((phi > 0).any(axis=(0, 1)))
        y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        boxed = wp.array(phi, device=device)
        wp.launch(K.nucleate_holes, dim=(C, y1 - y0, (x1 - x0 + run - 1) // run),
                  inputs=[force, threshold, radius, run, y0, x0, x1], outputs=[boxed], device=device)
        np.testing.assert_array_equal(boxed.numpy(), ref.astype(np.float32))


def test_holes_open_where_the_initial_mask_closed_a_gap(rng):
    # two blobs whose dilated union closes the gap between them: without hole opening the
    # gap stays foreground (Phi deep inside barely moves), with it the gap opens (the gap's
    # log p1/p2 ends near -2.2 here, the shape term adds ~0.4: a threshold of 1 nat opens it)
    C, H, W = 1, 80, 110
    yy, xx = np.mgrid[:H, :W]
    truth = np.zeros((C, H, W), bool)
    truth[0] = ((np.abs(xx - 40) < 12) | (np.abs(xx - 70) < 12)) & (np.abs(yy - 40) < 25)
    bgc, fgc = np.array([60.0, 90.0, 160.0]), np.array([200.0, 120.0, 50.0])
    img = np.where(truth[..., None], fgc, bgc) + rng.normal(0, 10, (C, H, W, 3))
    img = np.clip(img, 0, 255).astype(np.uint8)
    init = ndimage.binary_dilation(truth, structure=np.ones((1, 21, 21), bool))
    gap = (np.abs(xx - 55) < 2) & (np.abs(yy - 40) < 15)
    # the histograms alone (the local statistics' stronger ratio opens this gap by itself)
    hist = SegmentConfig(iterations=150, tol=0.0, local_weight=0.0)
    closed = Segmenter(dataclasses.replace(hist, hole_threshold=0.0), device="cpu").segment(img, init)
    opened = Segmenter(dataclasses.replace(hist, hole_threshold=1.0), device="cpu").segment(img, init)
    assert closed.masks[0][gap].mean() > 0.9 * 255
    assert opened.masks[0][gap].mean() < 0.1 * 255
    assert _iou(opened.masks[0], truth[0]) > 0.95 > _iou(closed.masks[0], truth[0])


@pytest.mark.parametrize("colour", [True, False])
def test_histograms_match_numpy(device, rng, colour):
    C, H, W = 2, 20, 26
    cfg = SegmentConfig(bins=8 if colour else 32, hist_sigma=1.3, floor=0.02, hist_margin=1.5, bg_band=3.0)
    state = Segmenter(cfg, device=device).bind(C, H, W, channels=3 if colour else 1)
    shape = (C, H, W, 3) if colour else (C, H, W)
    image = rng.integers(0, 256, shape).astype(np.uint8)
    phi = rng.normal(0, 3, (C, H, W)).astype(np.float32)
    phi[1] = -1.0  # camera 1: empty foreground, so its p1 is the uniform density
    state.set_images(wp.array(image, dtype=wp.uint8, device=device))
    np.testing.assert_array_equal(state.bin_index.numpy(), ref_bins(image, cfg.bins))
    wp.copy(state.phi, wp.array(phi, device=device))
    state.update_histograms()
    ref = ref_log_density(ref_bins(image, cfg.bins), phi, cfg.bins, state.n_bins, cfg.hist_sigma, cfg.floor, colour,
                          cfg.hist_margin, cfg.bg_band)
    np.testing.assert_allclose(state.log_p.numpy(), ref, rtol=_HIST_RTOL, atol=_HIST_RTOL)
    np.testing.assert_allclose(state.log_p.numpy()[1, 0], -math.log(state.n_bins), rtol=_HIST_RTOL)


def test_blur_by_lines_equals_the_blur_by_bins(device, rng):
    """The CPU's blur pass (a line of bins per thread) gives the per-bin kernel's sums, also
    on the lines of empty bins it skips (a sparse histogram, as a joint colour one is)."""
    b, C = 8, 2
    h = rng.random((C, 2, b ** 3)).astype(np.float32)
    h[rng.random(h.shape) < 0.9] = 0.0
    cube = h.reshape(C, 2, b, b, b)
    assert (cube == 0).all(axis=2).any() and (cube == 0).all(axis=4).any()  # empty lines to skip
    hist = wp.array(h, device=device)
    taps = wp.array(np.array([0.1, 0.2, 0.4, 0.2, 0.1], np.float32), device=device)
    for stride in (b * b, b, 1):
        out = [wp.array(np.full(h.shape, np.nan, np.float32), device=device) for _ in range(2)]
        wp.launch(K.hist_blur, dim=(C, 2, b ** 3), inputs=[hist, taps, 2, b, stride], outputs=[out[0]], device=device)
        wp.launch(K.hist_blur_lines, dim=(C, 2, b * b), inputs=[hist, taps, 2, b, stride], outputs=[out[1]],
                  device=device)
        assert np.array_equal(out[0].numpy(), out[1].numpy()), stride


@pytest.mark.parametrize("colour", [True, False])
def test_local_statistics_match_numpy(device, rng, colour):
    # 4 px blocks that do not divide 21 x 26, a window of 3 x 3 blocks, weights ramped over
    # 2.5 px, the background cut 3 px from the contour, and a minimum weight that leaves
    # some blocks without a density
    C, H, W = 2, 21, 26
    cfg = SegmentConfig(bins=8 if colour else 32, hist_margin=1.5, bg_band=3.0, local_block=4, local_radius=1,
                        local_reg=20.0, local_min_weight=12.0, local_margin=2.5)
    state = Segmenter(cfg, device=device).bind(C, H, W, channels=3 if colour else 1)
    shape = (C, H, W, 3) if colour else (C, H, W)
    image = rng.integers(0, 256, shape).astype(np.uint8)
    phi = (_sdf(_blobs(rng, C, H, W)) + rng.normal(0, 0.3, (C, H, W))).astype(np.float32)
    state.set_images(wp.array(image, dtype=wp.uint8, device=device))
    if colour:
        centred = image.astype(np.float64) - 128.0
    else:
        centred = np.zeros((C, H, W, 3))
        centred[..., 0] = image - 128.0
    np.testing.assert_array_equal(state.colour.numpy(), centred)
    wp.copy(state.phi, wp.array(phi, device=device))
    state.update_histograms()
    mean, inv, norm = ref_local_stats(centred, phi, cfg.local_margin, cfg.bg_band, cfg.local_block, cfg.local_radius,
                                      cfg.local_reg, cfg.local_min_weight)
    known = norm > -1.0e30
    assert 0.1 < known.mean() < 0.95
    np.testing.assert_array_equal(state.local.norm.numpy() > -1.0e30, known)
    np.testing.assert_allclose(state.local.norm.numpy()[known], norm[known], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(state.local.mean.numpy()[known], mean[known], rtol=1e-4, atol=1e-3)
    # the inverse Cholesky factor of a covariance of ~(70 grey levels)^2 with a 20
    # grey-level^2 floor: entries of 1e-3 to 0.2
    np.testing.assert_allclose(state.local.inv.numpy()[known], inv[known], rtol=1e-3, atol=1e-6)


def test_local_statistics_tell_apart_colours_the_room_shares(rng):
    # the room is blue on the left and red on the right, the person red on the left and
    # blue on the right: each colour is as common in the room as on the person, so the
    # histograms cannot tell them apart, while next to each part of the contour the two
    # sides differ
    C, H, W = 1, 90, 120
    yy, xx = np.mgrid[:H, :W]
    truth = np.zeros((C, H, W), bool)
    truth[0] = (np.abs(xx - 60) < 25) & (np.abs(yy - 45) < 30)
    blue, red = np.array([40.0, 60.0, 200.0]), np.array([200.0, 50.0, 40.0])
    left = (xx < 60)[..., None]
    img = np.where(truth[..., None], np.where(left, red, blue), np.where(left, blue, red))
    img = np.clip(img + rng.normal(0, 10, (C, H, W, 3)), 0, 255).astype(np.uint8)
    init = ndimage.binary_dilation(truth, structure=np.ones((1, 13, 13), bool))
    ious = {}
    for weight in (0.0, 1.0):
        cfg = SegmentConfig(iterations=150, local_weight=weight, local_block=6, local_radius=2)
        ious[weight] = _iou(Segmenter(cfg, device="cpu").segment(img, init).masks[0], truth[0])
    assert ious[1.0] > 0.95
    assert ious[0.0] < ious[1.0] - 0.05


def test_energy_matches_numpy(device, rng):
    C, H, W, nb = 2, 22, 28, 27
    phi = _sdf(_blobs(rng, C, H, W))
    prior = _sdf(_blobs(rng, C, H, W))
    bin_index = rng.integers(0, nb, (C, H, W)).astype(np.int32)
    log_p = np.log(rng.dirichlet(np.ones(nb), size=(C, 2))).astype(np.float32)
    nu, eps, clip, lam = 0.9, 1.2, 2.5, 0.3
    bg = _background_terms(rng, C, H, W)
    ref_local, local = _local_case(rng, C, H, W, 0.8)
    for use_bg, use_local in ((0, 0), (1, 0), (1, 1)):
        energy = wp.zeros((3, C), dtype=wp.float32, device=device)
        wp.launch(
            K.energy_terms,
            dim=(C, H, W),
            inputs=[wp.array(phi, device=device), wp.array(bin_index, device=device), wp.array(log_p, device=device),
                    wp.array(prior, device=device), wp.array(bg, dtype=wp.vec2, device=device), use_bg,
                    _local_struct(device, *local) if use_local else _no_local(device, C, H, W), nu, eps, clip,
                    lam, 1],
            outputs=[energy],
            device=device,
        )
        e = energy.numpy()
        ref = ref_energy(phi, bin_index, log_p.astype(np.float64), prior.astype(np.float64), nu, eps, clip, lam,
                         bg if use_bg else None, ref_local if use_local else None)
        np.testing.assert_allclose(e[1], ref, rtol=_ENERGY_RTOL)
        np.testing.assert_array_equal(e[[0, 2]], 0.0)


def test_signed_distance_matches_jump_flooding_reference(device, rng):
    C, H, W = 2, 23, 31
    phi = (_sdf(_blobs(rng, C, H, W)) + rng.normal(0, 0.2, (C, H, W))).astype(np.float32)
    state = Segmenter(SegmentConfig(distance="jfa"), device=device).bind(C, H, W)
    wp.copy(state.phi, wp.array(phi, device=device))
    state.reinitialise()
    np.testing.assert_allclose(state.phi.numpy(), ref_signed_distance(phi), atol=_SDF_ATOL)


def test_host_signed_distance_is_close_to_exact():
    """The CPU variant (the exactly nearest contour pixel, then its sub-pixel crossing): the
    sign is the level set's, and the distance is within a tenth of a pixel of the exact
    distance to the nearest sub-pixel crossing (brute force) on average, 0.6 px at worst."""
    rng = np.random.default_rng(5)
    C, H, W = 2, 40, 52
    phi = (_sdf(_blobs(rng, C, H, W)) + rng.normal(0, 0.2, (C, H, W))).astype(np.float32)
    state = Segmenter(SegmentConfig(distance="edt"), device="cpu").bind(C, H, W)
    wp.copy(state.phi, wp.array(phi, device="cpu"))
    state.reinitialise()
    out = state.phi.numpy()
    seeds = ref_seeds(phi)
    rows, cols = np.mgrid[:H, :W]
    for c in range(C):
        s = seeds[c][seeds[c, ..., 0] > -1e8]
        d = np.sqrt(((np.stack([rows, cols], -1)[:, :, None, :] - s[None, None]) ** 2).sum(-1)).min(-1)
        assert np.all((out[c] > 0) == (phi[c] > 0))
        err = np.abs(np.abs(out[c]) - d)
        assert err.mean() < 0.1 and err.max() < 0.6, (err.mean(), err.max())


def test_edt_distance_needs_the_cpu():
    if not any(d.is_cuda for d in wp.get_devices()):
        pytest.skip("needs a CUDA device to show the error")
    with pytest.raises(SegmentError, match="CPU"):
        Segmenter(SegmentConfig(distance="edt"), device="cuda:0").bind(1, 8, 8)


def test_mask_init_is_a_signed_distance(device):
    """A disc mask becomes its signed distance: within half a pixel of the analytic one
    (the mask itself only resolves the circle to a pixel)."""
    C, H, W, radius = 1, 64, 80, 17.3
    yy, xx = np.mgrid[:H, :W]
    r = np.hypot(yy - 31.6, xx - 40.2)
    mask = (r < radius).astype(np.uint8)[None] * 255
    state = Segmenter(device=device).bind(C, H, W)
    state.init_from_mask(wp.array(mask, dtype=wp.uint8, device=device))
    phi = state.phi.numpy()[0]
    assert np.all((phi > 0) == (mask[0] > 0))
    np.testing.assert_array_equal(state.mask.numpy(), np.where(mask > 0, 255, 0))
    assert np.max(np.abs(phi - (radius - r))) < 0.5
    assert np.allclose(state.prior_phi.numpy(), state.phi.numpy())


def test_label_changes_counts(device, rng):
    C, H, W = 2, 15, 19
    state = Segmenter(device=device).bind(C, H, W)
    a = _blobs(rng, C, H, W)
    b = _blobs(rng, C, H, W)
    state.init_from_mask(wp.array(a.astype(np.uint8), dtype=wp.uint8, device=device))
    wp.copy(state.phi, wp.array(np.where(b, 1.0, -1.0).astype(np.float32), device=device))
    state.check_launch()
    counts = state.counts.numpy()
    changed = (a != b).reshape(C, -1).sum(1)
    edge = np.zeros_like(b)
    edge[:, :, :-1] |= b[:, :, :-1] != b[:, :, 1:]
    edge[:, :-1, :] |= b[:, :-1, :] != b[:, 1:, :]
    np.testing.assert_array_equal(counts[:, 0], changed)
    np.testing.assert_array_equal(counts[:, 1], edge.reshape(C, -1).sum(1))


def test_contour_seeds_equal_the_seed_kernel(rng):
    """The CPU signed distance's seeds (NumPy, at the contour's pixels, found in the box of
    the crossings) are the jfa_seed kernel's, bit for bit: noise, a disc at the border, small
    discs inside the image (the box away from its edges), NaN pixels, an exact zero, the
    image border, and no contour at all."""
    from mocap.kernels import levelset as K
    from mocap.segment import contour_seeds

    C, H, W = 3, 41, 67
    yy, xx = np.mgrid[:H, :W]
    small = np.stack([5.2 - np.hypot(yy - 20.3 - 3 * c, xx - 30.6 + 5 * c) for c in range(C)]).astype(np.float32)
    for phi in ((rng.normal(size=(C, H, W)) * 3).astype(np.float32),
                (15.5 - np.hypot(yy - 20.3, xx - 2.7))[None].repeat(C, 0).astype(np.float32)
                + rng.normal(0.0, 0.3, (C, H, W)).astype(np.float32),
                small + rng.normal(0.0, 0.3, (C, H, W)).astype(np.float32)):
        phi[0, 5, 7] = np.nan
        phi[1, 0, :] = np.nan
        phi[2, 10, 10] = 0.0
        out = wp.zeros((C, H, W), dtype=wp.vec2, device="cpu")
        wp.launch(K.jfa_seed, dim=(C, H, W), inputs=[wp.array(phi, device="cpu"), 1], outputs=[out], device="cpu")
        cams, rows, cols, seeds = contour_seeds(phi)
        mine = np.full((C, H, W, 2), K.NO_SEED, np.float32)
        mine[cams, rows, cols] = seeds
        np.testing.assert_array_equal(mine, out.numpy())
        assert len(cams) > 0 and np.all(np.diff(cams) >= 0)
    for flat in (np.ones((C, H, W), np.float32), -np.ones((C, H, W), np.float32)):
        cams, rows, cols, seeds = contour_seeds(flat)
        assert len(cams) == len(rows) == len(cols) == len(seeds) == 0 and seeds.shape == (0, 2)


def test_cpu_mask_signs_equal_the_kernel(rng):
    """The CPU device signs a mask (any nonzero byte inside) with NumPy: the kernel's values."""
    from mocap.kernels import levelset as K

    C, H, W = 2, 13, 37
    state = Segmenter(device="cpu").bind(C, H, W)
    mask = (rng.random((C, H, W)) < 0.4).astype(np.uint8) * rng.integers(1, 256, (C, H, W)).astype(np.uint8)
    mask.reshape(-1)[:3] = [0, 1, 255]
    mask = wp.array(mask, dtype=wp.uint8, device="cpu")
    phi_k = wp.zeros((C, H, W), dtype=wp.float32, device="cpu")
    wp.launch(K.mask_to_sign, dim=(C, H, W), inputs=[mask, 1], outputs=[phi_k], device="cpu")
    state._mask_to_sign(mask, state.prior_phi)
    np.testing.assert_array_equal(state.prior_phi.numpy(), phi_k.numpy())
    assert set(np.unique(phi_k.numpy())) == {-1.0, 1.0}


def test_cpu_mask_and_label_changes_equal_their_kernels(rng):
    """The CPU device writes the mask and counts the changes with NumPy; the kernels (the
    CUDA path) give the same mask, labels and counts on the CPU device, NaN pixels (outside)
    included."""
    from mocap.kernels import levelset as K

    C, H, W = 3, 23, 41
    state = Segmenter(device="cpu").bind(C, H, W)
    a = _blobs(rng, C, H, W)
    state.init_from_mask(wp.array(a.astype(np.uint8) * 255, dtype=wp.uint8, device="cpu"))
    phi = rng.normal(size=(C, H, W)).astype(np.float32)
    phi[0, 3, 5] = np.nan
    phi[1, 0, :] = np.nan
    labels0 = state._labels.numpy().copy()
    wp.copy(state.phi, wp.array(phi, device="cpu"))
    state._write_mask()
    state.check_launch()
    mask_k = wp.zeros((C, H, W), dtype=wp.uint8, device="cpu")
    labels_k = wp.array(labels0, dtype=wp.uint8, device="cpu")
    counts_k = wp.zeros((C, 2), dtype=wp.int32, device="cpu")
    wp.launch(K.phi_to_mask, dim=(C, H, W), inputs=[state.phi, 1], outputs=[mask_k], device="cpu")
    wp.launch(K.label_changes, dim=(C, H, W), inputs=[state.phi, 1], outputs=[labels_k, counts_k], device="cpu")
    np.testing.assert_array_equal(state.mask.numpy(), mask_k.numpy())
    np.testing.assert_array_equal(state._labels.numpy(), labels_k.numpy())
    np.testing.assert_array_equal(state.counts.numpy(), counts_k.numpy())
    assert state.counts.numpy()[:, 0].sum() > 0 and state.mask.numpy()[1, 0].max() == 0


# -- the segmenter ------------------------------------------------------------------------------
@pytest.mark.parametrize("grey", [False, True])
def test_segment_recovers_shifted_and_dilated_masks(rng, grey):
    C, H, W = 2, 72, 96
    img, truth = _scene(rng, C, H, W, grey=grey)
    shifted = np.roll(truth, (3, -4), axis=(1, 2))
    dilated = ndimage.binary_dilation(truth, structure=np.ones((1, 9, 9), bool))
    seg = Segmenter(SegmentConfig(bins=16 if not grey else 64), device="cpu")
    for init in (shifted, dilated):
        res = seg.segment(img, init, extended_output=True)
        for c in range(C):
            assert _iou(res.masks[c], truth[c]) > 0.93, (c, _iou(res.masks[c], truth[c]), _iou(init[c], truth[c]))
        assert res.energy.shape == (res.iterations, C)
        assert np.all(np.isfinite(res.energy)) and np.all(np.isfinite(res.phi))
        assert set(np.unique(res.masks)) <= {0, 255}


def test_device_state_run_equals_segment(rng):
    C, H, W = 2, 40, 52
    img, truth = _scene(rng, C, H, W)
    init = np.roll(truth, (2, 2), axis=(1, 2))
    cfg = SegmentConfig(iterations=23, tol=0.0)
    seg = Segmenter(cfg)
    res = seg.segment(img, init)
    state = seg.bind(C, H, W)
    state.set_images(wp.array(img, dtype=wp.uint8))
    state.init_from_mask(wp.array(init.astype(np.uint8), dtype=wp.uint8))
    state.run(10)
    state.run(13)
    assert res.iterations == 23 and not res.converged
    np.testing.assert_array_equal(state.mask.numpy(), res.masks)
    np.testing.assert_allclose(state.phi.numpy(), res.phi, atol=1e-6)


def test_cuda_graph_replay_equals_eager_launches(rng):
    """On CUDA the iterations between two checks run as a captured graph, one per starting
    state, replayed by later calls and frames: the masks of eager launches, as far as two
    eager runs (float atomics in any order) agree."""
    if not any(d.is_cuda for d in wp.get_devices()):
        pytest.skip("CUDA graphs need a CUDA device")
    C, H, W = 2, 120, 150
    img, truth = _scene(rng, C, H, W)
    init = np.roll(truth, (3, 3), axis=(1, 2))
    out = {}
    for graph in (False, True):
        seg = Segmenter(SegmentConfig(iterations=45, tol=0.0, cuda_graph=graph), device="cuda:0")
        out[graph] = [seg.segment(img, init) for _ in range(2)]  # the second call replays
        states = list(seg._states.values())
        assert all(bool(st._graphs) == graph for st in states)
    for a, b in zip(out[False], out[True]):
        assert a.iterations == b.iterations == 45
        assert np.mean(a.masks != b.masks) < 1e-3
        assert _iou(b.masks[0], truth[0]) > 0.9


def test_constant_image_gives_finite_smoothed_mask(rng):
    C, H, W = 1, 40, 50
    img = np.full((C, H, W, 3), rng.integers(0, 256), np.uint8)
    yy, xx = np.mgrid[:H, :W]
    r = 12.0
    init = (np.hypot(yy - rng.uniform(18, 22), xx - rng.uniform(22, 28)) < r)[None]
    cfg = SegmentConfig(iterations=30, tol=0.0)
    res = Segmenter(cfg).segment(img, init, extended_output=True)
    assert np.all(np.isfinite(res.phi)) and np.all(np.isfinite(res.energy))
    # only curvature (and the shape pull against it) act: the circle shrinks, at most by the
    # curvature flow's dt * nu * H'(0) / r per step (1.2 px over 30 steps of the defaults),
    # and grows nowhere
    shrink = cfg.iterations * cfg.dt * cfg.nu / (np.pi * cfg.eps * r)
    assert _iou(res.masks[0], init[0]) > ((r - shrink - 0.5) / r) ** 2
    assert not np.any((res.masks[0] > 0) & ~init[0])


@pytest.mark.parametrize("fill", [0, 1])
def test_empty_or_full_init_mask(rng, fill):
    C, H, W = 2, 20, 24
    img, truth = _scene(rng, C, H, W)
    init = truth.copy()
    init[1] = fill
    with pytest.raises(SegmentError, match="camera 1 is (empty|full)"):
        Segmenter().segment(img, init)
    # the device path keeps such a camera as it was, with a finite Phi
    state = Segmenter(SegmentConfig(tol=0.0)).bind(C, H, W)
    state.set_images(wp.array(img, dtype=wp.uint8))
    state.init_from_mask(wp.array(init.astype(np.uint8), dtype=wp.uint8))
    state.run(12)
    assert np.all(np.isfinite(state.phi.numpy()))
    np.testing.assert_array_equal(state.mask.numpy()[1], 255 * fill)


def test_bad_inputs_raise(rng):
    img, truth = _scene(rng, 2, 16, 16)
    seg = Segmenter()
    with pytest.raises(SegmentError, match="dtype"):
        seg.segment(img.astype(np.float32), truth)
    with pytest.raises(SegmentError, match="shape"):
        seg.segment(img, truth[:, :8])
    with pytest.raises(SegmentError, match="expected"):
        seg.segment(img[..., :2], truth)
    with pytest.raises(SegmentError, match="unstable"):
        SegmentConfig(dt=10.0, nu=2.0, eps=1.0)
    with pytest.raises(SegmentError, match="iterations"):
        SegmentConfig(iterations=0)
    with pytest.raises(SegmentError, match="bins"):
        Segmenter(SegmentConfig(bins=128)).bind(1, 8, 8, channels=3)


def test_segment_takes_images_already_on_the_device(rng):
    """A Warp array of the segmenter's device gives what the same NumPy images give (the
    tracker uploads a frame once for all its rounds); a wrong dtype is named."""
    C, H, W = 2, 40, 48
    img, truth = _scene(rng, C, H, W)
    init = np.stack([np.roll(t, 2, axis=1) for t in truth])
    seg = Segmenter(SegmentConfig(iterations=30))
    a = seg.segment(img, init)
    b = seg.segment(wp.array(img, dtype=wp.uint8, device="cpu"), init, phi=False)
    np.testing.assert_array_equal(a.masks, b.masks)
    assert b.phi is None and a.iterations == b.iterations
    with pytest.raises(SegmentError, match="dtype"):
        seg.segment(wp.array(img.astype(np.float32), dtype=wp.float32, device="cpu"), init)


def test_camera_groups_in_threads_give_the_single_state_result(rng):
    """On the CPU device the cameras are evolved in groups on host threads; every camera's
    level set is independent of the others' and the stopping rule sees all of them, so the
    masks, Phi and the energies equal those of one state of all cameras."""
    C, H, W = 3, 36, 44
    img, truth = _scene(rng, C, H, W)
    init = np.stack([np.roll(t, 3, axis=0) for t in truth])
    one = Segmenter(SegmentConfig(iterations=40), threads=1)
    two = Segmenter(SegmentConfig(iterations=40), threads=2)
    assert two._groups(C) == [(0, 2), (2, 3)]
    a = one.segment(img, init, extended_output=True)
    b = two.segment(img, init, extended_output=True)
    np.testing.assert_array_equal(a.masks, b.masks)
    np.testing.assert_array_equal(a.phi, b.phi)
    np.testing.assert_array_equal(a.energy, b.energy)
    assert a.iterations == b.iterations
    with pytest.raises(SegmentError, match="threads"):
        Segmenter(threads=0)


def _left_half_scene(rng, C=2, H=90, W=120, shift=0):
    """A subject in the left half of each image: an ellipse, and one cut by the left border
    (``shift`` columns to the right of that); the images, the truth and an initial mask
    shifted down 2 and left 3 pixels."""
    rows, cols = np.mgrid[:H, :W]
    truth = np.stack([((rows - 45) / 30.0) ** 2 + ((cols - 35 - shift) / 18.0) ** 2 < 1.0,
                      ((rows - 40) / 25.0) ** 2 + ((cols - 5 - shift) / 20.0) ** 2 < 1.0])
    fg = np.array([210.0, 150.0, 40.0]) + rng.normal(0, 15, (C, H, W, 3))
    bg = rng.uniform(0, 120, (C, H, W, 3))
    img = np.clip(np.where(truth[..., None], fg, bg), 0, 255).astype(np.uint8)
    init = np.zeros_like(truth)
    init[:, 2:, :-3] = truth[:, :-2, 3:]
    return img, truth, init


@pytest.mark.parametrize("band, shift", [(True, 0), (True, 37), (False, 0)])
def test_cpu_force_map_over_its_box_equals_the_whole_image(rng, band, shift):
    """On the CPU the data force is mapped over the box of the pixels it is needed near
    (``SegmentState._near_box``): the force array, every pixel of it, is a launch's over the
    whole image, also where nothing is near (an empty box), for a box at the image's border
    or away from it, and without a narrow band."""
    img, truth, init = _left_half_scene(rng, shift=shift)
    C, H, W = truth.shape
    state = Segmenter(SegmentConfig(narrow_band=band), threads=1).bind(C, H, W)
    state.set_images(wp.array(img, dtype=wp.uint8))
    for mask in (init, np.zeros_like(init)):
        state.init_from_mask(wp.array(mask.astype(np.uint8) * 255, dtype=wp.uint8))
        state.update_histograms()
        box = state._near_box(-state.band if band else -3.0e38, 2)
        assert (box == (0, H, 0, W)) == (not band)
        assert (box[1] == box[0]) == (not mask.any() and band)
        out = {}
        for whole in (False, True):
            state._force.fill_(float("nan"))
            if whole:
                cfg = state.config
                wp.launch(K.force_map, dim=state._run_dim,
                          inputs=[state.bin_index, state.log_p, state.prior_phi, state.bg, state.use_background,
                                  state.local, cfg.clip, cfg.shape_lambda, state.phi,
                                  -state.band if band else -3.0e38, 2, state._run, 0, 0],
                          outputs=[state._force])
            else:
                state._force_stale = True
                state._data_force()
            out[whole] = state._force.numpy().copy()
        np.testing.assert_array_equal(out[False], out[True])
        assert np.isnan(out[True]).any() == band


def test_cpu_steps_over_the_band_box_equal_steps_over_every_pixel(rng, monkeypatch):
    """On the CPU the steps between two re-initialisations run over the box of the narrow
    band's pixels only (``SegmentState._band_box``): Phi, the masks and the energies are
    those of steps over every pixel, bit for bit, also for a subject at the image's border."""
    from mocap.segment import SegmentState

    img, truth, init = _left_half_scene(rng)
    C, H, W = truth.shape
    cfg = SegmentConfig(iterations=35, tol=0.0)
    boxes = []
    real = SegmentState._band_box

    def recorded(self):
        box = real(self)
        boxes.append(box)
        return box

    monkeypatch.setattr(SegmentState, "_band_box", recorded)
    a = Segmenter(cfg, threads=1).segment(img, init, extended_output=True)
    assert boxes and all(b is not None for b in boxes)
    assert all((b[1] - b[0]) * (b[3] - b[2]) < H * W for b in boxes)  # fewer pixels than the image
    assert any(b[2] == 0 for b in boxes)  # ... up to the border
    monkeypatch.setattr(SegmentState, "_band_box", lambda self: None)
    b = Segmenter(cfg, threads=1).segment(img, init, extended_output=True)
    assert a.iterations == b.iterations == 35
    np.testing.assert_array_equal(a.phi, b.phi)
    np.testing.assert_array_equal(a.masks, b.masks)
    np.testing.assert_array_equal(a.energy, b.energy)
