"""Level-set segmentation kernels: region histograms, evolution (4.20), re-initialisation.

Paper section 4.1. Phi (C, H, W) float32, in pixels, is positive inside the person
(region Omega_1) and negative outside (Omega_2); the zero level is the image silhouette.
Every kernel is batched over cameras: one thread per (camera, pixel) or per
(camera, region, histogram bin), so all cameras advance in the same launch.

Histogram layout: ``hist[cam, region, bin]`` (C, 2, NB) float32 with region 0 = Omega_1
(foreground), region 1 = Omega_2 (background). For colour images NB = bins**3, the joint
RGB bin ``(r * bins + g) * bins + b`` with ``r = R * bins // 256``; for grey images NB = bins.
The per-pixel bin index is computed once per image (:func:`image_bins_rgb`,
:func:`image_bins_grey`) so that every later kernel is the same for colour and grey.

Local region statistics (``LocalStats``): per camera, block of ``block`` x ``block`` pixels
and region, the weighted count, colour sum and colour products (:func:`local_accumulate`,
(C, GH, GW, 20)); per block the Gaussian of the window of blocks around it
(:func:`local_density`: mean, inverse Cholesky factor, -log det / 2); at a pixel the log
densities interpolated between the four nearest block centres (:func:`local_log_densities`),
pooled with the histograms' ratio in :func:`data_ratio`, the one place every force and the
energy take log p1/p2 from.

Regularised Heaviside (Chan-Vese): ``H(s) = 1/2 + atan(s / eps) / pi`` and
``H'(s) = eps / (pi (eps^2 + s^2))``. Its long tail lets pixels a few eps away from the
contour still move, which makes the evolution less sensitive to the initial placement
than a compactly supported H'.

Re-initialisation to a signed distance uses jump flooding (Rong and Tan 2006): seeds are the
sub-pixel zero crossings of Phi (:func:`jfa_seed`), ``ceil(log2(max(H, W)))`` passes with
halving steps plus one pass of step 1 propagate the nearest seed (:func:`jfa_pass`), and
:func:`jfa_finish` writes the signed distance. Every pass is a fixed launch, so the whole
re-initialisation can be captured in a CUDA graph.
"""

import warp as wp

# forward launches only (nothing differentiates through these kernels): no adjoint code
# to compile, about half of a cold compile
wp.set_module_options({"enable_backward": False})

PI = wp.constant(3.14159265358979)
# seed coordinate marking "no seed here" (any real pixel coordinate is >= -1)
NO_SEED = wp.constant(-1.0e9)


@wp.func
def heaviside(s: float, eps: float) -> float:
    """Regularised Heaviside H(s) of (4.19)."""
    return 0.5 + wp.atan(s / eps) / PI


@wp.func
def heaviside_prime(s: float, eps: float) -> float:
    """H'(s), the factor of (4.20)."""
    return eps / (PI * (eps * eps + s * s))


@wp.func
def clamp_phi(phi: wp.array3d(dtype=wp.float32), cam: int, row: int, col: int) -> float:
    """Phi with replicated borders (Neumann boundary for the finite differences)."""
    h = phi.shape[1]
    w = phi.shape[2]
    r = wp.min(wp.max(row, 0), h - 1)
    c = wp.min(wp.max(col, 0), w - 1)
    return phi[cam, r, c]


@wp.func
def curvature_of(c0: float, xm: float, xp: float, ym: float, yp: float, pp: float, mp: float, pm: float, mm: float,
                 kappa_max: float) -> float:
    """div(grad Phi / |grad Phi|) of (4.20) by central differences from a pixel's Phi and its
    neighbours' (x -/+, y -/+, then the diagonals (+1, +1), (-1, +1), (+1, -1), (-1, -1) as
    (row, col) offsets), clamped to +-kappa_max (no pixel contour bends faster than 1/pixel;
    the clamp keeps ridges of Phi, where the gradient vanishes, from blowing up)."""
    fx = 0.5 * (xp - xm)
    fy = 0.5 * (yp - ym)
    fxx = xp - 2.0 * c0 + xm
    fyy = yp - 2.0 * c0 + ym
    fxy = 0.25 * (pp - mp - pm + mm)
    g2 = fx * fx + fy * fy + 1.0e-8
    k = (fxx * fy * fy - 2.0 * fx * fy * fxy + fyy * fx * fx) / (g2 * wp.sqrt(g2))
    return wp.clamp(k, -kappa_max, kappa_max)


@wp.func
def curvature(phi: wp.array3d(dtype=wp.float32), cam: int, row: int, col: int, kappa_max: float) -> float:
    """:func:`curvature_of` at a pixel, with replicated borders (:func:`clamp_phi`)."""
    return curvature_of(clamp_phi(phi, cam, row, col), clamp_phi(phi, cam, row, col - 1),
                        clamp_phi(phi, cam, row, col + 1), clamp_phi(phi, cam, row - 1, col),
                        clamp_phi(phi, cam, row + 1, col), clamp_phi(phi, cam, row + 1, col + 1),
                        clamp_phi(phi, cam, row - 1, col + 1), clamp_phi(phi, cam, row + 1, col - 1),
                        clamp_phi(phi, cam, row - 1, col - 1), kappa_max)


@wp.func
def curvature_inner(phi: wp.array3d(dtype=wp.float32), cam: int, row: int, col: int, kappa_max: float) -> float:
    """:func:`curvature` at a pixel whose eight neighbours are in the image: no clamping
    (7 % of a CPU ``evolve_step``)."""
    return curvature_of(phi[cam, row, col], phi[cam, row, col - 1], phi[cam, row, col + 1], phi[cam, row - 1, col],
                        phi[cam, row + 1, col], phi[cam, row + 1, col + 1], phi[cam, row - 1, col + 1],
                        phi[cam, row + 1, col - 1], phi[cam, row - 1, col - 1], kappa_max)


@wp.kernel
def image_bins_rgb(
    image: wp.array4d(dtype=wp.uint8),  # (C, H, W, 3) RGB
    bins: int,  # histogram bins per channel
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # outputs
    bin_index: wp.array3d(dtype=wp.int32),  # (C, H, W) joint RGB bin in [0, bins**3)
    colour: wp.array3d(dtype=wp.vec3),  # (C, H, W) RGB - 128, grey levels (the local statistics')
):
    """Joint colour bin and centred colour of each pixel. One thread per (camera, row, run of
    ``run`` columns)."""
    cam, row, chunk = wp.tid()
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, image.shape[2])):
        ri = int(image[cam, row, col, 0])
        gi = int(image[cam, row, col, 1])
        bi = int(image[cam, row, col, 2])
        bin_index[cam, row, col] = ((ri * bins // 256) * bins + gi * bins // 256) * bins + bi * bins // 256
        colour[cam, row, col] = wp.vec3(float(ri) - 128.0, float(gi) - 128.0, float(bi) - 128.0)


@wp.kernel
def image_bins_grey(
    image: wp.array3d(dtype=wp.uint8),  # (C, H, W) grey
    bins: int,  # histogram bins
    run: int,  # columns per thread, as in image_bins_rgb
    # outputs
    bin_index: wp.array3d(dtype=wp.int32),  # (C, H, W) grey bin in [0, bins)
    colour: wp.array3d(dtype=wp.vec3),  # (C, H, W) (grey - 128, 0, 0)
):
    """Grey-value bin and centred grey value of each pixel (in the first channel; the other
    two are 0, so that a local Gaussian is the grey value's times N(0; 0, reg)^2, a constant
    that ``LocalStats.log_bin`` takes out). One thread per (camera, row, run of ``run``
    columns)."""
    cam, row, chunk = wp.tid()
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, image.shape[2])):
        v = int(image[cam, row, col])
        bin_index[cam, row, col] = v * bins // 256
        colour[cam, row, col] = wp.vec3(float(v) - 128.0, 0.0, 0.0)


