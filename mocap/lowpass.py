"""Fourier low-pass of closed contours (paper 3.15, Fig. 12).

A closed planar contour ``C(phi)`` is written as the Fourier series (3.15) of the complex
signal ``x + i y`` sampled at equal arc length; keeping the harmonics ``|k| <= N`` gives its
band-limited approximation. The tracker matches the band-limited image contour first and
raises ``N`` over the ICP iterations (coarse to fine, Fig. 12): early iterations see the
overall shape and are not trapped by small details (fingers, folds, segmentation noise).

The boundaries are traced on the host (OpenCV) once per frame; the levels are made either on
the host (NumPy's FFT) or, on a GPU, by the ``contour.lowpass_*`` kernels straight into the
ICP's buffers (:class:`ContourLevels`), so the ICP iterations themselves need no host
synchronisation.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["fourier_lowpass", "resample_closed", "trace_contours", "contour_levels", "harmonic_schedule",
           "ContourLevels"]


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


def _shares(lengths, capacity: int) -> np.ndarray:
    """Points per boundary of one mask: ``capacity`` spread in proportion to length, at least
    3 each, the rounding remainder handed to the longest boundaries so every slot is used.
    ``lengths`` holds at most ``capacity // 6`` boundaries (:func:`_plan` keeps the longest)."""
    share = np.maximum(3, np.floor(capacity * lengths / lengths.sum())).astype(int)
    while share.sum() > capacity:
        share[np.argmax(share)] -= 1
    order = np.argsort(-lengths)
    i = 0
    while share.sum() < capacity:
        share[order[i % len(order)]] += 1
        i += 1
    return share


