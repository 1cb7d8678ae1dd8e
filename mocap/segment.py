"""Level-set silhouette segmentation with region statistics (paper section 4.1, 4.19, 4.20).

Each camera's level set Phi (pixels, > 0 inside the person) starts as the signed distance of
an initial mask (the model projected at the predicted pose, DESIGN section 3 step 3) and
descends the energy (4.19)

    E(Phi, p1, p2) = -sum( H(Phi) log p1 + (1 - H(Phi)) log p2 + nu |grad H(Phi)| )

by explicit steps of (4.20), ``dPhi/dt = H'(Phi) (log p1/p2 + nu div(grad Phi/|grad Phi|))``.
The region densities p1, p2 are re-estimated EM style every ``hist_every`` iterations: every
pixel counts in the histogram of the side of the zero level it is on (hard E-step, weighted
by its distance from the contour, below), the
histograms are smoothed with a Gaussian K_sigma (section 4.1) and normalised with a small
uniform floor (M-step). Phi is reset to a signed distance every ``reinit_every`` iterations by
jump flooding (on the CPU device by SciPy's exact distance transform,
``SegmentConfig.distance``), and only a narrow band around the zero level is evolved
(``SegmentConfig.band``). All kernels are in :mod:`mocap.kernels.levelset`; everything is batched over
cameras in each launch. :meth:`Segmenter.segment` is the NumPy-in, NumPy-out path;
:meth:`Segmenter.bind` returns a :class:`SegmentState` of preallocated device arrays whose
``set_images`` / ``init_from_mask`` / ``run(n)`` launch kernels only (no host reads), so a
tracker can capture them in a CUDA graph.

Colour space and binning. A joint RGB histogram with ``bins = 32`` per channel (32768 bins
per region), smoothed with sigma = 1 bin (8 grey levels): the joint histogram keeps the colour
correlations that tell a shirt from a wall of the same brightness, which a product of
per-channel marginals loses (a red shirt on a green-and-blue background has the same marginals
as a grey one). Measured on the bench scenes (``bench/bench_segment.py``, 4 x 656 x 490), 32
bins beat 16 on 7 of the 8 scene/initialisation pairs and tie (0.945 vs 0.947) on the eighth
(photo background, previous-frame init: mean IoU 0.995 vs 0.987, worst camera 0.980 vs 0.942,
H100, 100 iterations), and 8 bins lose clearly: the ~10^4 foreground pixels fill the
joint histogram sparsely, but the Gaussian smoothing bridges the gaps, while coarse bins merge
the person's colours with similar background ones. RGB rather than a luminance-chroma space:
with a joint histogram any colour transform only re-shapes the bins, and skipping the
conversion keeps the binning a pure integer operation on the camera's bytes. Grey images use a
1-D histogram of ``bins`` levels (the paper's grey-value histograms).

Additions to the paper:
- a shape term ``-sum clamp(lambda Phi_prior, -clip, clip) H(Phi)`` pulling toward the prior
  mask (by default the initial mask, i.e. the prediction): its pull grows by ``shape_lambda``
  nats per pixel of distance from the prior contour, so clutter of the person's colours that
  touches the silhouette is annexed only a few pixels deep, while at the prior contour, where
  the true one is expected, it is ~0;
- the histograms weigh each pixel by ``min(|Phi| / hist_margin, 1)`` (the pixels next to the
  contour are those whose side is in doubt: a dilated initial mask otherwise puts its
  background ring into p1), and p2 is estimated from the background within ``bg_band``
  pixels of the contour (the surroundings that a moving contour competes with);
- the log ratio is clipped to +-``clip`` nats so that one step moves the contour by at most
  ``dt * clip / (pi * eps)`` pixels;
- a stopping rule: every ``check_every`` iterations, stop once at most ``tol`` times the
  contour length of pixels changed side in every camera;
- local region statistics (``local_weight``, by default three quarters of the data force
  where they are known; the tracker's level set, started from the prediction, uses them
  alone): each region's colours in a window of 5 x 5 blocks of 8 px around each block are
  modelled by a Gaussian (mean and covariance, with a variance floor of 16 grey levels^2),
  and log p1/p2 at a pixel is that of the two local Gaussians, interpolated bilinearly
  between block centres. A global histogram gives a colour that the person and the room
  share (a blue shirt, blue mats by the feet; dark trousers, a black treadmill) one ratio
  everywhere; next to any part of the contour the two sides still differ. This is the
  local-statistics extension of the region-based level set (Brox, Rosenhahn and others,
  after the paper); the histograms remain where a window holds too little of one region.
  Pixels within ``local_margin`` (5 px) of the contour weigh less in the windows: a few
  pixels of the wrong side shift a local estimate far more than a global one, and a
  tracker's prediction is a few pixels off (with the histograms' 2 px margin the local
  densities learnt the prediction's errors and the Pose2Sim model lost its legs by frame 3;
  5 and 8 px kept it upright with a foot down in all of frames 0-29, and 8 px took the
  darker edges of a thin limb for background more often: a right-elbow bias of 2.9 against
  2.3 deg on the bundled noisy jumping jacks).
- optionally a per-pixel background model of the static cameras mixed into p2
  (:mod:`mocap.background`, ``segment(..., background=)``): learnt from images of the empty
  scene or, while tracking, from the pixels away from the person. Measured on a lab photo
  behind the rendered subject (frame 6 of the jumping jacks, pixel noise 8, 40 iterations):
  initialised from the previous frame's true mask, IoU 0.956 -> 0.982 with three empty-scene
  images; from the true mask dilated by 10 px at 150 iterations, 0.78 -> 0.935.

Degenerate inputs. An empty or full initial mask raises :class:`SegmentError` in
:meth:`Segmenter.segment` (there is no second region to estimate a density from); on the
device path (:meth:`Segmenter.bind`) such a camera's Phi is the constant +-(H + W), H'(Phi) is
~0 and its mask stays empty (or full). A constant image gives p1 = p2, log p1/p2 = 0, and only
the curvature term acts: the initial mask is smoothed and slowly shrinks. Nothing produces
NaN: every density has the uniform floor and the curvature is clamped to +-1/pixel.

Where it fails on real footage (``docs/segmentation_real.png``, first frames of the pose2sim
lab videos, initialised hand-free from the difference to the median frame,
``tools/segment_real.py``): the evolution keeps what a wrong initialisation put inside when
those colours are then part of p1 and the shape term holds them, so the median-difference
"ghosts" stay segmented (the cabinet door beside the subject in cam01, the railing and chair in
cam03), and the black shorts are lost in cam01 where they were missing from the initial mask
and match the black treadmill; the silhouettes are good where the initial mask was
(cam04 and the body in cam03). The local statistics (``local_weight`` 0.5) hold the start's
margin too (cam02 keeps the mask's 8 px of background; the histograms alone had shrunk it):
a window's densities learn what a rough start got wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from mocap.hostpool import camera_groups, cpu_threads, run_parallel
from mocap.kernels import levelset as K

__all__ = ["SegmentConfig", "SegmentError", "SegmentResult", "SegmentState", "Segmenter"]


class SegmentError(ValueError):
    """Bad input to the segmentation (shapes, dtypes, degenerate masks, bad options)."""


@dataclass(frozen=True, kw_only=True)
class SegmentConfig:
    """Options of the level-set segmentation; lengths in pixels, log densities in nats.

    iterations: maximum number of evolution steps of (4.20) (250: with ``dt`` 0.375 a start
        10 px out needs ~150 steps to shrink onto the person, the rest removes what the
        opened holes leave; the stopping rule ends most runs from a close start sooner).
    nu: curvature weight of (4.19), nats per pixel of contour length. Default 8 with ``dt``
        0.375 (1.5 and 1.0 until 2026-12-20; the defaults below were chosen together, see
        "Defaults of 2026-12-20"): started 10 px outside the person, the contour shrinks
        through a ring of background, and where that is the colour of the clothes (a dark
        treadmill beside dark trousers) the data force is ~0 and a weak length term let the
        contour creep out along the clutter (on the synthetic lab photo, 500-750 px per
        camera outside the start after 150 steps; ~100 at nu = 8). A larger nu also rounds
        off fingers; the tracker, whose start is the prediction, keeps 1.5
        (``TrackerConfig.segment_nu``).
    dt: time step; ``dt * nu / (pi * eps)`` must be <= 0.5 for a stable curvature flow
        (0.375 * 8 / (2 pi) = 0.48).
    eps: width of the regularised Heaviside H, pixels.
    bins: histogram bins per colour channel (joint RGB: bins**3) or grey levels.
    hist_sigma: standard deviation of the Gaussian smoothing of the histograms, bins.
    reinit_every: re-initialise Phi to a signed distance every this many iterations.
    hist_every: re-estimate p1, p2 (EM) every this many iterations.
    shape_lambda: weight of the shape term toward the prior mask (0: off), nats per pixel of
        signed distance from the prior contour.
    tol: stop when at most tol * contour length pixels changed side over ``check_every``
        iterations in every camera (0: run all iterations).
    check_every: iterations between two checks of the stopping rule.
    clip: bound on |log p1/p2|, nats.
    floor: fraction of the uniform density mixed into p1, p2 (keeps log p finite).
    hist_margin: a pixel's histogram weight ramps from 0 at the contour to 1 at this
        distance, pixels (0: every pixel weighs 1).
    bg_band: p2 is estimated from background pixels within this distance of the contour,
        pixels (0: the whole background).
    hole_threshold: before each re-initialisation, open a hole in the foreground wherever
        the mean force over a window is below -hole_threshold nats (0: off; see
        ``mocap.kernels.levelset.nucleate_holes``).
        Default 0.5 nat (with ``nu`` 8; see "Defaults of 2026-12-20" below; 1 nat before,
        2 until the morning of 2026-12-20): from a mask dilated by 10 px the gaps the
        dilation closed (between an arm and the trunk, between the legs) open at 1 nat and
        mostly stay shut at 2; the scenes of ``bench/bench_segment.py`` (Warp CPU, frames
        1-2, IoU 2 -> 1 nat): dilated start, lab photo 0.940 -> 0.947, lab photo + noise
        0.964 -> 0.969, ``mocap synth`` noise background 0.946 -> 0.974, ``mocap synth`` lab
        photo 0.913 -> 0.928, texture 0.995 -> 0.999; previous-frame start within 0.001 on
        every scene (worst camera-frame of the lab photo 0.966 -> 0.960). The tracker keeps
        2 (``TrackerConfig.segment_hole_threshold``). Below 0.5 holes also open in the dark
        trousers of a close start (0.4: the synthetic lab photo's previous-frame start 0.971
        -> 0.959, frames 1-2), above it the dilated start loses (0.6: 0.951 -> 0.949, 0.75:
        0.947).
    hole_radius: ... the window's radius, pixels.
    local_weight: share of the local region statistics in the data force, in [0, 1] (0: the
        histograms alone; default 0.75, 0.5 until 2026-12-20). Each region's colours are
        also modelled by a Gaussian in a window around each block of pixels
        (``local_block`` pixels square; the window is 2 ``local_radius`` + 1 blocks wide),
        and the force is the log-linear pool ``(1 - local_weight) log p1/p2 + local_weight
        log q1/q2`` of the histograms' and these
        local densities' ratios (each clipped): a person's colour that the room has somewhere
        (a blue shirt, blue mats by the feet) is told apart by what lies next to it.
    local_block: ... side of a block, pixels.
    local_radius: ... the window's radius, blocks.
    local_reg: ... variance added to each local covariance's diagonal, grey levels^2 (image
        noise and the colours a window has not seen).
    local_min_weight: ... a region with less (weighted) pixels in the window has no local
        density there (the histograms alone).
    local_background: mix the per-pixel background model into the local q2 as into the
        histograms' p2, in the cameras where the model has learnt images of the empty scene
        (``BackgroundModel.empty_scene``). A model learnt only from the tracked frames (the
        tracker's ``background_from_frames``, ``background_learn``) may hold what of the
        subject stood still; near the contour, where the local densities decide, it is left
        out (on the Pose2Sim footage mixing it in let the feet drift up: 16 and 22 of 30 frames
        with a foot down against 30 and 30, frames 0-29 and 40-69).
    local_margin: ... a pixel's weight in the local statistics ramps from 0 at the contour
        to 1 at this distance, pixels (as ``hist_margin``; 0: every pixel weighs 1). A window
        sees few pixels, so those whose side is in doubt would shift its estimate: where a
        tracker's prediction is a few pixels off, a small margin lets the local densities
        learn the error and hold it.
    narrow_band: evolve only the pixels that could reach the zero level before the next
        re-initialisation (:attr:`band`); the others keep their distance. Same masks,
        a fraction of the work (the band is a few per cent of an image).
    distance: how Phi is reset to a signed distance: "jfa" (jump flooding on the device,
        graph-capturable), "edt" (CPU device only: the nearest contour pixel by SciPy's
        exact Euclidean distance transform, then the distance to its sub-pixel zero
        crossing; several times faster than jump flooding on the Warp CPU backend), or
        "auto" (edt on the CPU, jfa on CUDA).
    cuda_graph: on CUDA, capture the launches of the iterations between two checks of the
        stopping rule (with the check) as a graph, once for each state they start from,
        and replay it (:meth:`SegmentState.run`); False: eager launches.

    Defaults of 2026-12-20 (``nu`` 1.5 -> 8, ``dt`` 1.0 -> 0.375, ``hole_threshold`` 1 -> 0.5,
    ``local_weight`` 0.5 -> 0.75, ``iterations`` 150 -> 250). IoU with the true mask, mean
    (worst camera-frame), Warp CPU, the scenes of ``bench/bench_segment.py``, drawn figures
    frames 1-8, ``mocap synth`` frames 1-5, old -> new:

    ==========================  ======================  ======================
    scene                       previous-frame start    start dilated by 10 px
    ==========================  ======================  ======================
    texture                     0.999 -> 0.993 (0.963)  0.999 -> 0.994
    texture + noise 12          0.997 -> 0.992 (0.960)  0.998 -> 0.996
    lab photo                   0.997 -> 0.993 (0.948)  0.958 -> 0.966
    lab photo + noise 12        0.991 -> 0.984 (0.942)  0.968 -> 0.972
    synth, noise background     0.994 -> 0.989 (0.977)  0.975 -> 0.976
    synth, lab photo            0.969 -> 0.977 (0.962)  0.927 -> 0.956
    ==========================  ======================  ======================

    The synthetic lab photo failed both starts before (0.969 < 0.97 from the previous frame,
    0.927 < 0.95 dilated); the drawn figures' previous-frame starts lose a little (a larger
    ``nu`` rounds off their thin stripes and hands). Neither change alone passes: ``nu`` 8
    alone 0.942 on the synthetic lab photo (dilated, frame 1), with holes at 0.5 nat 0.949,
    with ``local_weight`` 0.75 0.955. Tried and left: an edge-weighted length term
    (geodesic active contours, ``g = 1 / (1 + |grad I|^2 / k^2)``, k 5-40): 0.923-0.941, the
    treadmill's own texture edges lowered the cost of the leaks it was to stop; statistics
    that ignore pixels outside the prior mask: no change (the leaks are not learnt from,
    they are where the two regions' colours agree).
    """

    iterations: int = 250
    nu: float = 8.0
    dt: float = 0.375
    eps: float = 2.0
    bins: int = 32
    hist_sigma: float = 1.0
    reinit_every: int = 10
    hist_every: int = 10
    shape_lambda: float = 0.05
    tol: float = 0.01
    check_every: int = 10
    clip: float = 4.0
    floor: float = 0.01
    hist_margin: float = 8.0
    bg_band: float = 50.0
    hole_threshold: float = 0.5
    hole_radius: int = 2
    local_weight: float = 0.75
    local_block: int = 8
    local_radius: int = 2
    local_reg: float = 16.0
    local_min_weight: float = 32.0
    local_margin: float = 5.0
    local_background: bool = True
    narrow_band: bool = True
    distance: str = "auto"
    cuda_graph: bool = True

    @property
    def band(self) -> float:
        """Half-width of the narrow band, pixels (0: off). Per step the zero level moves at
        most dt * H'(0) * max|force| = dt (clip + nu + [clip of the shape term]) / (pi eps)
        pixels (the curvature is clamped to 1/pixel); the band holds ``reinit_every`` such
        steps plus 2 pixels for the curvature stencil. A pixel outside it changes by less
        than dt * H'(band) * max|force| per step, far too little to change sign, and its
        distance is recomputed at the next re-initialisation anyway."""
        if not self.narrow_band:
            return 0.0
        fmax = self.clip + self.nu + (self.clip if self.shape_lambda > 0.0 else 0.0)
        return float(self.reinit_every * self.dt * fmax / (math.pi * self.eps) + 2.0)

    def __post_init__(self):
        ints = ("iterations", "reinit_every", "hist_every", "check_every")
        for name in ints:
            if int(getattr(self, name)) < 1:
                raise SegmentError(f"SegmentConfig.{name} = {getattr(self, name)}; it must be >= 1")
        for name in ("dt", "eps", "clip"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise SegmentError(f"SegmentConfig.{name} = {v}; it must be a finite number > 0")
        if not 0.0 <= float(self.local_weight) <= 1.0:
            raise SegmentError(f"SegmentConfig.local_weight = {self.local_weight}; it must lie in [0, 1]")
        if int(self.local_block) < 1 or int(self.local_radius) < 0:
            raise SegmentError(f"SegmentConfig.local_block = {self.local_block}, local_radius = "
                               f"{self.local_radius}; they must be >= 1 and >= 0")
        for name in ("local_reg", "local_min_weight"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise SegmentError(f"SegmentConfig.{name} = {v}; it must be a finite number > 0")
        if int(self.hole_radius) < 0:
            raise SegmentError(f"SegmentConfig.hole_radius = {self.hole_radius}; it must be >= 0")
        for name in ("nu", "hist_sigma", "shape_lambda", "tol", "hist_margin", "bg_band", "hole_threshold",
                     "local_margin"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0.0):
                raise SegmentError(f"SegmentConfig.{name} = {v}; it must be a finite number >= 0")
        if not 0.0 < self.floor < 1.0:
            raise SegmentError(f"SegmentConfig.floor = {self.floor}; it must lie in (0, 1)")
        if self.distance not in ("auto", "jfa", "edt"):
            raise SegmentError(f"SegmentConfig.distance = {self.distance!r}; use 'auto', 'jfa' or 'edt'")
        if not 2 <= int(self.bins) <= 256:
            raise SegmentError(f"SegmentConfig.bins = {self.bins}; use 2..64 for colour, 2..256 for grey")
        diffusion = self.dt * self.nu / (math.pi * self.eps)
        if diffusion > 0.5:
            raise SegmentError(
                f"dt * nu / (pi * eps) = {diffusion:.3g} > 0.5: the curvature flow of (4.20) is unstable; "
                "lower dt or nu, or raise eps"
            )


@dataclass
class SegmentResult:
    """Output of :meth:`Segmenter.segment`.

    masks: (C, H, W) uint8, 255 inside the silhouette (Phi > 0), 0 outside.
    phi: (C, H, W) float32, the final level set, pixels (None when not asked for:
        ``segment(..., phi=False)``).
    energy: (iterations, C) float32, energy (4.19) after each iteration; None unless
        ``extended_output=True``.
    iterations: number of iterations run (the stopping rule may end before the maximum).
    converged: True when the stopping rule ended the evolution.
    """

    masks: np.ndarray
    phi: np.ndarray | None
    energy: np.ndarray | None
    iterations: int
    converged: bool


def _gaussian_taps(sigma: float) -> np.ndarray:
    radius = int(math.ceil(3.0 * sigma))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return (w / w.sum()).astype(np.float32)


# mask_to_sign's value of each mask byte (the CPU device's table)
_SIGN_OF_BYTE = np.where(np.arange(256) != 0, 1.0, -1.0).astype(np.float32)


def contour_seeds(phi: np.ndarray):
    """``levelset.jfa_seed`` in NumPy, at the contour's pixels only (the CPU device's
    signed distance): for each pixel with a 4-neighbour on the other side (inside = Phi > 0;
    a NaN is outside), the sub-pixel zero crossing, from the same float32 operations in the
    same order as the kernel (the first of equal crossings, the left and upper neighbour
    before the right and lower). ``phi``: (C, H, W) float32. Returns (cams, rows, cols,
    seeds (K, 2) float32 (row, col)) of the pixels with a seed, in C order; the kernel's
    other pixels hold NO_SEED."""
    phi = np.asarray(phi, np.float32)
    inside = phi > 0.0
    # every pixel with a seed, and the neighbour it crosses to, lies in the box of the rows and
    # columns where two neighbours differ: the rest runs on that box (a pair never straddles
    # its edge, so the neighbours read are the same pixels)
    _, H, W = phi.shape
    across = np.not_equal(inside[:, :-1, :], inside[:, 1:, :])  # row r against row r + 1
    along = np.not_equal(inside[:, :, :-1], inside[:, :, 1:])  # column c against column c + 1
    rows, cols = np.zeros(H, bool), np.zeros(W, bool)
    r, c = across.any(axis=(0, 2)), along.any(axis=(0, 1))
    rows[:-1] |= r
    rows[1:] |= r
    rows |= along.any(axis=(0, 2))
    cols[:-1] |= c
    cols[1:] |= c
    cols |= across.any(axis=(0, 1))
    rows, cols = np.flatnonzero(rows), np.flatnonzero(cols)
    if rows.size == 0:
        none = np.zeros(0, np.int64)
        return none, none, none, np.zeros((0, 2), np.float32)
    y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    return _contour_seeds_box(phi[:, y0:y1, x0:x1], inside[:, y0:y1, x0:x1], y0, x0)


def _contour_seeds_box(phi: np.ndarray, inside: np.ndarray, y0: int, x0: int):
    """:func:`contour_seeds` on a box of the image (first row ``y0``, column ``x0``) that
    holds every crossing pair; rows, columns and seeds in the image's coordinates."""
    C, H, W = phi.shape
    right = np.zeros(phi.shape, bool)  # the right neighbour on the other side
    np.not_equal(inside[:, :, :-1], inside[:, :, 1:], out=right[:, :, :-1])
    down = np.zeros(phi.shape, bool)
    np.not_equal(inside[:, :-1, :], inside[:, 1:, :], out=down[:, :-1, :])
    left = np.zeros(phi.shape, bool)
    left[:, :, 1:] = right[:, :, :-1]
    up = np.zeros(phi.shape, bool)
    up[:, 1:, :] = down[:, :-1, :]
    cam, row, col = np.nonzero(left | right | up | down)
    p = phi[cam, row, col]
    two = np.float32(2.0)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    tx = np.full(p.shape, two, np.float32)
    ty = np.full(p.shape, two, np.float32)
    sx = np.zeros(p.shape, np.float32)
    sy = np.zeros(p.shape, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for d, crosses_x, crosses_y in ((-1, left, up), (1, right, down)):
            m = crosses_x[cam, row, col]
            q = phi[cam, row, np.clip(col + d, 0, W - 1)]
            t = p / (p - q)
            take = m & (t < tx)
            tx = np.where(take, t, tx)
            sx = np.where(take, np.float32(d), sx)
            m = crosses_y[cam, row, col]
            q = phi[cam, np.clip(row + d, 0, H - 1), col]
            t = p / (p - q)
            take = m & (t < ty)
            ty = np.where(take, t, ty)
            sy = np.where(take, np.float32(d), sy)
        both = (sx != zero) & (sy != zero)
        ix = one / tx
        iy = one / ty
        den = ix * ix + iy * iy
        near = (tx < np.float32(1.0e-6)) | (ty < np.float32(1.0e-6))
        off_r = np.where(both, np.where(near, zero, sy * iy / den), np.where(sy != zero, sy * ty, zero))
        off_c = np.where(both, np.where(near, zero, sx * ix / den), np.where(sx != zero, sx * tx, zero))
    found = (sx != zero) | (sy != zero)
    row, col = row + y0, col + x0
    seeds = np.stack([row.astype(np.float32) + off_r, col.astype(np.float32) + off_c], axis=-1)[found]
    return cam[found], row[found], col[found], seeds


class SegmentState:
    """Preallocated device buffers of a segmentation of C cameras of H x W pixels.

    Made by :meth:`Segmenter.bind`. Its methods only launch kernels and copy on the device
    (no host reads), so a tracker can capture ``set_images``/``init_from_mask``/``run`` in a
    CUDA graph (``wp.ScopedCapture``). Fields (all on ``device``):

    image: (C, H, W, 3) or (C, H, W) uint8, the current images.
    bin_index: (C, H, W) int32, histogram bin of each pixel.
    phi: (C, H, W) float32, the level set, pixels (> 0 inside).
    prior_phi: (C, H, W) float32, signed distance of the shape prior mask, pixels.
    log_p: (C, 2, NB) float32, log p1 (region 0) and log p2 (region 1) per bin.
    mask: (C, H, W) uint8, 255 where Phi > 0; written at the end of :meth:`run`.
    energy: (config.iterations, C) float32, filled by ``run(..., record_energy=True)``.
    counts: (C, 2) int32, [changed pixels, contour pixels] of the last :meth:`check_launch`.
    """

    def __init__(self, config: SegmentConfig, cameras: int, height: int, width: int, channels: int, device):
        if cameras < 1 or height < 2 or width < 2:
            raise SegmentError(f"need at least 1 camera of 2 x 2 pixels, got C={cameras}, H={height}, W={width}")
        if channels not in (1, 3):
            raise SegmentError(f"channels = {channels}; images must be grey (1) or RGB (3)")
        if channels == 3 and config.bins > 64:
            raise SegmentError(f"bins = {config.bins} per channel is too many for a joint RGB histogram; use <= 64")
        self.config = config
        self.device = wp.get_device(device)
        self.shape = (cameras, height, width)
        method = config.distance
        if method == "auto":
            method = "edt" if self.device.is_cpu else "jfa"
        if method == "edt" and not self.device.is_cpu:
            raise SegmentError("SegmentConfig.distance = 'edt' needs the CPU device (it works on host "
                               "memory); use 'jfa' or 'auto' on CUDA")
        self.distance = method
        self.band = config.band
        # the two heaviest passes run a row segment per thread on the CPU backend, where a
        # thread costs tens of nanoseconds; one pixel per thread on CUDA
        self._run = 1 if self.device.is_cuda else 32
        self._run_dim = (cameras, height, (width + self._run - 1) // self._run)
        self.channels = channels
        self.n_bins = config.bins**3 if channels == 3 else config.bins
        C, H, W = self.shape
        dev = self.device
        img_shape = (C, H, W, 3) if channels == 3 else (C, H, W)
        self.image = wp.zeros(img_shape, dtype=wp.uint8, device=dev)
        self.bin_index = wp.zeros(self.shape, dtype=wp.int32, device=dev)
        self.phi = wp.zeros(self.shape, dtype=wp.float32, device=dev)
        self._phi_tmp = wp.zeros(self.shape, dtype=wp.float32, device=dev)
        # the data part of the force (levelset.force_map) at the pixels the steps and the hole
        # opening read; made again on first use after anything it depends on changed
        self._force = wp.zeros(self.shape, dtype=wp.float32, device=dev)
        self._force_stale = True
        self.prior_phi = wp.zeros(self.shape, dtype=wp.float32, device=dev)
        self._seed = (wp.zeros(self.shape, dtype=wp.vec2, device=dev), wp.zeros(self.shape, dtype=wp.vec2, device=dev))
        self._hist = (
            wp.zeros((C, 2, self.n_bins), dtype=wp.float32, device=dev),
            wp.zeros((C, 2, self.n_bins), dtype=wp.float32, device=dev),
        )
        self._total = wp.zeros((C, 2), dtype=wp.float32, device=dev)
        self.log_p = wp.zeros((C, 2, self.n_bins), dtype=wp.float32, device=dev)
        self.mask = wp.zeros(self.shape, dtype=wp.uint8, device=dev)
        self._labels = wp.zeros(self.shape, dtype=wp.uint8, device=dev)
        self.counts = wp.zeros((C, 2), dtype=wp.int32, device=dev)
        self._inside_buf = None  # the CPU device's scratch of _write_mask and check_launch
        self._edge_buf = None
        self.bg = wp.zeros(self.shape, dtype=wp.vec2, device=dev)
        self.use_background = 0
        self.colour = wp.zeros(self.shape, dtype=wp.vec3, device=dev)
        blk = int(config.local_block)
        self._grid_blocks = (C, (H + blk - 1) // blk, (W + blk - 1) // blk)
        gb = self._grid_blocks
        self._local_stats = wp.zeros(gb + (20,), dtype=wp.float32, device=dev)
        self.local = K.LocalStats()
        self.local.colour = self.colour
        self.local.mean = wp.zeros(gb + (2,), dtype=wp.vec3, device=dev)
        self.local.inv = wp.zeros(gb + (2,), dtype=wp.mat33, device=dev)
        self.local.norm = wp.full(gb + (2,), float(K.NO_LOCAL), dtype=wp.float32, device=dev)
        self.local.block = blk
        self.local.weight = float(config.local_weight)
        self.local.background = wp.zeros(C, dtype=wp.int32, device=dev)  # see Segmenter.segment
        # a bin's volume in the local densities' units, with their -3/2 log 2 pi; grey: the
        # first channel's bin, less the two zero channels' N(0; 0, reg) factors
        width = math.log(256.0 / config.bins)
        self.local.log_bin = -1.5 * math.log(2.0 * math.pi) + (
            3.0 * width if channels == 3 else width + math.log(2.0 * math.pi * config.local_reg))
        self.energy = wp.zeros((config.iterations, C), dtype=wp.float32, device=dev)
        self._taps = None
        if config.hist_sigma > 0.0:
            self._taps = wp.array(_gaussian_taps(config.hist_sigma), dtype=wp.float32, device=dev)
        # separable blur: (bins along the axis, stride of that axis in the flat bin index)
        b = config.bins
        self._blur_axes = [(b, b * b), (b, b), (b, 1)] if channels == 3 else [(b, 1)]
        self._grid = None  # pixel coordinates of the host distance transform, made on first use
        self._box_views = {}  # views of the buffers on the steps' box (_band_box)
        self._jfa_steps = []
        step = 1 << max(0, int(math.ceil(math.log2(max(H, W)))) - 1)
        while step >= 1:
            self._jfa_steps.append(step)
            step //= 2
        self._jfa_steps.append(1)  # JFA+1: one extra unit pass repairs most jump-flooding misses
        self.iteration = 0  # iterations since init_from_mask (host counter: a fixed schedule)
        # CUDA graphs of run() by the state they start from, and the schedule's period
        self._graphs = {}
        self._period = math.lcm(int(config.hist_every), int(config.reinit_every))

    # -- inputs --------------------------------------------------------------------------
    def set_images(self, images: wp.array):
        """Copy new images ((C, H, W, 3) or (C, H, W) uint8 Warp array) and bin them."""
        if tuple(images.shape) != tuple(self.image.shape) or images.dtype != wp.uint8:
            raise SegmentError(
                f"images of shape {tuple(images.shape)} and dtype {images.dtype}; this state was bound "
                f"for {tuple(self.image.shape)} uint8"
            )
        wp.copy(self.image, images)
        self._force_stale = True
        kernel = K.image_bins_rgb if self.channels == 3 else K.image_bins_grey
        wp.launch(kernel, dim=self._run_dim, inputs=[self.image, self.config.bins, self._run],
                  outputs=[self.bin_index, self.colour], device=self.device)

    def _mask_to_sign(self, mask: wp.array, phi: wp.array):
        """``levelset.mask_to_sign``: +1 where ``mask`` is nonzero, else -1 (the CPU device by
        a table of the 256 values in NumPy over the host memory: 0.6 against the kernel's
        1.7 ms for two 656 x 490 images)."""
        if self.device.is_cpu:
            np.take(_SIGN_OF_BYTE, mask.numpy(), out=phi.numpy(), mode="clip")
            return
        wp.launch(K.mask_to_sign, dim=self._run_dim, inputs=[mask, self._run], outputs=[phi], device=self.device)

    def init_from_mask(self, mask: wp.array):
        """Phi = signed distance of ``mask`` ((C, H, W) uint8, nonzero = inside); the mask is
        also the shape prior until :meth:`set_prior`. Resets the iteration counter."""
        self._check_mask(mask)
        self._mask_to_sign(mask, self.phi)
        self.reinitialise()
        wp.copy(self.prior_phi, self.phi)
        self._write_mask()
        self.check_launch()  # the labels the first check compares with
        self.energy.zero_()
        self.iteration = 0

    def set_background(self, terms: wp.array | None):
        """Mix a per-pixel background model into p2 (``terms``: (C, H, W) vec2 Warp array, as
        :meth:`mocap.background.BackgroundModel.terms` computes them), or back to the
        histograms alone (None)."""
        self._force_stale = True
        if terms is None:
            self.use_background = 0
            return
        if tuple(terms.shape) != self.shape or terms.dtype != wp.vec2:
            raise SegmentError(f"background terms of shape {tuple(terms.shape)} and dtype {terms.dtype}; "
                               f"expected {self.shape} vec2")
        wp.copy(self.bg, terms)
        self.use_background = 1

    def set_prior(self, mask: wp.array):
        """Shape prior of the shape term: the signed distance of ``mask`` ((C, H, W) uint8)."""
        self._check_mask(mask)
        self._force_stale = True
        self._mask_to_sign(mask, self.prior_phi)
        self._signed_distance(self.prior_phi)

    def _check_mask(self, mask):
        if tuple(mask.shape) != self.shape or mask.dtype != wp.uint8:
            raise SegmentError(f"mask of shape {tuple(mask.shape)} and dtype {mask.dtype}; expected {self.shape} uint8")

    # -- stages --------------------------------------------------------------------------
    def _signed_distance(self, phi: wp.array):
        C, H, W = self.shape
        if self.distance == "edt":
            self._signed_distance_host(phi)
            return
        wp.launch(K.jfa_seed, dim=self._run_dim, inputs=[phi, self._run], outputs=[self._seed[0]],
                  device=self.device)
        src = 0
        for step in self._jfa_steps:
            wp.launch(K.jfa_pass, dim=self._run_dim, inputs=[self._seed[src], step, self._run],
                      outputs=[self._seed[1 - src]], device=self.device)
            src = 1 - src
        # in place: each thread reads only its own pixel of phi
        wp.launch(K.jfa_finish, dim=self.shape, inputs=[phi, self._seed[src], float(H + W)], outputs=[phi],
                  device=self.device)

    def _signed_distance_host(self, phi: wp.array):
        """The CPU variant of the jump flooding: the same sub-pixel seeds (``jfa_seed``'s, made
        by :func:`contour_seeds` at the contour's pixels only); each
        pixel takes the seed of its nearest seed pixel, found by SciPy's exact Euclidean
        distance transform (``return_indices``), or near the contour the nearest of those of
        its 3 x 3 neighbours, and Phi becomes the distance to that seed,
        signed, capped at H + W. Only the box of the contour grown by the distance up to
        which Phi is used unsaturated (2 bg_band, clip / shape_lambda, 2 band, >= 64 px) is
        computed; beyond it Phi = +-(H + W). On the CPU device Warp arrays are host memory,
        so this reads and writes them in place."""
        import cv2
        from scipy import ndimage

        C, H, W = self.shape
        cap = float(H + W)
        p = phi.numpy()  # a view of the device (host) memory
        cams, seed_rows, seed_cols, seeds = contour_seeds(p)
        starts = np.searchsorted(cams, np.arange(C + 1))
        if self._grid is None:
            self._grid = np.mgrid[:H, :W].astype(np.float32)
            self._box5 = np.ones((5, 5), np.uint8)
            # the 3 x 3 neighbours in the order the unit pass tries them: the pixel itself first
            self._steps3 = [(0, 0)] + [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
            self._steps3_yx = tuple(np.array([s[k] for s in self._steps3])[:, None] for k in (0, 1))
        rows, cols = self._grid
        cfg = self.config
        # beyond this distance from the contour every use of Phi is saturated: H'(Phi) ~ 0,
        # histogram weight 1, outside bg_band, shape pull clamped at clip
        reach = max(64.0, 2.0 * cfg.bg_band, cfg.clip / cfg.shape_lambda if cfg.shape_lambda > 0 else 0.0,
                    2.0 * self.band)
        R = int(math.ceil(reach))
        for c in range(C):
            sy, sx, sd = (a[starts[c]:starts[c + 1]] for a in (seed_rows, seed_cols, seeds))
            if sy.size == 0:
                p[c] = np.where(p[c] > 0.0, cap, -cap)
                continue
            # work in the box of the contour grown by R; outside it Phi = +-cap
            y0, y1 = max(int(sy.min()) - R, 0), min(int(sy.max()) + R + 1, H)
            x0, x1 = max(int(sx.min()) - R, 0), min(int(sx.max()) + R + 1, W)
            h, w = y1 - y0, x1 - x0
            at = (sy - y0) * w + (sx - x0)  # the seed pixels, flat in the box
            valid = np.zeros(h * w, bool)
            valid[at] = True
            valid = valid.reshape(h, w)
            iy, ix = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
            # the nearest seed pixel's seed, gathered by flat index from the box's seeds
            flat = np.empty((h * w, 2), np.float32)
            flat[at] = sd
            near = np.take(flat, iy * w + ix, axis=0)
            # next to the contour the nearest seed pixel need not hold the nearest sub-pixel
            # crossing (a pixel is its own nearest seed pixel): also try the seeds of the 8
            # neighbours there, as the unit pass of the jump flooding does; the first of the
            # nearest wins, the pixel's own seed before its neighbours' (argmin's first minimum)
            ry, rx = np.nonzero(cv2.dilate(valid.view(np.uint8), self._box5))
            here = np.stack([ry + y0, rx + x0], axis=-1).astype(np.float32)
            near2 = near.reshape(h * w, 2)
            dy, dx = self._steps3_yx
            at3 = np.clip(ry + dy, 0, h - 1) * w + np.clip(rx + dx, 0, w - 1)  # (9, ring): one gather
            cand = np.take(near2, at3, axis=0)
            diff = cand - here
            # the squared distance as dy^2 + dx^2 in float32 (a sum over the last axis is the
            # same two-term sum, but many times slower)
            k = np.argmin(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1], axis=0)
            n_ring = k.size
            near2[ry * w + rx] = np.take(cand.reshape(-1, 2), k * n_ring + np.arange(n_ring), axis=0)
            d = np.minimum(np.hypot(near[..., 0] - rows[y0:y1, x0:x1], near[..., 1] - cols[y0:y1, x0:x1]), cap)
            inside = p[c] > 0.0
            p[c] = np.where(inside, cap, -cap)
            p[c, y0:y1, x0:x1] = np.where(inside[y0:y1, x0:x1], d, -d)

    def reinitialise(self):
        """Reset Phi to the signed distance of its zero level (``SegmentConfig.distance``)."""
        self._signed_distance(self.phi)
        self._force_stale = True  # the narrow band moved

    def _data_force(self) -> wp.array:
        """The data part of the force (:func:`levelset.force_map`) at every pixel a step or
        the hole opening reads before the next re-estimation or re-initialisation: made on
        first use after either (or a new image, prior or background model), then reused."""
        if self._force_stale:
            cfg = self.config
            # the band's pixels are the only ones the steps change; without a band, all
            level = -self.band if self.band > 0.0 else -3.0e38
            radius = int(max(cfg.hole_radius, 0))
            box = self._near_box(level, radius)
            # every pixel with Phi >= level until the next re-estimation or re-initialisation
            # (the steps change the band's pixels only): the inside ones among them
            self._force_box = box
            if box[1] > box[0]:
                y0, y1, x0, x1 = box
                wp.launch(K.force_map, dim=(self.shape[0], y1 - y0, (x1 - x0 + self._run - 1) // self._run),
                          inputs=[self.bin_index, self.log_p, self.prior_phi, self.bg, self.use_background, self.local,
                                  cfg.clip, cfg.shape_lambda, self.phi, level, radius, self._run, y0, x0],
                          outputs=[self._force], device=self.device)
            self._force_stale = False
        return self._force

    def _near_box(self, level: float, radius: int):
        """The rows and columns :func:`levelset.force_map` maps, as (y0, y1, x0, x1) with x0 a
        multiple of the run: on the CPU device the box of every camera's pixels with
        Phi >= ``level``, grown by ``radius`` (no run outside it has such a pixel near; an
        empty box when none has); on CUDA (a graph replays the launch) the whole image."""
        C, H, W = self.shape
        if not self.device.is_cpu:
            return (0, H, 0, W)
        near = self.phi.numpy() >= level
        rows = np.flatnonzero(near.any(axis=(0, 2)))
        if rows.size == 0:
            return (0, 0, 0, 0)
        cols = np.flatnonzero(near.any(axis=(0, 1)))
        x0 = max(int(cols[0]) - radius, 0) // self._run * self._run
        return (max(int(rows[0]) - radius, 0), min(int(rows[-1]) + radius + 1, H), x0,
                min(int(cols[-1]) + radius + 1, W))

    def open_holes(self):
        """Open holes where the data say background (``SegmentConfig.hole_threshold``)."""
        cfg = self.config
        if cfg.hole_threshold <= 0.0:
            return
        force = self._data_force()
        y0, y1, x0, x1 = self._force_box  # holds every pixel with Phi > 0 (_data_force)
        if y1 > y0 and x1 > x0:
            wp.launch(K.nucleate_holes, dim=(self.shape[0], y1 - y0, (x1 - x0 + self._run - 1) // self._run),
                      inputs=[force, cfg.hole_threshold, int(cfg.hole_radius), self._run, y0, x0, x1],
                      outputs=[self.phi], device=self.device)
        self._force_stale = True  # Phi changed outside the band

    def update_histograms(self):
        """EM re-estimation of log p1, log p2 from the current regions (section 4.1)."""
        C = self.shape[0]
        nb = self.n_bins
        h_cur, h_other = self._hist
        h_cur.zero_()
        cfg = self.config
        self._force_stale = True
        # the pixels of weight > 0: on the CPU those of Phi >= -bg_band (region_weight)
        _, H, W = self.shape
        y0, y1, x0, x1 = self._near_box(-cfg.bg_band, 0) if cfg.bg_band > 0.0 else (0, H, 0, W)
        if y1 > y0 and x1 > x0:
            wp.launch(K.hist_accumulate, dim=(C, y1 - y0, (x1 - x0 + self._run - 1) // self._run),
                      inputs=[self.bin_index, self.phi, cfg.hist_margin, cfg.bg_band, self._run, y0, x0, x1],
                      outputs=[h_cur], device=self.device)
        if self._taps is not None:
            radius = (self._taps.shape[0] - 1) // 2
            for bins, stride in self._blur_axes:
                if self.device.is_cpu:  # a line of bins per thread (the same sums)
                    wp.launch(K.hist_blur_lines, dim=(C, 2, nb // bins),
                              inputs=[h_cur, self._taps, radius, bins, stride], outputs=[h_other], device=self.device)
                else:
                    wp.launch(K.hist_blur, dim=(C, 2, nb), inputs=[h_cur, self._taps, radius, bins, stride],
                              outputs=[h_other], device=self.device)
                h_cur, h_other = h_other, h_cur
        self._total.zero_()
        chunk = 256
        wp.launch(K.hist_total, dim=(C, 2, (nb + chunk - 1) // chunk), inputs=[h_cur, chunk], outputs=[self._total],
                  device=self.device)
        run = 1 if self.device.is_cuda else 64  # bins a thread
        wp.launch(K.hist_log_density, dim=(C, 2, (nb + run - 1) // run),
                  inputs=[h_cur, self._total, self.config.floor, run], outputs=[self.log_p], device=self.device)
        if self.local.weight > 0.0:
            wp.launch(K.local_accumulate, dim=self._grid_blocks,
                      inputs=[self.colour, self.phi, float(cfg.local_margin), cfg.bg_band, self.local.block,
                              wp.vec4i(y0, y1, x0, x1)],
                      outputs=[self._local_stats], device=self.device)
            blk = self.local.block
            blocks = (y0 // blk, (y1 - 1) // blk + 1, x0 // blk, (x1 - 1) // blk + 1) if y1 > y0 and x1 > x0 \
                else (0, 0, 0, 0)
            wp.launch(K.local_density, dim=self._grid_blocks + (2,),
                      inputs=[self._local_stats, int(cfg.local_radius), float(cfg.local_reg),
                              float(cfg.local_min_weight), wp.vec4i(*blocks)],
                      outputs=[self.local.mean, self.local.inv, self.local.norm], device=self.device)

    def step(self, box=None):
        """One step of (4.20) (Phi -> Phi), without the schedule of :meth:`run`. ``box``:
        the step's pixels from :meth:`_band_box` (None: every pixel)."""
        cfg = self.config
        force = self._data_force()
        if box is None:
            wp.launch(K.evolve_step, dim=self._run_dim,
                      inputs=[self.phi, force, cfg.dt, cfg.nu, cfg.eps, self.band, self._run],
                      outputs=[self._phi_tmp], device=self.device)
        elif box[1] > box[0] and box[3] > box[2]:
            y0, y1, x0, x1 = box
            view = self._box_views
            for a in (self.phi, self._phi_tmp, force):
                if id(a) not in view:
                    view[id(a)] = a[:, y0:y1, x0:x1]
            wp.launch(K.evolve_step, dim=(self.shape[0], y1 - y0, (x1 - x0 + self._run - 1) // self._run),
                      inputs=[view[id(self.phi)], view[id(force)], cfg.dt, cfg.nu, cfg.eps, self.band, self._run],
                      outputs=[view[id(self._phi_tmp)]], device=self.device)
        self.phi, self._phi_tmp = self._phi_tmp, self.phi

    def _band_box(self):
        """The pixels the steps until the next re-initialisation (or hole opening) can
        change, on the CPU device: the rows and columns of every camera's pixels with
        |Phi| <= band, grown by one pixel, as (y0, y1, x0, x1); None for every pixel (CUDA,
        whose steps are graph replays, or no narrow band).

        A step copies a pixel with |Phi| > band unchanged, so such a pixel stays one until Phi
        is reset, and the band only shrinks. With both buffers made equal here (one copy),
        a step over the box leaves every pixel outside it as it is in both, and the
        evolution is the same, bit for bit, at a fraction of the pixels (the person's box
        with the band around it). The pixel ring grown around the band's pixels keeps their
        stencils inside the box's views, whose borders (clamped as the image's) are then
        only those of the image or pixels that are copied."""
        self._box_views = {}
        if not self.device.is_cpu or self.band <= 0.0:
            return None
        wp.copy(self._phi_tmp, self.phi)
        active = ~(np.abs(self.phi.numpy()) > self.band)  # NaN steps, as in evolve_step
        rows = np.flatnonzero(active.any(axis=(0, 2)))
        if rows.size == 0:
            return (0, 0, 0, 0)
        cols = np.flatnonzero(active.any(axis=(0, 1)))
        C, H, W = self.shape
        return (max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, H), max(int(cols[0]) - 1, 0),
                min(int(cols[-1]) + 2, W))

    def record_energy(self, row: int):
        cfg = self.config
        wp.launch(
            K.energy_terms,
            dim=self.shape,
            inputs=[self.phi, self.bin_index, self.log_p, self.prior_phi, self.bg, self.use_background, self.local,
                    cfg.nu, cfg.eps, cfg.clip, cfg.shape_lambda, row],
            outputs=[self.energy],
            device=self.device,
        )

    def run(self, n_iterations: int, *, record_energy: bool = False, check: bool = False):
        """Run a fixed number of iterations (no host reads; graph-capturable), then write
        :attr:`mask`. Histograms are re-estimated at iterations 0, hist_every, ... and Phi
        re-initialised after every reinit_every-th iteration, counted from init_from_mask.
        With ``record_energy`` the energy after iteration i goes to ``energy[i]`` (rows past
        ``config.iterations`` are not recorded); with ``check`` :meth:`check_launch` follows.

        On CUDA (``config.cuda_graph``, no energy recorded) the call's launches are captured
        as a graph the first time they start from a given state (the iteration within the
        re-estimation and re-initialisation periods, whether the data force is stale, the
        background mix, Phi's buffer) and replayed after: a call is then one launch. Inside
        a caller's capture the launches go into that graph."""
        graph = self.device.is_cuda and self.config.cuda_graph and not record_energy
        if graph and not self.device.is_capturing:
            key = (int(n_iterations), self.iteration % self._period, self._force_stale, self.use_background,
                   self.phi.ptr, bool(check))
            entry = self._graphs.get(key)
            if entry is None:
                # the capture records the launches and leaves the host state where they end
                with wp.ScopedCapture(device=self.device) as cap:
                    self._run_launches(int(n_iterations), False, check)
                entry = self._graphs[key] = (cap.graph, self._force_stale)
            else:
                self.iteration += int(n_iterations)
                self._force_stale = entry[1]
            wp.capture_launch(entry[0])
            return
        self._run_launches(int(n_iterations), record_energy, check)

    def _run_launches(self, n_iterations: int, record_energy: bool, check: bool):
        cfg = self.config
        start_buffer = self.phi
        box = False  # the steps' box (_band_box), made before the first step after a reset
        for _ in range(n_iterations):
            it = self.iteration
            if it % cfg.hist_every == 0:
                self.update_histograms()
            if box is False:
                box = self._band_box()
            self.step(box)
            if (it + 1) % cfg.reinit_every == 0:
                self.open_holes()
                self.reinitialise()
                box = False
            if record_energy and it < cfg.iterations:
                self.record_energy(it)
            self.iteration += 1
        if self.phi is not start_buffer:
            # keep Phi in the same buffer across calls so captured graphs and later calls agree
            wp.copy(self._phi_tmp, self.phi)
            self.phi, self._phi_tmp = self._phi_tmp, self.phi
        self._write_mask()
        if check:
            self.check_launch()

    def _write_mask(self):
        if self.device.is_cpu:
            # the CPU device: NumPy over the host memory, ~16x faster than the kernel's
            # ~3 ns a pixel here (bench/NOTES.md section 47); the same values
            inside = self._inside()
            np.multiply(inside, np.uint8(255), out=self.mask.numpy())
            return
        wp.launch(K.phi_to_mask, dim=self._run_dim, inputs=[self.phi, self._run], outputs=[self.mask],
                  device=self.device)

    def _inside(self) -> np.ndarray:
        """The CPU device: Phi > 0 (a NaN is outside) as a (C, H, W) bool scratch array."""
        if self._inside_buf is None:
            self._inside_buf = np.zeros(self.shape, bool)
        np.greater(self.phi.numpy(), 0.0, out=self._inside_buf)
        return self._inside_buf

    def check_launch(self):
        """Count the pixels that changed side since the last check, and the contour length,
        into :attr:`counts` (device only; the CPU device counts with NumPy what
        ``levelset.label_changes`` counts, ~4x faster there)."""
        if self.device.is_cpu:
            inside = self._inside()
            labels = self._labels.numpy()
            lab = inside.view(np.uint8)
            counts = self.counts.numpy()
            counts[:, 0] = np.count_nonzero(labels != lab, axis=(1, 2))
            labels[:] = lab
            if self._edge_buf is None:
                self._edge_buf = np.zeros(self.shape, bool)
            edge = self._edge_buf
            edge[:, :, -1] = False
            np.not_equal(inside[:, :, 1:], inside[:, :, :-1], out=edge[:, :, :-1])
            edge[:, :-1, :] |= inside[:, 1:, :] != inside[:, :-1, :]
            counts[:, 1] = np.count_nonzero(edge, axis=(1, 2))
            return
        self.counts.zero_()
        wp.launch(K.label_changes, dim=self._run_dim, inputs=[self.phi, self._run],
                  outputs=[self._labels, self.counts], device=self.device)


def count_mask_pixels(masks: np.ndarray) -> np.ndarray:
    """(C,) nonzero pixels of each of the (C, H, W) ``masks`` (uint8 by OpenCV's count: a
    tenth of NumPy's sum of a boolean copy, which the tracker's frame made several times a
    segmentation on the card's host; bench/NOTES.md section 57)."""
    import cv2

    if masks.dtype == np.uint8 and masks.ndim == 3 and len(masks) and masks[0].flags.c_contiguous:
        return np.array([cv2.countNonZero(m) for m in masks], np.int64)
    return np.count_nonzero(masks.reshape(len(masks), -1), axis=1)


class Segmenter:
    """Level-set segmentation of C same-size camera images at once (section 4.1).

    ``Segmenter(config=None, device="cpu", threads=None)``; :meth:`segment` takes NumPy
    images and masks and returns a :class:`SegmentResult`; :meth:`bind` returns a
    :class:`SegmentState` for a tracker that keeps everything on the device. ``threads``
    (CPU device only; default: the cores this process may use): the cameras are split into
    that many groups evolved side by side (the same masks as one group).
    """

    def __init__(self, config: SegmentConfig | None = None, device: str = "cpu", threads: int | None = None):
        if config is not None and not isinstance(config, SegmentConfig):
            raise SegmentError(f"config must be a SegmentConfig, got {type(config).__name__}")
        self.config = config if config is not None else SegmentConfig()
        self.device = wp.get_device(device)
        if threads is None:
            threads = cpu_threads()
        if int(threads) < 1:
            raise SegmentError(f"threads = {threads}; give at least 1")
        self.threads = int(threads)
        self._states: dict[tuple, SegmentState] = {}

    def bind(self, cameras: int, height: int, width: int, *, channels: int = 3) -> SegmentState:
        """Preallocated device state for C cameras of H x W pixels, ``channels`` 3 (RGB) or 1."""
        return SegmentState(self.config, int(cameras), int(height), int(width), int(channels), self.device)

    def segment(self, images, init_masks, *, prior_masks=None, background=None, background_terms=None,
                extended_output: bool = False, phi: bool = True) -> SegmentResult:
        """Segment ``images`` ((C, H, W, 3) RGB or (C, H, W) grey, uint8; NumPy, or a Warp
        array on the segmenter's device, used without a copy to the host) starting from
        ``init_masks`` ((C, H, W), nonzero = person). ``prior_masks`` (same shape) is the
        shape prior of the shape term; by default the initial masks. ``background``: a
        :class:`mocap.background.BackgroundModel` of these cameras mixed into p2 where it
        has learnt the background (None: the histograms alone); ``background_terms``: its
        :meth:`~mocap.background.BackgroundModel.terms` of these images at this config's
        bins when already made (a tracker's rounds segment one frame's images again).
        ``phi``: also return the
        final level set (False: ``SegmentResult.phi`` is None, one read-back less; a
        tracker needs only the masks). Cameras of different sizes must be padded to one
        size by the caller."""
        on_device = None  # a Warp array of this segmenter's device is used without a copy
        if isinstance(images, wp.array):
            if images.device != self.device:
                raise SegmentError(f"images on {images.device}, segmenter on {self.device}; pass NumPy images or "
                                   "a Warp array on the segmenter's device")
            if images.dtype != wp.uint8:
                raise SegmentError(f"images have dtype {images.dtype}; convert to uint8 (0..255)")
            on_device = images
        else:
            images = np.asarray(images)
            if images.dtype != np.uint8:
                raise SegmentError(f"images have dtype {images.dtype}; convert to uint8 (0..255)")
        dims = tuple(images.shape)
        if len(dims) == 4 and dims[-1] == 3:
            channels = 3
        elif len(dims) == 3:
            channels = 1
        else:
            raise SegmentError(f"images of shape {dims}; expected (C, H, W, 3) RGB or (C, H, W) grey")
        shape = dims[:3]
        init = self._as_mask(init_masks, shape, "init_masks")
        fg = count_mask_pixels(init)
        for cam, n in enumerate(fg):
            if n == 0 or n == shape[1] * shape[2]:
                what = "empty" if n == 0 else "full"
                raise SegmentError(
                    f"init mask of camera {cam} is {what}: there is no second region to estimate a density from; "
                    "give a mask with both person and background pixels (e.g. a box around the person)"
                )
        dev = self.device
        cfg = self.config
        C = shape[0]
        groups = self._groups(C)
        states = []
        for g, (c0, c1) in enumerate(groups):
            key = (c1 - c0, *shape[1:], channels, g)
            if key not in self._states:
                self._states[key] = self.bind(c1 - c0, *shape[1:], channels=channels)
            states.append(self._states[key])
        full = on_device if on_device is not None else wp.array(np.ascontiguousarray(images), dtype=wp.uint8, device=dev)
        prior = None
        if prior_masks is not None:
            prior = self._as_mask(prior_masks, shape, "prior_masks")
        terms = None
        if background is not None:
            if tuple(background.shape) != tuple(shape) or background.channels != channels:
                raise SegmentError(f"background model of {background.shape} x {background.channels} channels for "
                                   f"images of {tuple(shape)} x {channels}")
            if background.device != dev:
                raise SegmentError(f"background model on {background.device}, segmenter on {dev}; make the "
                                   "model on the segmenter's device")
            terms = background.terms(full, cfg.bins) if background_terms is None else background_terms
        mix = np.zeros(C, np.int32)
        if cfg.local_background and background is not None:
            mix[:] = background.empty_scene

        def start(state, c0, c1):
            state.set_images(full[c0:c1])
            state.init_from_mask(wp.array(init[c0:c1], dtype=wp.uint8, device=dev))
            if prior is not None:
                state.set_prior(wp.array(prior[c0:c1], dtype=wp.uint8, device=dev))
            state.set_background(None if terms is None else terms[c0:c1])
            state.local.background.assign(wp.array(mix[c0:c1], dtype=wp.int32, device=dev))

        # the groups' states are independent: on the CPU their set-up (the initial signed
        # distances above all, host work that releases the interpreter lock) runs side by
        # side like their iterations
        run_parallel([lambda st=st, g=g: start(st, *g) for g, st in zip(groups, states)])
        done = 0
        converged = False
        while done < cfg.iterations:
            n = min(cfg.check_every, cfg.iterations - done)
            self._run_all(states, n, extended_output, cfg.tol > 0.0)
            done += n
            if cfg.tol > 0.0:
                # every camera's level set is independent of the others'; only this rule sees
                # them all, so camera groups stop together and give what one state gives
                counts = np.concatenate([state.counts.numpy() for state in states])
                if np.all(counts[:, 0] <= cfg.tol * np.maximum(counts[:, 1], 1)):
                    converged = True
                    break
        energy = None
        if extended_output:
            energy = np.concatenate([st.energy.numpy()[:done] for st in states], axis=1)
        return SegmentResult(
            masks=np.concatenate([st.mask.numpy() for st in states]),  # (a copy, also of one state)
            phi=np.concatenate([st.phi.numpy() for st in states]) if phi else None,
            energy=energy,
            iterations=done,
            converged=converged,
        )

    def _groups(self, cameras: int) -> list:
        """Camera ranges [(c0, c1)] that :meth:`segment` evolves as separate states: one on
        CUDA (the device runs all cameras' pixels in one launch); on the CPU device, where a
        Warp launch runs on one core, one per core (``threads``, at most one per camera), each
        group's launches in its own host thread (a launch releases the interpreter lock)."""
        return camera_groups(self.device, cameras, self.threads)

    def _run_all(self, states, n: int, record_energy: bool, check: bool = False):
        run_parallel([lambda st=st: st.run(n, record_energy=record_energy, check=check) for st in states])

    @staticmethod
    def _as_mask(mask, shape, name) -> np.ndarray:
        m = np.asarray(mask)
        if m.shape != tuple(shape):
            raise SegmentError(f"{name} has shape {m.shape}; expected {tuple(shape)} (C, H, W) like the images")
        if m.dtype == np.bool_ or np.issubdtype(m.dtype, np.number):
            # a new contiguous bool array's bytes are 0 / 1: one pass, no second copy
            return np.not_equal(m, 0).view(np.uint8)
        raise SegmentError(f"{name} has dtype {m.dtype}; give a boolean or numeric mask")