@wp.kernel
def mask_to_sign(
    mask: wp.array3d(dtype=wp.uint8),  # (C, H, W) nonzero = foreground
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # outputs
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W) +1 inside, -1 outside
):
    """Binary mask as a two-valued level set; :func:`jfa_seed` then puts the zero crossing
    half-way between a foreground and a background pixel. One thread per (camera, row, run of
    ``run`` columns)."""
    cam, row, chunk = wp.tid()
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, phi.shape[2])):
        if mask[cam, row, col] != wp.uint8(0):
            phi[cam, row, col] = 1.0
        else:
            phi[cam, row, col] = -1.0


@wp.func
def jfa_seed_at(phi: wp.array3d(dtype=wp.float32), cam: int, row: int, col: int) -> wp.vec2:
    """The seed of one pixel (:func:`jfa_seed`)."""
    h = phi.shape[1]
    w = phi.shape[2]
    p = phi[cam, row, col]
    inside = p > 0.0
    tx = float(2.0)
    sx = float(0.0)
    ty = float(2.0)
    sy = float(0.0)
    for k in range(2):
        d = 2 * k - 1
        c = col + d
        if c >= 0 and c < w:
            q = phi[cam, row, c]
            if (q > 0.0) != inside:
                t = p / (p - q)
                if t < tx:
                    tx = t
                    sx = float(d)
        r = row + d
        if r >= 0 and r < h:
            q = phi[cam, r, col]
            if (q > 0.0) != inside:
                t = p / (p - q)
                if t < ty:
                    ty = t
                    sy = float(d)
    off = wp.vec2(0.0, 0.0)
    found = bool(True)
    if sx != 0.0 and sy != 0.0:
        if tx < 1.0e-6 or ty < 1.0e-6:
            off = wp.vec2(0.0, 0.0)
        else:
            ix = 1.0 / tx
            iy = 1.0 / ty
            off = wp.vec2(sy * iy, sx * ix) / (ix * ix + iy * iy)
    elif sx != 0.0:
        off = wp.vec2(0.0, sx * tx)
    elif sy != 0.0:
        off = wp.vec2(sy * ty, 0.0)
    else:
        found = False
    if found:
        return wp.vec2(float(row), float(col)) + off
    return wp.vec2(NO_SEED, NO_SEED)


@wp.kernel
def jfa_seed(
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # outputs
    seed: wp.array3d(dtype=wp.vec2),  # (C, H, W) (row, col) of the nearest zero crossing, NO_SEED if none
):
    """Sub-pixel zero crossing next to each contour pixel. One thread per (camera, row, run
    of ``run`` columns).

    A pixel whose 4-neighbour lies on the other side (inside = Phi > 0) finds the crossing
    along each axis by linear interpolation (t in [0, 1]); with crossings along both axes the
    seed is the foot of the perpendicular on the line through the two, which is the first-order
    closest interface point also for slanted contours."""
    cam, row, chunk = wp.tid()
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, phi.shape[2])):
        seed[cam, row, col] = jfa_seed_at(phi, cam, row, col)


@wp.func
def jfa_pixel(seed_in: wp.array3d(dtype=wp.vec2), step: int, cam: int, row: int, col: int) -> wp.vec2:
    """The nearest of the seeds held by pixel (row, col) and the 3x3 pixels ``step`` away."""
    h = seed_in.shape[1]
    w = seed_in.shape[2]
    here = wp.vec2(float(row), float(col))
    best = seed_in[cam, row, col]
    best_d2 = float(1.0e30)
    if best[0] > NO_SEED:
        best_d2 = wp.length_sq(best - here)
    for dy in range(-1, 2):
        for dx in range(-1, 2):
            r = row + dy * step
            c = col + dx * step
            if r >= 0 and r < h and c >= 0 and c < w:
                s = seed_in[cam, r, c]
                if s[0] > NO_SEED:
                    d2 = wp.length_sq(s - here)
                    if d2 < best_d2:
                        best_d2 = d2
                        best = s
    return best


@wp.kernel
def jfa_pass(
    seed_in: wp.array3d(dtype=wp.vec2),  # (C, H, W) nearest seed so far
    step: int,  # jump length in pixels
    run: int,  # columns per thread (1 on CUDA; more on the CPU, where a thread costs more)
    # outputs
    seed_out: wp.array3d(dtype=wp.vec2),  # (C, H, W) nearest seed after this pass
):
    """One jump-flooding pass: keep the nearest of the seeds held by the 3x3 pixels at
    distance ``step``. One thread per (camera, row, run of ``run`` columns)."""
    cam, row, chunk = wp.tid()
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, seed_in.shape[2])):
        seed_out[cam, row, col] = jfa_pixel(seed_in, step, cam, row, col)


@wp.kernel
def jfa_finish(
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W) level set giving the sign
    seed: wp.array3d(dtype=wp.vec2),  # (C, H, W) nearest zero crossing
    cap: float,  # distance written where no contour exists, pixels
    # outputs
    phi_out: wp.array3d(dtype=wp.float32),  # (C, H, W) signed distance, pixels, |.| <= cap
):
    """Signed distance to the nearest zero crossing. One thread per (camera, pixel)."""
    cam, row, col = wp.tid()
    s = seed[cam, row, col]
    d = cap
    if s[0] > NO_SEED:
        d = wp.min(wp.length(s - wp.vec2(float(row), float(col))), cap)
    if phi[cam, row, col] > 0.0:
        phi_out[cam, row, col] = d
    else:
        phi_out[cam, row, col] = -d


@wp.func
def region_weight(p: float, margin: float, band: float) -> float:
    """A pixel's weight in its region's statistics (Phi = ``p``): min(|Phi| / margin, 1)
    (``margin`` 0: 1), and 0 for background farther than ``band`` from the contour (``band``
    0: none)."""
    w = float(1.0)
    if margin > 0.0:
        w = wp.min(wp.abs(p) / margin, 1.0)
    if band > 0.0 and p < -band:
        w = 0.0
    return w


