"""Fourier low-pass of closed contours (paper 3.15, Fig. 12).

A closed planar contour ``C(phi)`` is written as the Fourier series (3.15) of the complex
signal ``x + i y`` sampled at equal arc length; keeping the harmonics ``|k| <= N`` gives its
band-limited approximation. The tracker matches the band-limited image contour first and
raises ``N`` over the ICP iterations (coarse to fine, Fig. 12): early iterations see the
overall shape and are not trapped by small details (fingers, folds, segmentation noise).

This module is host code (NumPy and OpenCV's contour tracing): contours are extracted once
per frame and level, then uploaded, so the ICP iterations themselves need no host
synchronisation.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["fourier_lowpass", "resample_closed", "trace_contours", "contour_levels", "harmonic_schedule"]


def resample_closed(points, n: int) -> np.ndarray:
    """``n`` points at equal arc length along the closed polyline ``points`` (M, 2)."""
    p = np.asarray(points, np.float64)
    if len(p) == 0:
        return np.zeros((0, 2))
    if len(p) == 1:
        return np.repeat(p, n, axis=0)
    seg = np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    if total <= 0:
        return np.repeat(p[:1], n, axis=0)
    q = np.linspace(0.0, total, n, endpoint=False)
    closed = np.vstack([p, p[:1]])
    x = np.interp(q, s, closed[:, 0])
    y = np.interp(q, s, closed[:, 1])
    return np.stack([x, y], axis=1)


def _frequencies(m: int) -> np.ndarray:
    """|k| of each bin of an m-point FFT, as integers. Not ``np.fft.fftfreq(m, 1 / m)``: that
    is ``j * (1 / (m * (1 / m)))``, which for m = 49, 98, 103, 107, ... (286 sizes up to 3000)
    exceeds j by an ulp, so ``|k| > h`` dropped the kept harmonic k = h itself (a hole of 103
    pixels at cut-off 1 became one repeated point)."""
    j = np.arange(m)
    return np.minimum(j, m - j)


def fourier_lowpass(points, n_harmonics: int | None, n_out: int | None = None) -> np.ndarray:
    """Band-limit a closed contour (3.15): resample at equal arc length, keep the Fourier
    coefficients ``p_k`` with ``|k| <= n_harmonics`` and synthesise ``n_out`` points.
    ``n_harmonics=None`` keeps every harmonic (only resampling)."""
    p = np.asarray(points, np.float64)
    n_out = len(p) if n_out is None else int(n_out)
    m = max(len(p), 2 * (n_harmonics or 0) + 1, n_out)
    z = resample_closed(p, m)
    if n_harmonics is None:
        return resample_closed(z, n_out)
    c = np.fft.fft(z[:, 0] + 1j * z[:, 1])
    c[_frequencies(m) > n_harmonics] = 0.0
    zs = np.fft.ifft(c)
    out = np.stack([zs.real, zs.imag], axis=1)
    return resample_closed(out, n_out)


def _resample_closed_rows(z, n: int) -> np.ndarray:
    """:func:`resample_closed` of each row of ``z`` ((G, m) complex: G closed polylines of m
    points each) -> (G, n, 2). One interpolation for all rows: row g's arc lengths and
    query points are shifted by g times a span longer than any row, which keeps the
    concatenated abscissae increasing and each query inside its own row (a Python loop of
    two ``np.interp`` calls per row cost more than the transforms themselves). A row of one
    repeated point (length 0) interpolates to that point, as :func:`resample_closed` repeats it."""
    G, m = z.shape
    closed = np.concatenate([z, z[:, :1]], axis=1)
    s = np.zeros((G, m + 1))
    np.cumsum(np.abs(np.diff(closed, axis=1)), axis=1, out=s[:, 1:])
    total = s[:, -1]
    span = 2.0 * float(total.max()) + 1.0
    shift = span * np.arange(G)[:, None]
    q = total[:, None] * (np.arange(n) / n)[None, :] + shift
    xp = (s + shift).ravel()
    flat = closed.ravel()
    out = np.empty((G, n, 2))
    out[..., 0] = np.interp(q.ravel(), xp, flat.real).reshape(G, n)
    out[..., 1] = np.interp(q.ravel(), xp, flat.imag).reshape(G, n)
    return out


def _levels_of_contour(points, n_out: int, harmonics) -> list:
    """``fourier_lowpass(points, h, n_out)`` for every ``h`` of ``harmonics`` (None: only
    resampled), sharing the resampling and the forward transform between the levels and
    running the inverse transforms and resamplings of the levels together."""
    p = np.asarray(points, np.float64)
    out = [None] * len(harmonics)
    groups = {}  # samples m -> level indices (levels whose m agree share one spectrum)
    for i, h in enumerate(harmonics):
        if h is None:
            out[i] = resample_closed(p, n_out)
        else:
            groups.setdefault(max(len(p), 2 * h + 1, n_out), []).append(i)
    for m, idx in groups.items():
        z = resample_closed(p, m)
        c = np.fft.fft(z[:, 0] + 1j * z[:, 1])
        k = _frequencies(m)
        hs = np.array([harmonics[i] for i in idx], float)
        zs = np.fft.ifft(np.where(k[None, :] > hs[:, None], 0.0, c[None, :]), axis=1)
        for i, q in zip(idx, _resample_closed_rows(zs, n_out)):
            out[i] = q
    return out


def trace_contours(mask, min_length: float = 12.0) -> list[np.ndarray]:
    """Closed boundaries (outer and holes) of a binary mask as ordered pixel centres
    (OpenCV convention, u = column, v = row); boundaries shorter than ``min_length``
    pixels (speckle) are dropped."""
    m = (np.asarray(mask) > 0).astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    out = []
    for cnt in contours:
        pts = cnt[:, 0, :].astype(np.float64)
        if len(pts) >= 3 and cv2.arcLength(cnt, True) >= min_length:
            out.append(pts)
    return out


def harmonic_schedule(n_iterations: int, *, start: int = 4, growth: float = 1.5, full: int | None = None):
    """Cut-offs over the ICP iterations, rising geometrically from ``start`` (Fig. 12);
    ``None`` (no low-pass) once the cut-off reaches ``full``."""
    out = []
    h = float(start)
    for _ in range(n_iterations):
        hi = int(round(h))
        out.append(None if (full is not None and hi >= full) else hi)
        h *= growth
    return out


def contour_levels(mask, capacity: int, harmonics) -> tuple[np.ndarray, np.ndarray]:
    """Sampled image contours of one mask at several cut-offs.

    Args:
        mask: (H, W) binary silhouette.
        capacity: points per level; spread over the boundaries in proportion to length.
        harmonics: cut-off per level (``None`` = unfiltered); a boundary's cut-off is
            scaled by its length relative to the longest one, so small holes stay small.
    Returns:
        points (L, capacity, 2) float32 pixel coordinates and counts (L,) int32.
    """
    contours = trace_contours(mask)
    L = len(harmonics)
    pts = np.zeros((L, capacity, 2), np.float32)
    counts = np.zeros(L, np.int32)
    if not contours:
        return pts, counts
    lengths = np.array([cv2.arcLength(c.astype(np.float32).reshape(-1, 1, 2), True) for c in contours])
    share = np.maximum(3, np.floor(capacity * lengths / lengths.sum())).astype(int)
    while share.sum() > capacity:
        share[np.argmax(share)] -= 1
    # hand the rounding remainder to the longest boundaries so every slot is used
    order = np.argsort(-lengths)
    i = 0
    while share.sum() < capacity:
        share[order[i % len(order)]] += 1
        i += 1
    longest = lengths.max()
    per_contour = [_levels_of_contour(cnt, int(n_pts), [None if h is None else max(1, int(round(h * length / longest)))
                                                        for h in harmonics])
                   for cnt, n_pts, length in zip(contours, share, lengths)]
    for li in range(L):
        allp = np.concatenate([levels[li] for levels in per_contour], axis=0)[:capacity]
        pts[li, : len(allp)] = allp
        counts[li] = len(allp)
    return pts, counts
