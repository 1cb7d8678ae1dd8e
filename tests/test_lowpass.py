"""Fourier low-pass of closed contours (3.15)."""

import numpy as np

from mocap.lowpass import contour_levels, fourier_lowpass, harmonic_schedule, resample_closed


def _ellipse(n, a=40.0, b=25.0, phase=0.0):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    return np.stack([100 + a * np.cos(t), 80 + b * np.sin(t)], axis=1)


def test_band_limited_contour_is_kept_exactly():
    # a smooth contour is (nearly) band-limited: with many harmonics it comes back unchanged
    # up to the corners of its 256-point polyline (~2e-3 px)
    pts = _ellipse(256)
    out = fourier_lowpass(pts, 60, 256)
    ref = resample_closed(pts, 256)
    np.testing.assert_allclose(out, ref, atol=5e-3)
    # few harmonics visibly change it
    assert np.abs(fourier_lowpass(pts, 1, 256) - ref).max() > 1.0


def test_lowpass_removes_high_frequency_noise(rng):
    pts = _ellipse(400)
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    normal = np.stack([np.cos(t) / 40.0, np.sin(t) / 25.0], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    noisy = pts + normal * (2.0 * np.sin(37 * t))[:, None]
    smooth = fourier_lowpass(noisy, 8, 400)
    # distance of every smoothed point to the clean ellipse (dense sampling)
    dense = _ellipse(20000)
    d = np.min(np.linalg.norm(smooth[:, None] - dense[None], axis=-1), axis=1)
    d_noisy = np.min(np.linalg.norm(noisy[:, None] - dense[None], axis=-1), axis=1)
    assert d.max() < 0.35 * d_noisy.max()


def test_schedule_rises_to_unfiltered():
    s = harmonic_schedule(12, start=4, growth=1.5, full=40)
    hs = [h for h in s if h is not None]
    assert hs == sorted(hs) and hs[0] == 4
    assert s[-1] is None


def test_contour_levels_of_mask_with_hole():
    mask = np.zeros((120, 160), np.uint8)
    mask[20:100, 30:130] = 255
    mask[50:70, 60:90] = 0  # a hole: its boundary must be sampled too
    pts, cnt = contour_levels(mask, 300, [4, None])
    assert cnt.tolist() == [300, 300]
    p = pts[1]
    on_hole = (p[:, 0] > 55) & (p[:, 0] < 95) & (p[:, 1] > 45) & (p[:, 1] < 75)
    # boundary lengths 2*(100+80) outer and 2*(30+20) inner: ~1/4.6 of the points on the hole
    assert 0.15 < on_hole.mean() < 0.3
    # unfiltered points lie on boundary pixels
    assert np.all(mask[np.round(p[:, 1]).astype(int), np.round(p[:, 0]).astype(int)] > 0)


def test_contour_levels_equal_one_lowpass_per_level():
    """The shared-transform path gives what band-limiting each level alone gives."""
    import cv2

    from mocap.lowpass import contour_levels, fourier_lowpass, resample_closed, trace_contours

    mask = np.zeros((120, 160), np.uint8)
    cv2.ellipse(mask, (80, 60), (50, 30), 20, 0, 360, 255, -1)
    cv2.rectangle(mask, (20, 10), (45, 100), 255, -1)
    cv2.circle(mask, (90, 60), 8, 0, -1)  # a hole: two boundaries share the capacity
    levels = [4, 9, 30, None]
    pts, cnt = contour_levels(mask, 300, levels)
    contours = trace_contours(mask)
    lengths = np.array([cv2.arcLength(c.astype(np.float32).reshape(-1, 1, 2), True) for c in contours])
    assert len(contours) == 2 and np.all(cnt == 300)
    share = np.floor(300 * lengths / lengths.sum()).astype(int)
    share[np.argmax(lengths)] += 300 - share.sum()  # the rounding remainder goes to the longest
    n_first = int(share[0])
    for li, h in enumerate(levels):
        ref = (resample_closed(contours[0], n_first) if h is None else
               fourier_lowpass(contours[0], max(1, int(round(h * lengths[0] / lengths.max()))), n_first))
        np.testing.assert_allclose(pts[li, :n_first], ref, atol=1e-4)


def test_lowpass_keeps_the_cut_off_harmonic_itself():
    """|k| <= h keeps k = h: a circle sampled at 103 points (a size where
    ``fftfreq(m, 1 / m)`` is an ulp above the integers) is its own first harmonic."""
    for m in (103, 104, 49):
        t = 2 * np.pi * np.arange(m) / m
        circle = np.stack([60 + 9 * np.cos(t), 40 + 9 * np.sin(t)], axis=1)
        np.testing.assert_allclose(fourier_lowpass(circle, 1, m), circle, atol=1e-9)


def _disc(r, shape=(60, 80), centre=(40, 30)):
    import cv2

    m = np.zeros(shape, np.uint8)
    cv2.circle(m, centre, r, 255, -1)
    return m


def test_device_levels_equal_the_host_levels(device):
    """``ContourLevels.write`` (the contour.lowpass_* kernels) makes the host's points: a
    mask with a hole (two boundaries share the capacity), an empty one, a small one whose
    samples are 2h + 1 rather than its pixels, in a (2, 2) stack; levels beyond L untouched."""
    import cv2
    import warp as wp

    from mocap.lowpass import ContourLevels

    big = np.zeros((120, 160), np.uint8)
    cv2.ellipse(big, (80, 60), (50, 30), 20, 0, 360, 255, -1)
    cv2.rectangle(big, (20, 10), (45, 100), 255, -1)
    cv2.circle(big, (90, 60), 8, 0, -1)
    small = np.zeros_like(big)
    small[:60, :80] = _disc(10)
    masks = np.stack([[big, np.zeros_like(big)], [small, big[::-1].copy()]])
    levels = [4, 9, 30, 107, None]
    cl = ContourLevels(masks, 300, levels)
    ref_pts, ref_cnt = cl.arrays()
    assert ref_pts.shape == (5, 2, 2, 300, 2) and ref_cnt[:, 0, 1].sum() == 0 and np.all(ref_cnt[:, 0, 0] == 300)
    table = cl._table()[2]
    assert np.any(table[:, 2] > table[:, 1] - 1), "a segment with more samples than pixels"
    pts = wp.full((6, 2, 2, 300), wp.vec2(-7.0, -7.0), dtype=wp.vec2, device=device)
    cnt = wp.full((6, 2, 2), 99, dtype=wp.int32, device=device)
    cl.write(pts, cnt)
    P, C = pts.numpy(), cnt.numpy()
    np.testing.assert_array_equal(C[:5], ref_cnt)
    assert np.all(C[5] == 99) and np.all(P[5] == -7.0)
    for idx in np.ndindex(*ref_cnt.shape):
        n = ref_cnt[idx]
        np.testing.assert_allclose(P[idx][:n], ref_pts[idx][:n], atol=1e-4)
    # a later round's tail of the schedule may be unfiltered only (no transform to launch)
    tail = ContourLevels(masks, 300, [None])
    tail.write(pts, cnt)
    ref_pts, ref_cnt = tail.arrays()
    np.testing.assert_array_equal(cnt.numpy()[:1], ref_cnt)
    for idx in np.ndindex(*ref_cnt.shape):
        np.testing.assert_allclose(pts.numpy()[idx][: ref_cnt[idx]], ref_pts[idx][: ref_cnt[idx]], atol=1e-4)


def test_stacked_levels_equal_the_levels_of_the_stack():
    """``ContourLevels.stack`` (the batch's slots, levels made on their reading threads) is
    the levels of the stacked masks: the host arrays and the kernels' segment table, bit for
    bit (the parts' tables side by side, without remaking them), also past a slot with no
    silhouette at all."""
    from mocap.lowpass import ContourLevels

    masks = np.stack([_disc(r) for r in (6, 12, 20, 9, 14, 7, 11, 17)]).reshape(4, 2, 60, 80)
    masks[1, 0] = 0  # a slot's camera with no silhouette
    masks[2] = 0  # a slot with none
    levels = [4, 30, None]
    whole = ContourLevels(masks, 120, levels)
    for host in (True, False):
        slots = [ContourLevels(masks[b:b + 1], 120, levels, host=host) for b in range(4)]
        parts = ContourLevels.stack(slots)
        assert parts.shape == (4, 2)
        if not host:
            assert parts._kernel_inputs is not None  # stacked, not remade
        for a, b in zip(parts.arrays(), whole.arrays()):
            np.testing.assert_array_equal(a, b)
        for a, b in zip(parts._table(), whole._table()):
            np.testing.assert_array_equal(a, b)


def test_a_speckled_mask_keeps_its_longest_boundaries():
    """More boundaries than ``capacity // 6`` (speckle a segmentation left) keep the longest
    ones: the body's outline keeps most of the points (with every speck kept it got 3 of 30)."""
    mask = np.zeros((120, 160), np.uint8)
    mask[40:80, 40:120] = 255  # the body: the longest boundary
    for k in range(24):  # 24 specks of 5 x 5 pixels (arc length 16 each)
        r, c = 4 + 12 * (k // 12) + 90, 4 + 13 * (k % 12)
        mask[r:r + 5, c:c + 5] = 255
    pts, cnt = contour_levels(mask, 30, [4, None])
    assert cnt.tolist() == [30, 30]
    on_body = (pts[1, :, 1] > 35) & (pts[1, :, 1] < 85)
    assert on_body.sum() >= 15  # the body's boundary has the largest share