@wp.kernel
def hist_accumulate(
    bin_index: wp.array3d(dtype=wp.int32),  # (C, H, W)
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W) signed distance, pixels
    margin: float,  # weight ramps from 0 at the contour to 1 at this distance, pixels (0: all 1)
    band: float,  # background pixels farther than this from the contour are left out, pixels (0: none)
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    y0: int,  # the launch's rows start at row y0 ...
    x0: int,  # ... and its runs at column x0 ...
    x1: int,  # ... and end before column x1 (a box holding every pixel of weight > 0)
    # outputs
    hist: wp.array3d(dtype=wp.float32),  # (C, 2, NB) weighted counts, zeroed by the caller
):
    """E-step of the EM re-estimation: each pixel counts in the histogram of the region it is
    currently assigned to (Phi > 0: region 0), weighted by its confidence min(|Phi| / margin, 1):
    pixels next to the contour are the ones whose side is in doubt. With ``band`` > 0 the
    background density is that of the surroundings of the contour (the pixels a moving contour
    can reach), not of the whole image. One thread per (camera, row, run of ``run`` columns)
    of the box from (y0, x0) to column x1: on the CPU the box of Phi >= -band (the pixels
    outside it weigh 0, and the weighted counts are added in the same order either way)."""
    cam, r, chunk = wp.tid()
    row = y0 + r
    c0 = x0 + chunk * run
    for col in range(c0, wp.min(c0 + run, x1)):
        p = phi[cam, row, col]
        region = 1
        if p > 0.0:
            region = 0
        w = region_weight(p, margin, band)
        if w > 0.0:
            wp.atomic_add(hist, cam, region, bin_index[cam, row, col], w)