def _plan(mask, capacity: int, harmonics):
    """The traced boundaries of one mask, their points and each level's cut-off: (contours,
    shares, cut-offs per boundary and level (None: unfiltered)). A boundary's cut-off is the
    level's scaled by its length relative to the longest one, so small holes stay small. A mask
    of more than ``capacity // 6`` boundaries (speckle a segmentation left) keeps the longest,
    so that their minimum shares of 3 points take at most half of the capacity: with every
    speck kept, the shares starved the body's outline (3 of 30 points in the test), and past
    ``capacity`` boundaries some boundaries got none."""
    contours = trace_contours(mask)
    if not contours:
        return [], np.zeros(0, int), []
    lengths = np.array([cv2.arcLength(c.astype(np.float32).reshape(-1, 1, 2), True) for c in contours])
    keep = max(1, capacity // 6)
    if len(contours) > keep:
        idx = np.sort(np.argsort(-lengths, kind="stable")[:keep])
        contours, lengths = [contours[i] for i in idx], lengths[idx]
    share = _shares(lengths, capacity)
    longest = lengths.max()
    cuts = [[None if h is None else max(1, int(round(h * length / longest))) for h in harmonics] for length in lengths]
    return contours, share, cuts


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
    return _levels_of_plan(_plan(mask, capacity, harmonics), capacity, len(harmonics))


def _levels_of_plan(plan, capacity: int, L: int):
    """The host levels (L, capacity, 2) points and (L,) counts of one mask's :func:`_plan`."""
    contours, share, cuts = plan
    pts = np.zeros((L, capacity, 2), np.float32)
    counts = np.zeros(L, np.int32)
    if not contours:
        return pts, counts
    per_contour = [_levels_of_contour(cnt, int(n_pts), hs) for cnt, n_pts, hs in zip(contours, share, cuts)]
    for li in range(L):
        allp = np.concatenate([levels[li] for levels in per_contour], axis=0)[:capacity]
        pts[li, : len(allp)] = allp
        counts[li] = len(allp)
    return pts, counts


def _stacked_tables(tables, n_masks) -> tuple:
    """``ContourLevels._table`` of a stack from its parts' (``tables``: each that tuple, or ()
    for a part without a boundary; ``n_masks``: each part's masks), without redoing them:
    the points, arc lengths and rows side by side, each part's rows shifted by the points,
    samples, coefficients and masks before it (a segment's sample and coefficient offsets
    only where it is filtered: 0 stays 0 elsewhere). The batch's main thread stacked its
    slots' levels by remaking the whole table, 15-19 ms a 16-slot step on an H100 machine's
    host while the reading threads ran (bench/NOTES.md section 52)."""
    closed, arcs, rows = [], [], []
    p_off = z_off = c_off = m_off = 0
    n_z = n_c = wide = n_k = 0
    for t, n in zip(tables, n_masks):
        if t:
            pts, arc, table, tz, tc, w, k = t
            table = table.copy()
            filtered = table[:, 3] >= 0
            table[:, 0] += p_off
            table[filtered, 4] += z_off
            table[filtered, 5] += c_off
            table[:, 9] += m_off
            closed.append(pts)
            arcs.append(arc)
            rows.append(table)
            p_off += len(pts)
            z_off += tz
            c_off += tc
            n_z, n_c = n_z + tz, n_c + tc
            wide, n_k = max(wide, w), max(n_k, k)
        m_off += n
    if not rows:
        return ()
    return (np.concatenate(closed), np.concatenate(arcs), np.concatenate(rows), int(n_z), int(n_c), int(wide),
            int(n_k))


class ContourLevels:
    """The contour levels (:func:`contour_levels`) of a stack of masks, made either on the
    host (NumPy's FFT, :meth:`arrays`) or by the ``contour.lowpass_*`` kernels on a Warp
    device (:meth:`write`), straight into the buffers the ICP reads.

    The boundaries are traced on the host (OpenCV) when the object is made, which may run on
    a read-ahead thread; on the device each level of each boundary is resampled at equal arc
    length, transformed by a direct DFT of the kept harmonics only (``2h + 1`` of them, at most
    a few hundred: no FFT is needed), synthesised and resampled to its share of points, all in
    float64, so the points equal the host's to rounding (tests compare them).

    Args:
        masks: (..., H, W) binary silhouettes.
        capacity: points per level and mask.
        harmonics: cut-off per level (None: unfiltered).
        host: make the host arrays now (the tracker's CPU path, so that a read-ahead thread
            does the whole job); else they are made on the first :meth:`arrays`.
    """

    def __init__(self, masks, capacity: int, harmonics, host: bool = False):
        masks = np.asarray(masks)
        if masks.ndim < 2:
            raise ValueError(f"masks must be (..., H, W), got shape {masks.shape}")
        self.shape = masks.shape[:-2]
        self.capacity, self.harmonics = int(capacity), list(harmonics)
        flat = masks.reshape(-1, *masks.shape[-2:])
        self._plans = [_plan(m, self.capacity, self.harmonics) for m in flat]
        self._arrays = None
        self._kernel_inputs = None
        if host:
            self.arrays()
        else:
            self._table()

    @classmethod
    def stack(cls, parts) -> "ContourLevels":
        """The levels of several stacks of masks (each of shape (1, ...), e.g. one batch
        slot's cameras, made on the slots' reading threads) as one of shape (n, ...)."""
        parts = list(parts)
        first = parts[0]
        if any(p.shape != first.shape or p.shape[:1] != (1,) or p.capacity != first.capacity
               or p.harmonics != first.harmonics for p in parts):
            raise ValueError("stack ContourLevels of one shape (1, ...), capacity and cut-offs")
        out = cls.__new__(cls)
        out.shape = (len(parts),) + first.shape[1:]
        out.capacity, out.harmonics = first.capacity, first.harmonics
        out._plans = [plan for p in parts for plan in p._plans]
        out._arrays = out._kernel_inputs = None
        if all(p._arrays is not None for p in parts):
            out._arrays = tuple(np.concatenate([p._arrays[i] for p in parts], axis=1) for i in range(2))
        elif all(p._kernel_inputs is not None for p in parts):
            out._kernel_inputs = _stacked_tables([p._kernel_inputs for p in parts], [len(p._plans) for p in parts])
        else:
            out._table()
        return out

    @property
    def n_levels(self) -> int:
        return len(self.harmonics)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Host levels: points (L, ..., capacity, 2) float32 and counts (L, ...) int32."""
        if self._arrays is None:
            L, N = self.n_levels, len(self._plans)
            pts = np.zeros((L, N, self.capacity, 2), np.float32)
            cnt = np.zeros((L, N), np.int32)
            for n, plan in enumerate(self._plans):
                pts[:, n], cnt[:, n] = _levels_of_plan(plan, self.capacity, L)
            self._arrays = (pts.reshape(L, *self.shape, self.capacity, 2), cnt.reshape(L, *self.shape))
        return self._arrays

    def counts(self) -> np.ndarray:
        """(L, ...) points per level and mask (the shares' sum, without making the points)."""
        cnt = np.array([int(p[1].sum()) for p in self._plans], np.int32)  # every slot used (_shares)
        return np.broadcast_to(cnt.reshape(self.shape), (self.n_levels, *self.shape)).copy()

    def _table(self):
        """The kernels' inputs, made once (on the thread that made the object, when the host
        levels are not wanted): the closed boundaries' points (P, 2) and cumulative arc
        lengths (P,), float64, and one int32 row per (boundary, level) segment: point offset,
        closed point count, samples m (0: unfiltered), cut-off h (-1: unfiltered), sample
        offset, coefficient offset, points out, offset out, level, mask. Returns (points,
        arcs, table, samples, coefficients, widest m or points out, widest 2h + 1), or None
        when no mask has a boundary."""
        if self._kernel_inputs is not None:
            return self._kernel_inputs or None
        contours, n_out, out_off, mask_of, cuts = [], [], [], [], []
        for n, (cs, share, hs) in enumerate(self._plans):
            if not cs:
                continue
            share = np.asarray(share, np.int64)  # >= 3 each, summing to the capacity (_shares)
            contours += cs
            n_out.append(share)
            out_off.append(np.cumsum(share) - share)
            mask_of.append(np.full(len(cs), n))
            cuts += [[-1 if h is None else h for h in row] for row in hs]
        if not contours:
            self._kernel_inputs = ()
            return None
        n_out, out_off, mask_of = (np.concatenate(x) for x in (n_out, out_off, mask_of))
        G, L = len(contours), self.n_levels
        npix = np.array([len(c) for c in contours])
        closed = np.vstack([np.vstack([c, c[:1]]) for c in contours]).astype(np.float64)
        starts = np.concatenate([[0], np.cumsum(npix + 1)[:-1]])
        step = np.zeros(len(closed))
        step[1:] = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        step[starts] = 0.0  # each boundary's arc length starts at its first point
        # summed within each mask's own points, so that the table of a stack is its parts'
        # tables side by side, bit for bit (:meth:`stack` concatenates them)
        arc = np.empty_like(step)
        first = np.flatnonzero(np.r_[True, mask_of[1:] != mask_of[:-1]])  # each mask's first boundary
        bounds = np.r_[starts[first], len(closed)]
        for p0, p1 in zip(bounds[:-1], bounds[1:]):
            arc[p0:p1] = np.cumsum(step[p0:p1])
        arc -= np.repeat(arc[starts], npix + 1)
        h = np.asarray(cuts, np.int64).reshape(G, L)
        filtered = h >= 0
        m = np.where(filtered, np.maximum(np.maximum(npix[:, None], 2 * h + 1), n_out[:, None]), 0)
        z_size = np.where(filtered, m + 1, 0).ravel()
        c_size = np.where(filtered, 2 * h + 1, 0).ravel()
        z_off = np.where(filtered.ravel(), np.cumsum(z_size) - z_size, 0)
        c_off = np.where(filtered.ravel(), np.cumsum(c_size) - c_size, 0)
        rep = lambda v: np.repeat(v, L)  # noqa: E731  (per boundary -> per segment)
        table = np.stack([rep(starts), rep(npix + 1), m.ravel(), h.ravel(), z_off, c_off, rep(n_out), rep(out_off),
                          np.tile(np.arange(L), G), rep(mask_of)], axis=1).astype(np.int32)
        wide = int(max(m.max(), n_out.max()))
        self._kernel_inputs = (closed, arc, table, int(z_size.sum()), int(c_size.sum()), wide,
                               int(2 * max(int(h.max()), 0) + 1))
        return self._kernel_inputs

    def write(self, pts, count, scratch: dict | None = None):
        """Make the levels on ``pts``' device into ``pts`` (L', ..., NI) ``wp.vec2`` and
        ``count`` (L', ...) int32, L' >= L (levels beyond L are left as they are; so are the
        points beyond a level's count). ``scratch``: a dict that keeps the kernels' work
        buffers between calls (grown as needed). Launches and small uploads only."""
        import warp as wp

        from .kernels import contour as kc

        dev = pts.device
        L, N = self.n_levels, len(self._plans)
        NI = pts.shape[-1]
        if NI != self.capacity or tuple(pts.shape[1:-1]) != self.shape or count.shape[0] < L:
            raise ValueError(f"level buffers of shape {pts.shape} / {count.shape} do not fit {L} levels of "
                             f"masks {self.shape} with capacity {self.capacity}")
        flat_pts = pts.reshape((pts.shape[0], N, NI))
        flat_count = count.reshape((count.shape[0], N))
        cnt = np.ascontiguousarray(self.counts().reshape(L, N))
        wp.copy(flat_count, wp.array(cnt, dtype=wp.int32, device=dev), count=L * N)
        t = self._table()
        if t is None:
            return
        p, s, table, n_z, n_c, wide, n_k = t
        scratch = {} if scratch is None else scratch

        def buf(name, n, dtype):
            a = scratch.get(name)
            if a is None or a.shape[0] < n or a.device != dev:
                a = scratch[name] = wp.empty(max(n, 1), dtype=dtype, device=dev)
            return a

        d_p = wp.array(p, dtype=wp.vec2d, device=dev)
        d_s = wp.array(s, dtype=wp.float64, device=dev)
        d_t = wp.array(table, dtype=wp.int32, device=dev)
        z, zs, tw = buf("z", n_z, wp.vec2d), buf("zs", n_z, wp.vec2d), buf("tw", n_z, wp.vec2d)
        arc, coef = buf("arc", n_z, wp.float64), buf("coef", n_c, wp.vec2d)
        G = table.shape[0]
        wp.launch(kc.lowpass_resample, dim=(G, wide), inputs=[d_p, d_s, d_t], outputs=[z, tw, flat_pts], device=dev)
        if n_z == 0:
            return  # every level unfiltered (a later round's tail of the schedule): done
        wp.launch(kc.lowpass_coefficients, dim=(G, n_k), inputs=[z, tw, d_t], outputs=[coef], device=dev)
        wp.launch(kc.lowpass_synthesis, dim=(G, wide + 1), inputs=[coef, tw, d_t], outputs=[zs], device=dev)
        wp.launch(kc.lowpass_arc, dim=G, inputs=[zs, d_t], outputs=[arc], device=dev)
        wp.launch(kc.lowpass_output, dim=(G, wide), inputs=[zs, arc, d_t], outputs=[flat_pts], device=dev)