@wp.kernel
def hist_blur(
    hist_in: wp.array3d(dtype=wp.float32),  # (C, 2, NB)
    weights: wp.array1d(dtype=wp.float32),  # (2 * radius + 1,) Gaussian taps
    radius: int,  # taps either side
    bins: int,  # bins along the blurred axis
    stride: int,  # distance in NB between neighbouring bins along that axis
    # outputs
    hist_out: wp.array3d(dtype=wp.float32),  # (C, 2, NB)
):
    """One separable pass of the Gaussian K_sigma smoothing of a histogram (section 4.1),
    zero outside the colour cube. One thread per (camera, region, bin)."""
    cam, region, b = wp.tid()
    coord = (b // stride) % bins
    acc = float(0.0)
    for k in range(-radius, radius + 1):
        c = coord + k
        if c >= 0 and c < bins:
            acc += weights[k + radius] * hist_in[cam, region, b + k * stride]
    hist_out[cam, region, b] = acc


@wp.kernel
def hist_blur_lines(
    hist_in: wp.array3d(dtype=wp.float32),  # (C, 2, NB)
    weights: wp.array1d(dtype=wp.float32),  # (2 * radius + 1,) Gaussian taps
    radius: int,
    bins: int,
    stride: int,
    # outputs
    hist_out: wp.array3d(dtype=wp.float32),  # (C, 2, NB)
):
    """:func:`hist_blur` with one thread per (camera, region, line of ``bins`` bins along
    the blurred axis), for the CPU backend, where a thread costs tens of nanoseconds and
    the per-bin kernel's 2 x 32768 threads a camera cost more than their taps. The same
    sums in the same order: bit for bit the per-bin kernel's result. Only the bins within
    ``radius`` of the line's first and last non-empty bins take their taps; the others (a
    whole empty line, most of a joint colour histogram's) are written as zeros: their taps'
    sum of zeros is exactly zero (bench/NOTES.md section 54)."""
    cam, region, line = wp.tid()
    b0 = (line // stride) * (stride * bins) + line % stride
    lo = int(bins)
    for coord in range(bins):
        if hist_in[cam, region, b0 + coord * stride] != 0.0:
            lo = coord
            break
    if lo == bins:
        for coord in range(bins):
            hist_out[cam, region, b0 + coord * stride] = 0.0
        return
    hi = lo
    for back in range(bins - 1 - lo):
        coord = bins - 1 - back
        if hist_in[cam, region, b0 + coord * stride] != 0.0:
            hi = coord
            break
    # the default sigma's seven taps, written out where the window lies inside the line (the
    # same sums in the same order): a loop over dynamic taps was most of the pass
    seven = radius == 3
    w0 = float(0.0)
    w1 = float(0.0)
    w2 = float(0.0)
    w3 = float(0.0)
    w4 = float(0.0)
    w5 = float(0.0)
    w6 = float(0.0)
    if seven:
        w0 = weights[0]
        w1 = weights[1]
        w2 = weights[2]
        w3 = weights[3]
        w4 = weights[4]
        w5 = weights[5]
        w6 = weights[6]
    for coord in range(bins):
        acc = float(0.0)
        if coord >= lo - radius and coord <= hi + radius:
            if seven and coord >= 3 and coord + 3 < bins:
                b = b0 + (coord - 3) * stride
                acc = (((((((acc + w0 * hist_in[cam, region, b]) + w1 * hist_in[cam, region, b + stride])
                            + w2 * hist_in[cam, region, b + 2 * stride]) + w3 * hist_in[cam, region, b + 3 * stride])
                          + w4 * hist_in[cam, region, b + 4 * stride]) + w5 * hist_in[cam, region, b + 5 * stride])
                        + w6 * hist_in[cam, region, b + 6 * stride])
            else:
                for k in range(-radius, radius + 1):
                    c = coord + k
                    if c >= 0 and c < bins:
                        acc += weights[k + radius] * hist_in[cam, region, b0 + c * stride]
        hist_out[cam, region, b0 + coord * stride] = acc


@wp.kernel
def hist_total(
    hist: wp.array3d(dtype=wp.float32),  # (C, 2, NB)
    chunk: int,  # bins summed per thread
    # outputs
    total: wp.array2d(dtype=wp.float32),  # (C, 2) sum over bins, zeroed by the caller
):
    """Mass of each smoothed histogram. One thread per (camera, region, run of ``chunk``
    bins), one atomic add per thread: with a thread (and an atomic) per bin, the 2 x 32768
    adds of a camera's joint histograms onto two addresses serialised (~0.47 ms a launch on
    an H200, bench/NOTES.md section 19)."""
    cam, region, k = wp.tid()
    b0 = k * chunk
    acc = float(0.0)
    for b in range(b0, wp.min(b0 + chunk, hist.shape[2])):
        acc += hist[cam, region, b]
    wp.atomic_add(total, cam, region, acc)


@wp.kernel
def hist_log_density(
    hist: wp.array3d(dtype=wp.float32),  # (C, 2, NB) smoothed counts
    total: wp.array2d(dtype=wp.float32),  # (C, 2) their sums
    floor: float,  # fraction of a uniform density mixed in, in (0, 1)
    run: int,  # bins per thread (1 on CUDA; more on the CPU, where a thread costs more)
    # outputs
    log_p: wp.array3d(dtype=wp.float32),  # (C, 2, NB) log p_1, log p_2
):
    """M-step: log density ``log((1 - floor) h / N + floor / NB)``; an empty region gets the
    uniform density, so log p is always finite. One thread per (camera, region, run of
    ``run`` bins). An empty bin's density is the same for every empty bin of the region, so
    a run takes its logarithm once (the same expression: the same value) for its empty bins,
    most of a joint colour histogram's (bench/NOTES.md section 54)."""
    cam, region, chunk = wp.tid()
    nb = float(hist.shape[2])
    n = total[cam, region]
    b0 = chunk * run
    b1 = wp.min(b0 + run, hist.shape[2])
    if n <= 0.5:
        u = wp.log(1.0 / nb)
        for b in range(b0, b1):
            log_p[cam, region, b] = u
        return
    log_empty = float(0.0)
    have_empty = int(0)
    for b in range(b0, b1):
        h = hist[cam, region, b]
        if h == 0.0:
            if have_empty == 0:
                log_empty = wp.log((1.0 - floor) * h / n + floor / nb)
                have_empty = 1
            log_p[cam, region, b] = log_empty
        else:
            log_p[cam, region, b] = wp.log((1.0 - floor) * h / n + floor / nb)


@wp.func
def mix_background(lp2: float, t: wp.vec2) -> float:
    """``log(exp(t.x) + exp(t.y + lp2))``: the per-pixel background model's terms ``t`` (see
    :func:`log_p2`) mixed into a region density ``lp2``, without overflow."""
    h = lp2 + t[1]
    # a term below the other by more than 20 adds exp(-20) to 1, nothing in float32: the
    # larger one itself, bit for bit, without the two exponentials and the logarithm (the
    # pixels the model has not learnt, and the person's, are all such)
    d = t[0] - h
    if d < -20.0:
        return h
    if d > 20.0:
        return t[0]
    m = wp.max(t[0], h)
    return m + wp.log(wp.exp(t[0] - m) + wp.exp(h - m))


@wp.func
def log_p2(
    log_p: wp.array3d(dtype=wp.float32),
    bg: wp.array3d(dtype=wp.vec2),
    use_bg: int,
    cam: int,
    row: int,
    col: int,
    b: int,
) -> float:
    """log p2 of a pixel: the background histogram's, or with a per-pixel background model
    (``use_bg``) the mixture ``log(exp(bg.x) + exp(bg.y + log p2_hist))``, where ``bg.x`` is
    the log of the model's weighted probability of the pixel's colour bin and ``bg.y`` the
    log of the histogram's share (0 where the model has no estimate: the histogram alone)."""
    lp2 = log_p[cam, 1, b]
    if use_bg != 0:
        lp2 = mix_background(lp2, bg[cam, row, col])
    return lp2


# norm of a block whose window holds too little of a region for a local density
NO_LOCAL = wp.constant(-1.0e30)


@wp.struct
class LocalStats:
    """Local region statistics (a Gaussian per region and block of pixels, see
    :func:`local_density`) and how much they weigh in the force. ``weight`` 0: unused."""

    colour: wp.array3d(dtype=wp.vec3)  # (C, H, W) centred colour of each pixel
    mean: wp.array4d(dtype=wp.vec3)  # (C, GH, GW, 2) local mean colour of each region
    inv: wp.array4d(dtype=wp.mat33)  # (C, GH, GW, 2) inverse of the local covariance's Cholesky factor
    norm: wp.array4d(dtype=wp.float32)  # (C, GH, GW, 2) -log det(cov) / 2, or NO_LOCAL
    block: int  # block side, pixels
    weight: float  # share of the local log ratio in the data force, [0, 1]
    log_bin: float  # log of a histogram bin's volume in the local densities' units (see data_ratio)
    background: wp.array(dtype=wp.int32)  # (C,) 1: the camera's background model (where on) is mixed into q2 too


@wp.kernel
def local_accumulate(
    colour: wp.array3d(dtype=wp.vec3),  # (C, H, W)
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    margin: float,  # region_weight's, pixels
    band: float,  # region_weight's, pixels
    block: int,  # block side, pixels
    box: wp.vec4i,  # (y0, y1, x0, x1): every pixel of weight > 0 lies inside (the image: all)
    # outputs
    stats: wp.array4d(dtype=wp.float32),  # (C, GH, GW, 20): per region w, sum w x (3), sum w x x^T (6)
):
    """E-step of the local statistics: per block of ``block`` x ``block`` pixels and region,
    the weighted count, colour sum and sum of colour products (weights: :func:`region_weight`).
    One thread per (camera, block row, block column); no atomics. Only the block's pixels
    inside ``box`` are visited (on the CPU the box of Phi >= -band; the others weigh 0: the
    same sums)."""
    cam, by, bx = wp.tid()
    h = wp.min(phi.shape[1], box[1])
    w = wp.min(phi.shape[2], box[3])
    n0 = float(0.0)
    n1 = float(0.0)
    s0 = wp.vec3(0.0)
    s1 = wp.vec3(0.0)
    d0 = wp.vec3(0.0)  # xx, yy, zz
    d1 = wp.vec3(0.0)
    o0 = wp.vec3(0.0)  # xy, xz, yz
    o1 = wp.vec3(0.0)
    for row in range(wp.max(by * block, box[0]), wp.min((by + 1) * block, h)):
        for col in range(wp.max(bx * block, box[2]), wp.min((bx + 1) * block, w)):
            p = phi[cam, row, col]
            wt = region_weight(p, margin, band)
            if wt > 0.0:
                x = colour[cam, row, col]
                d = wp.cw_mul(x, x)
                o = wp.vec3(x[0] * x[1], x[0] * x[2], x[1] * x[2])
                if p > 0.0:
                    n0 += wt
                    s0 += wt * x
                    d0 += wt * d
                    o0 += wt * o
                else:
                    n1 += wt
                    s1 += wt * x
                    d1 += wt * d
                    o1 += wt * o
    stats[cam, by, bx, 0] = n0
    stats[cam, by, bx, 10] = n1
    for k in range(3):
        stats[cam, by, bx, 1 + k] = s0[k]
        stats[cam, by, bx, 4 + k] = d0[k]
        stats[cam, by, bx, 7 + k] = o0[k]
        stats[cam, by, bx, 11 + k] = s1[k]
        stats[cam, by, bx, 14 + k] = d1[k]
        stats[cam, by, bx, 17 + k] = o1[k]


@wp.kernel
def local_density(
    stats: wp.array4d(dtype=wp.float32),  # (C, GH, GW, 20) from local_accumulate
    radius: int,  # the window is (2 radius + 1)^2 blocks around the block
    reg: float,  # variance floor added to the covariance's diagonal, grey levels^2
    min_weight: float,  # a region with less weight in the window gets no local density
    blocks: wp.vec4i,  # (row0, row1, col0, col1): the blocks outside hold no weight
    # (local_accumulate's box in blocks; the whole grid: all may)
    # outputs
    mean: wp.array4d(dtype=wp.vec3),  # (C, GH, GW, 2)
    inv: wp.array4d(dtype=wp.mat33),  # (C, GH, GW, 2)
    norm: wp.array4d(dtype=wp.float32),  # (C, GH, GW, 2)
):
    """M-step of the local statistics: the Gaussian of each region's colours in the window
    of blocks around a block (mean; of the covariance + ``reg`` I, the inverse L^-1 of its
    Cholesky factor, so that the Mahalanobis term is |L^-1 (x - mean)|^2, and -log det / 2
    = -sum log L_ii). Camera colour channels are strongly correlated (a grey image's are
    equal), so the covariance is near-singular but for ``reg``: the cofactor determinant and
    inverse lose ~3 digits to cancellation in float32, the factorisation does not.
    One thread per (camera, block row, block column, region); a window without a block of
    ``blocks`` has no weight (as the sum of its zeros finds) and is written so at once."""
    cam, by, bx, region = wp.tid()
    gh = stats.shape[1]
    gw = stats.shape[2]
    o = region * 10
    if by + radius < blocks[0] or by - radius >= blocks[1] or bx + radius < blocks[2] or bx - radius >= blocks[3]:
        norm[cam, by, bx, region] = NO_LOCAL  # mean and inv are not read there
        return
    n = float(0.0)
    s = wp.vec3(0.0)
    d = wp.vec3(0.0)
    q = wp.vec3(0.0)
    for yy in range(wp.max(by - radius, 0), wp.min(by + radius + 1, gh)):
        for xx in range(wp.max(bx - radius, 0), wp.min(bx + radius + 1, gw)):
            n += stats[cam, yy, xx, o]
            s += wp.vec3(stats[cam, yy, xx, o + 1], stats[cam, yy, xx, o + 2], stats[cam, yy, xx, o + 3])
            d += wp.vec3(stats[cam, yy, xx, o + 4], stats[cam, yy, xx, o + 5], stats[cam, yy, xx, o + 6])
            q += wp.vec3(stats[cam, yy, xx, o + 7], stats[cam, yy, xx, o + 8], stats[cam, yy, xx, o + 9])
    if n < wp.max(min_weight, 1.0e-6):
        norm[cam, by, bx, region] = NO_LOCAL  # mean and inv are not read there
        return
    mu = s / n
    a00 = d[0] / n - mu[0] * mu[0] + reg
    a11 = d[1] / n - mu[1] * mu[1] + reg
    a22 = d[2] / n - mu[2] * mu[2] + reg
    a10 = q[0] / n - mu[0] * mu[1]
    a20 = q[1] / n - mu[0] * mu[2]
    a21 = q[2] / n - mu[1] * mu[2]
    # Cholesky factor L (the floor keeps each pivot >= reg / 2 against rounding)
    l00 = wp.sqrt(wp.max(a00, 0.5 * reg))
    l10 = a10 / l00
    l20 = a20 / l00
    l11 = wp.sqrt(wp.max(a11 - l10 * l10, 0.5 * reg))
    l21 = (a21 - l20 * l10) / l11
    l22 = wp.sqrt(wp.max(a22 - l20 * l20 - l21 * l21, 0.5 * reg))
    m00 = 1.0 / l00
    m11 = 1.0 / l11
    m22 = 1.0 / l22
    m10 = -l10 * m00 / l11
    m21 = -l21 * m11 / l22
    m20 = -(l20 * m00 + l21 * m10) / l22
    mean[cam, by, bx, region] = mu
    inv[cam, by, bx, region] = wp.mat33(m00, 0.0, 0.0, m10, m11, 0.0, m20, m21, m22)
    norm[cam, by, bx, region] = -(wp.log(l00) + wp.log(l11) + wp.log(l22))


@wp.func
def local_log_densities(local: LocalStats, cam: int, row: int, col: int) -> wp.vec3:
    """(log q1, log q2, the share known) of the local Gaussians at a pixel (without the
    -3/2 log 2 pi): bilinear over the four nearest block centres, each with both regions'
    densities; a centre where a region has none is left out and its share is missing from
    the third value (the first two are the known centres' weighted sums)."""
    gh = local.norm.shape[1]
    gw = local.norm.shape[2]
    fb = float(local.block)
    fy = (float(row) + 0.5) / fb - 0.5
    fx = (float(col) + 0.5) / fb - 0.5
    y0 = int(wp.floor(fy))
    x0 = int(wp.floor(fx))
    ty = fy - float(y0)
    tx = fx - float(x0)
    x = local.colour[cam, row, col]
    acc1 = float(0.0)
    acc2 = float(0.0)
    known = float(0.0)
    for dy in range(2):
        by = wp.clamp(y0 + dy, 0, gh - 1)
        wy = 1.0 - ty
        if dy == 1:
            wy = ty
        for dx in range(2):
            bx = wp.clamp(x0 + dx, 0, gw - 1)
            wx = 1.0 - tx
            if dx == 1:
                wx = tx
            c1 = local.norm[cam, by, bx, 0]
            c2 = local.norm[cam, by, bx, 1]
            wgt = wy * wx
            if c1 > NO_LOCAL and c2 > NO_LOCAL and wgt > 0.0:
                e1 = x - local.mean[cam, by, bx, 0]
                e2 = x - local.mean[cam, by, bx, 1]
                acc1 += wgt * (c1 - 0.5 * wp.length_sq(local.inv[cam, by, bx, 0] @ e1))
                acc2 += wgt * (c2 - 0.5 * wp.length_sq(local.inv[cam, by, bx, 1] @ e2))
                known += wgt
    return wp.vec3(acc1, acc2, known)


@wp.func
def data_ratio(
    log_p: wp.array3d(dtype=wp.float32),
    bg: wp.array3d(dtype=wp.vec2),
    use_bg: int,
    local: LocalStats,
    clip: float,
    cam: int,
    row: int,
    col: int,
    b: int,
) -> float:
    """log p1/p2 of a pixel of colour bin ``b``: :func:`pooled_ratio` of the histograms'
    log p1 and log p2 (with the background model, :func:`log_p2`)."""
    return pooled_ratio(log_p[cam, 0, b], log_p2(log_p, bg, use_bg, cam, row, col, b), bg, use_bg, local, clip,
                        cam, row, col)


@wp.func
def pooled_ratio(
    lp1: float,
    lp2: float,
    bg: wp.array3d(dtype=wp.vec2),
    use_bg: int,
    local: LocalStats,
    clip: float,
    cam: int,
    row: int,
    col: int,
) -> float:
    """The histograms' log p1/p2 (``lp1 - lp2``) clipped to +-``clip``; with local
    statistics, the log-linear pool ``(1 - a) hist + a local`` of the two clipped log ratios,
    ``a = weight * known share``. The local ratio mixes the background model into q2 as
    :func:`log_p2` does into the histogram's p2, with q1, q2 turned into a bin's probability
    (``log_bin``: the model's terms are per histogram bin)."""
    f = wp.clamp(lp1 - lp2, -clip, clip)
    if local.weight > 0.0:
        lq = local_log_densities(local, cam, row, col)
        if lq[2] > 0.0:
            a = local.weight * lq[2]
            lq1 = lq[0] / lq[2] + local.log_bin
            lq2 = lq[1] / lq[2] + local.log_bin
            if use_bg != 0 and local.background[cam] != 0:
                lq2 = mix_background(lq2, bg[cam, row, col])
            f = (1.0 - a) * f + a * wp.clamp(lq1 - lq2, -clip, clip)
    return f


@wp.func
def region_force(
    log_p: wp.array3d(dtype=wp.float32),
    bg: wp.array3d(dtype=wp.vec2),
    use_bg: int,
    local: LocalStats,
    prior_phi: wp.array3d(dtype=wp.float32),
    clip: float,
    shape_lambda: float,
    cam: int,
    row: int,
    col: int,
    b: int,
) -> float:
    """The data part of the force of (4.20) at a pixel of colour bin ``b``: log p1/p2
    (:func:`data_ratio`), plus the shape term ``clamp(lambda Phi_prior, -clip, clip)`` when
    ``shape_lambda`` > 0."""
    f = data_ratio(log_p, bg, use_bg, local, clip, cam, row, col, b)
    if shape_lambda > 0.0:
        f += wp.clamp(shape_lambda * prior_phi[cam, row, col], -clip, clip)
    return f


@wp.kernel
def evolve_step(
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    force: wp.array3d(dtype=wp.float32),  # (C, H, W) the data part of the force, from force_map
    dt: float,  # time step
    nu: float,  # curvature weight of (4.19)
    eps: float,  # Heaviside width, pixels
    band: float,  # narrow band: pixels with |Phi| > band are copied unchanged (0: off)
    run: int,  # columns per thread (1 on CUDA; more on the CPU, where a thread costs more)
    # outputs
    phi_out: wp.array3d(dtype=wp.float32),  # (C, H, W)
):
    """One explicit gradient-descent step of (4.20) plus the shape term. One thread per
    (camera, row, run of ``run`` columns).

    (4.20): dPhi/dt = H'(Phi) (log p1/p2 + nu div(grad Phi / |grad Phi|)).
    Shape term: the energy -sum s H(Phi) with s = clamp(lambda Phi_prior, -clip, clip) adds s
    inside the bracket: a pull toward the prior silhouette that grows with the distance from
    it, so a region of the person's colours touching the silhouette (clutter) is annexed only
    up to the distance where the pull outweighs log p1/p2, while next to the prior contour
    (where the true contour is) the pull is ~0.

    The data part of the bracket (:func:`region_force`: log p1/p2 and the shape term) does
    not depend on Phi: it changes only when the densities are re-estimated, so
    :func:`force_map` writes it once per re-estimation and re-initialisation into ``force``,
    and a step reads it (4 bytes) instead of the bin, both densities, the background terms,
    the local statistics and the prior distance of every band pixel.

    Narrow band: a pixel farther than ``band`` from the zero level is copied (8 bytes of
    traffic instead of 16 and no stencil); ``SegmentState`` picks ``band`` so that no such
    pixel could reach the zero level before the next re-initialisation."""
    cam, row, chunk = wp.tid()
    c0 = chunk * run
    w = phi.shape[2]
    inner_row = row > 0 and row < phi.shape[1] - 1
    for col in range(c0, wp.min(c0 + run, w)):
        p = phi[cam, row, col]
        if band > 0.0 and wp.abs(p) > band:
            phi_out[cam, row, col] = p
            continue
        k = float(0.0)
        if inner_row and col > 0 and col < w - 1:
            k = curvature_inner(phi, cam, row, col, 1.0)
        else:
            k = curvature(phi, cam, row, col, 1.0)
        f = force[cam, row, col] + nu * k
        phi_out[cam, row, col] = p + dt * heaviside_prime(p, eps) * f


@wp.kernel
def force_map(
    bin_index: wp.array3d(dtype=wp.int32),  # (C, H, W)
    log_p: wp.array3d(dtype=wp.float32),  # (C, 2, NB)
    prior_phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    bg: wp.array3d(dtype=wp.vec2),  # (C, H, W) per-pixel background model terms (see log_p2)
    use_bg: int,
    local: LocalStats,
    clip: float,
    shape_lambda: float,
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    level: float,  # map the pixels within ``radius`` of a pixel with Phi >= level
    radius: int,  # nucleate_holes' window radius
    run: int,  # columns per thread, as in evolve_step
    row0: int,  # the launch's first row and column (a box of the image; 0, 0: all of it)
    col0: int,  # ... a multiple of run, so the runs are those of a launch over the image
    # outputs
    force: wp.array3d(dtype=wp.float32),  # (C, H, W)
):
    """The data part of the force (:func:`region_force`) for :func:`evolve_step` and
    :func:`nucleate_holes`, at the pixels they read: a run of columns is mapped only when a
    pixel with Phi >= ``level`` lies within ``radius`` of it (elsewhere ``force`` keeps what
    it held). ``SegmentState`` passes ``level = -band``: the narrow band's pixels are the
    only ones a step changes until the next re-initialisation, and every pixel inside the
    contour when the holes open was inside or in the band when the map was made, so one map
    serves every step and the hole opening between two re-estimations. One thread per
    (camera, row, run of ``run`` columns) of the box from ``row0``, ``col0``: the CPU's
    launches skip the rows and runs that no pixel with Phi >= ``level`` is near."""
    cam, r0, chunk = wp.tid()
    row = row0 + r0
    h = phi.shape[1]
    w = phi.shape[2]
    c0 = col0 + chunk * run
    c1 = wp.min(c0 + run, w)
    near = int(0)
    for r in range(wp.max(row - radius, 0), wp.min(row + radius + 1, h)):
        for c in range(wp.max(c0 - radius, 0), wp.min(c1 + radius, w)):
            if phi[cam, r, c] >= level:
                near = 1
                break
        if near != 0:
            break
    if near == 0:
        return
    for col in range(c0, c1):
        force[cam, row, col] = region_force(log_p, bg, use_bg, local, prior_phi, clip, shape_lambda, cam, row, col,
                                            bin_index[cam, row, col])


@wp.kernel
def nucleate_holes(
    force: wp.array3d(dtype=wp.float32),  # (C, H, W) from force_map
    threshold: float,  # nats: open a hole where the mean force is below -threshold
    radius: int,  # the mean is over the (2 radius + 1)^2 window (inside the image)
    run: int,  # columns per thread, as in evolve_step
    y0: int,  # the launch's rows start at row y0 ...
    x0: int,  # ... and its runs at column x0 ...
    x1: int,  # ... and end before column x1 (a box holding every pixel with Phi > 0)
    # in and out
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
):
    """Open holes in the foreground where the data say background: an inside pixel
    (Phi > 0) whose window's mean force (the clipped log p1/p2 plus the shape term, as in
    :func:`evolve_step`, from :func:`force_map`) is below ``-threshold`` is set to Phi = -1;
    the re-initialisation that follows makes the new zero level a contour that then evolves.
    Phi far inside barely moves under (4.20) (H'(Phi) ~ 1 / Phi^2), so without this a gap
    that the initial mask closed (between an arm and the trunk, between the legs) stays
    foreground. The window's mean is the topological derivative of (4.19) for flipping it; a
    window of radius r outweighs its curvature cost 2 pi r nu when the mean exceeds 2 nu / r
    in magnitude. The force is mapped once per pixel first: each window overlaps
    (2 radius + 1)^2 others, and the force's logarithm is most of a pixel's cost. One thread
    per (camera, row, run of ``run`` columns) of the box from (y0, x0) to column x1 (on the
    CPU the force map's box, which holds every inside pixel); reads Phi only at its own
    pixel, so in place."""
    cam, r0, chunk = wp.tid()
    row = y0 + r0
    h = phi.shape[1]
    w = phi.shape[2]
    c0 = x0 + chunk * run
    for col in range(c0, wp.min(c0 + run, x1)):
        if phi[cam, row, col] <= 0.0:
            continue
        total = float(0.0)
        n = float(0.0)
        if radius == 2 and row >= 2 and row + 2 < h and col >= 2 and col + 2 < w:
            # the default window inside the image written out, row by row in the loop's order
            # (the same sum and count)
            for dy in range(5):
                r = row - 2 + dy
                total = ((((total + force[cam, r, col - 2]) + force[cam, r, col - 1]) + force[cam, r, col])
                         + force[cam, r, col + 1]) + force[cam, r, col + 2]
            n = 25.0
        else:
            for dy in range(-radius, radius + 1):
                r = row + dy
                if r < 0 or r >= h:
                    continue
                for dx in range(-radius, radius + 1):
                    c = col + dx
                    if c < 0 or c >= w:
                        continue
                    total += force[cam, r, c]
                    n += 1.0
        if total < -threshold * n:
            phi[cam, row, col] = -1.0


@wp.kernel
def energy_terms(
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    bin_index: wp.array3d(dtype=wp.int32),  # (C, H, W)
    log_p: wp.array3d(dtype=wp.float32),  # (C, 2, NB)
    prior_phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    bg: wp.array3d(dtype=wp.vec2),  # (C, H, W) per-pixel background model terms (see log_p2)
    use_bg: int,
    local: LocalStats,
    nu: float,
    eps: float,
    clip: float,
    shape_lambda: float,
    iteration: int,  # row of ``energy`` to add to
    # outputs
    energy: wp.array2d(dtype=wp.float32),  # (iterations, C), zeroed by the caller
):
    """Energy (4.19) of the current Phi, summed per camera (with the same clipped log ratio
    as :func:`force_map`, and the shape term when on). One thread per (camera, pixel)."""
    cam, row, col = wp.tid()
    p = phi[cam, row, col]
    b = bin_index[cam, row, col]
    lp2 = log_p2(log_p, bg, use_bg, cam, row, col, b)
    ratio = pooled_ratio(log_p[cam, 0, b], lp2, bg, use_bg, local, clip, cam, row, col)
    hp = heaviside(p, eps)
    fx = 0.5 * (clamp_phi(phi, cam, row, col + 1) - clamp_phi(phi, cam, row, col - 1))
    fy = 0.5 * (clamp_phi(phi, cam, row + 1, col) - clamp_phi(phi, cam, row - 1, col))
    grad_h = heaviside_prime(p, eps) * wp.sqrt(fx * fx + fy * fy)
    e = -(hp * ratio + lp2) + nu * grad_h
    if shape_lambda > 0.0:
        e -= wp.clamp(shape_lambda * prior_phi[cam, row, col], -clip, clip) * hp
    wp.atomic_add(energy, iteration, cam, e)


@wp.kernel
def phi_to_mask(
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # outputs
    mask: wp.array3d(dtype=wp.uint8),  # (C, H, W) 255 where Phi > 0, else 0
):
    """The silhouette: Omega_1 = {Phi > 0}. One thread per (camera, row, run of ``run``
    columns)."""
    cam, row, chunk = wp.tid()
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, phi.shape[2])):
        if phi[cam, row, col] > 0.0:
            mask[cam, row, col] = wp.uint8(255)
        else:
            mask[cam, row, col] = wp.uint8(0)


@wp.kernel
def label_changes(
    phi: wp.array3d(dtype=wp.float32),  # (C, H, W)
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # outputs
    labels: wp.array3d(dtype=wp.uint8),  # (C, H, W) labels of the last check, updated in place
    counts: wp.array2d(dtype=wp.int32),  # (C, 2) [changed pixels, contour pixels], zeroed by the caller
):
    """Stopping rule: pixels whose side changed since the last check, and the contour length
    (pixels with a 4-neighbour on the other side) to compare them with. One thread per
    (camera, row, run of ``run`` columns); one atomic add per count and thread."""
    cam, row, chunk = wp.tid()
    h = phi.shape[1]
    w = phi.shape[2]
    changed = int(0)
    edges = int(0)
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, w)):
        inside = phi[cam, row, col] > 0.0
        lab = wp.uint8(0)
        if inside:
            lab = wp.uint8(1)
        if labels[cam, row, col] != lab:
            changed += 1
        labels[cam, row, col] = lab
        edge = bool(False)
        if col + 1 < w:
            if (phi[cam, row, col + 1] > 0.0) != inside:
                edge = True
        if row + 1 < h:
            if (phi[cam, row + 1, col] > 0.0) != inside:
                edge = True
        if edge:
            edges += 1
    if changed > 0:
        wp.atomic_add(counts, cam, 0, changed)
    if edges > 0:
        wp.atomic_add(counts, cam, 1, edges)


# -- per-pixel background model of static cameras (mocap.background) ------------------------
@wp.kernel
def background_stats(
    image: wp.array4d(dtype=wp.uint8),  # (C, H, W, ch) the frame (ch = 3 RGB or 1 grey)
    mean: wp.array4d(dtype=wp.float32),  # (C, H, W, ch) learnt background colour
    count: wp.array3d(dtype=wp.int32),  # (C, H, W) observations of each pixel
    free: wp.array3d(dtype=wp.uint8),  # (C, H, W) 1 = away from the person this frame
    sigma: wp.array(dtype=wp.float32),  # (C,) current noise estimate
    min_count: int,
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # outputs
    sums: wp.array2d(dtype=wp.float32),  # (C, 2) [sum of |residual|, pixels], zeroed by the caller
):
    """Residuals of the learnt pixels seen again this frame: the mean absolute difference
    over the channels between the frame and the learnt colour, clipped at 4 sigma (a pixel
    the person's margin missed counts as a 4-sigma residual, not as its full difference).
    One thread per (camera, row, run of ``run`` columns), adding its run's sums (a pixel a
    thread on the CPU was 9.9 ms a launch for two cameras, mostly threads and atomics)."""
    cam, row, chunk = wp.tid()
    ch = image.shape[3]
    limit = 4.0 * sigma[cam]
    total = float(0.0)
    pixels = float(0.0)
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, count.shape[2])):
        if free[cam, row, col] != wp.uint8(0) and count[cam, row, col] >= min_count:
            r = float(0.0)
            for k in range(ch):
                r += wp.abs(float(image[cam, row, col, k]) - mean[cam, row, col, k])
            total += wp.min(r / float(ch), limit)
            pixels += 1.0
    if pixels > 0.0:
        wp.atomic_add(sums, cam, 0, total)
        wp.atomic_add(sums, cam, 1, pixels)


@wp.kernel
def background_sigma(
    sums: wp.array2d(dtype=wp.float32),  # (C, 2) from background_stats
    min_sigma: float,
    min_pixels: float,  # keep the old estimate below this many learnt pixels
    # in and out
    sigma: wp.array(dtype=wp.float32),  # (C,)
):
    """Camera noise from the mean absolute residual (a Gaussian's is sigma sqrt(2 / pi)).
    One thread per camera."""
    cam = wp.tid()
    n = sums[cam, 1]
    if n >= min_pixels:
        sigma[cam] = wp.max(min_sigma, sums[cam, 0] / n * 1.2533141)


@wp.kernel
def background_update(
    image: wp.array4d(dtype=wp.uint8),  # (C, H, W, ch)
    free: wp.array3d(dtype=wp.uint8),  # (C, H, W) 1 = learn this pixel
    max_count: int,
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # in and out
    mean: wp.array4d(dtype=wp.float32),  # (C, H, W, ch)
    count: wp.array3d(dtype=wp.int32),  # (C, H, W)
):
    """Running mean of each free pixel's colour, weighing a new observation at least
    1 / max_count. One thread per (camera, row, run of ``run`` columns)."""
    cam, row, chunk = wp.tid()
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, free.shape[2])):
        if free[cam, row, col] != wp.uint8(0):
            n = wp.min(count[cam, row, col] + 1, max_count)
            rate = 1.0 / float(n)
            for k in range(image.shape[3]):
                m = mean[cam, row, col, k]
                mean[cam, row, col, k] = m + rate * (float(image[cam, row, col, k]) - m)
            count[cam, row, col] = n


@wp.kernel
def background_terms(
    image: wp.array4d(dtype=wp.uint8),  # (C, H, W, ch)
    mean: wp.array4d(dtype=wp.float32),  # (C, H, W, ch)
    count: wp.array3d(dtype=wp.int32),  # (C, H, W)
    sigma: wp.array(dtype=wp.float32),  # (C,)
    min_count: int,
    log_weight: float,  # log w
    log_rest: float,  # log (1 - w)
    log_bin: float,  # log of a histogram bin's volume, ch log(256 / bins)
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # outputs
    terms: wp.array3d(dtype=wp.vec2),  # (C, H, W) the (x, y) of log_p2
):
    """The per-pixel terms of :func:`log_p2`: x = log(w N(I; B, sigma^2 (1 + 1/n)) |bin|),
    the model's weighted probability of the pixel's colour bin, y = log(1 - w); (-1e4, 0)
    where the pixel is not learnt (the histogram alone). One thread per (camera, row, run
    of ``run`` columns)."""
    cam, row, chunk = wp.tid()
    s = sigma[cam]
    c0 = chunk * run
    ch = image.shape[3]
    # the count's part of the term, made again only when the count changes along the run
    # (the pixels' counts are mostly equal: one logarithm a run, not a pixel)
    last_n = int(-1)
    var = float(1.0)
    head = float(0.0)
    for col in range(c0, wp.min(c0 + run, count.shape[2])):
        n = count[cam, row, col]
        if n < min_count:
            terms[cam, row, col] = wp.vec2(-1.0e4, 0.0)
        else:
            if n != last_n:
                last_n = n
                var = s * s * (1.0 + 1.0 / float(n))
                head = log_weight + log_bin - 0.5 * float(ch) * wp.log(2.0 * PI * var)
            d2 = float(0.0)
            if ch == 3:  # RGB written out: the loop of three was most of a pixel's time on the CPU
                d0 = float(image[cam, row, col, 0]) - mean[cam, row, col, 0]
                d1 = float(image[cam, row, col, 1]) - mean[cam, row, col, 1]
                dd = float(image[cam, row, col, 2]) - mean[cam, row, col, 2]
                d2 = ((d2 + d0 * d0) + d1 * d1) + dd * dd
            else:
                for k in range(ch):
                    d = float(image[cam, row, col, k]) - mean[cam, row, col, k]
                    d2 += d * d
            terms[cam, row, col] = wp.vec2(head - 0.5 * d2 / var, log_rest)


@wp.func
def _clearly_foreground(image: wp.array4d(dtype=wp.uint8), mean: wp.array4d(dtype=wp.float32), s: float, k: float,
                        min_diff: float, shadow_lo: float, shadow_hi: float, shadow_chroma: float, cam: int, row: int,
                        col: int) -> bool:
    """:func:`background_foreground`'s test of a learnt pixel (camera noise ``s``)."""
    ch = image.shape[3]
    diff = float(0.0)
    ib = float(0.0)
    bb = float(0.0)
    if ch == 3:  # RGB written out (the same sums in the same order), as in background_terms
        v0 = float(image[cam, row, col, 0])
        v1 = float(image[cam, row, col, 1])
        v2 = float(image[cam, row, col, 2])
        b0 = mean[cam, row, col, 0]
        b1 = mean[cam, row, col, 1]
        b2 = mean[cam, row, col, 2]
        diff = wp.max(wp.max(wp.max(diff, wp.abs(v0 - b0)), wp.abs(v1 - b1)), wp.abs(v2 - b2))
        ib = ((ib + v0 * b0) + v1 * b1) + v2 * b2
        bb = ((bb + b0 * b0) + b1 * b1) + b2 * b2
    else:
        for c in range(ch):
            v = float(image[cam, row, col, c])
            b = mean[cam, row, col, c]
            diff = wp.max(diff, wp.abs(v - b))
            ib += v * b
            bb += b * b
    if diff <= wp.max(k * s, min_diff):
        return False
    if ch == 3:
        bb = wp.max(bb, 1.0)
        a = ib / bb
        r2 = float(0.0)
        for c in range(3):
            d = float(image[cam, row, col, c]) - a * mean[cam, row, col, c]
            r2 += d * d
        chroma = wp.sqrt(r2) / wp.sqrt(wp.max(a * a * bb, 1.0))
        if a >= shadow_lo and a <= shadow_hi and chroma < shadow_chroma:
            return False
    return True


@wp.kernel
def background_foreground(
    image: wp.array4d(dtype=wp.uint8),  # (C, H, W, ch)
    mean: wp.array4d(dtype=wp.float32),  # (C, H, W, ch)
    count: wp.array3d(dtype=wp.int32),  # (C, H, W)
    sigma: wp.array(dtype=wp.float32),  # (C,)
    min_count: int,
    k: float,  # noise sigmas a foreground pixel differs by
    min_diff: float,  # ... and at least this many grey levels (largest channel difference)
    shadow_lo: float,  # a shadow darkens the background to a in [shadow_lo, shadow_hi]
    shadow_hi: float,
    shadow_chroma: float,  # ... with a chromatic distortion below this (RGB only)
    run: int,  # columns per thread (1 on CUDA; more on the CPU, as in evolve_step)
    # outputs
    fg: wp.array3d(dtype=wp.uint8),  # (C, H, W) 1 = clearly not the background
):
    """The learnt pixels that are clearly not their background and not a shadow cast on it
    (``BackgroundModel.foreground``; ``BackgroundModel.foreground_reference`` is the NumPy
    statement). One thread per (camera, row, run of ``run`` columns)."""
    cam, row, chunk = wp.tid()
    s = sigma[cam]
    c0 = chunk * run
    for col in range(c0, wp.min(c0 + run, count.shape[2])):
        out = wp.uint8(0)
        if count[cam, row, col] >= min_count:
            if _clearly_foreground(image, mean, s, k, min_diff, shadow_lo, shadow_hi, shadow_chroma, cam, row, col):
                out = wp.uint8(1)
        fg[cam, row, col] = out
