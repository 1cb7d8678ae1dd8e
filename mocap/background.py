"""A per-pixel background model of static cameras, learnt while tracking.

The region statistics of the level set (section 4.1) describe the background by one colour
histogram per camera: where the person wears a colour that also occurs in the room (a blue
shirt in front of blue mats, dark trousers in front of a black treadmill) log p1/p2 is ~0
and the contour goes astray. A lab's cameras do not move, so the background behind each
pixel is the same in every frame and can be learnt: every pixel that is clearly away from
the person in a tracked frame (outside the union of the segmented and the model's
silhouettes, grown by ``margin_px``) updates a running mean of its colour. Where the model
has seen a pixel ``min_count`` times, the level set's background density p2 becomes the
mixture

    p2(x) = w N(I(x); B(x), sigma^2 (1 + 1/n(x))) |bin| + (1 - w) p2_hist(I(x))

(``w`` = ``weight``, ``|bin|`` the volume of a histogram bin, so that both parts are
probabilities of the pixel's colour bin; the 1/n(x) term is the uncertainty of a mean of
n(x) observations): a pixel that looks like its own background is background even when its
colour also occurs on the person, and one that does not falls back to the histogram. The
camera noise ``sigma`` is estimated per camera from the residuals of the learnt pixels seen
again (their mean absolute residual, each clipped at 4 sigma, times sqrt(pi / 2)). Pixels the person never leaves (a subject
standing still) are never learnt and keep the histogram alone, so the model cannot turn a
still person into background, unlike a temporal median of the frames.

The same model takes images of the empty scene (:meth:`BackgroundModel.add_empty`), which
many labs record before a session. The model lives on a Warp device (kernels in
:mod:`mocap.kernels.levelset`); only the person's margin is grown on the host (OpenCV).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import warp as wp

from mocap.hostpool import ViewCache, camera_groups, run_parallel
from mocap.kernels import levelset as K

__all__ = ["BackgroundModel", "BackgroundError"]


class BackgroundError(ValueError):
    """Images or masks that do not fit the background model."""


class BackgroundModel:
    """Running per-pixel background colours of C static cameras of H x W pixels.

    Args:
        cameras, height, width: the image layout; ``channels`` 3 (RGB) or 1 (grey).
        margin_px: pixels around the person's silhouettes that are not learnt (the model's
            pose and the segmentation may be off by a few pixels).
        min_count: observations of a pixel before its background colour is used.
        max_count: the running mean weighs a new observation at least 1 / max_count, so the
            model follows slow changes of light.
        weight: mixture weight ``w`` of the per-pixel model in p2 (0 < w < 1). A pixel that
            does not look like its background has p2 = (1 - w) p2_hist, i.e. log(1 - w)
            nats more foreground (2.3 at 0.9): a shadow the empty scene did not have leans
            towards the person by that much. Measured with three empty-scene images (and
            learning from the frames, before the level set opened holes), lab photo
            behind the subject, full_body with level-set segmentation, 20 frames:
            jumping jacks 4.28 mm (elbow RMS 4.07 / 3.18 deg) at w = 0.5, 2.30 mm (1.91 /
            1.12) at 0.9; walking with arm swing 6.79 mm (4.87 / 5.45) and 5.34 mm (2.76 /
            2.98).
        min_sigma: lower bound of the estimated camera noise, grey levels.
        device: Warp device of the model's arrays (that of the segmenter it feeds).

    Fields (Warp arrays on ``device``): ``mean`` (C, H, W, channels) float32, ``count``
    (C, H, W) int32, ``sigma_device`` (C,) float32.
    """

    def __init__(self, cameras: int, height: int, width: int, channels: int = 3, *, margin_px: float = 15.0,
                 min_count: int = 3, max_count: int = 30, weight: float = 0.9, min_sigma: float = 3.0,
                 device="cpu"):
        if channels not in (1, 3):
            raise BackgroundError(f"channels = {channels}; images must be grey (1) or RGB (3)")
        if not 0.0 < weight < 1.0:
            raise BackgroundError(f"weight = {weight}; it must lie in (0, 1)")
        if int(min_count) < 1 or int(max_count) < int(min_count):
            raise BackgroundError(f"min_count = {min_count}, max_count = {max_count}; need 1 <= min_count <= max_count")
        self.shape = (int(cameras), int(height), int(width))
        self.channels = int(channels)
        self.margin_px = float(margin_px)
        self.min_count = int(min_count)
        self.max_count = int(max_count)
        self.weight = float(weight)
        self.min_sigma = float(min_sigma)
        self.device = wp.get_device(device)
        C, H, W = self.shape
        dev = self.device
        self.mean = wp.zeros((C, H, W, self.channels), dtype=wp.float32, device=dev)
        self.count = wp.zeros(self.shape, dtype=wp.int32, device=dev)
        self.sigma_device = wp.full(C, 8.0, dtype=wp.float32, device=dev)  # until estimated
        self._sums = wp.zeros((C, 2), dtype=wp.float32, device=dev)
        self._terms = wp.zeros(self.shape, dtype=wp.vec2, device=dev)
        self._image = wp.zeros((C, H, W, self.channels), dtype=wp.uint8, device=dev)
        self._free = wp.zeros(self.shape, dtype=wp.uint8, device=dev)
        self._updates = 0  # no pixel can reach min_count before that many updates (no device read)
        self._fg = None  # (C, H, W) uint8 output of foreground(), made on first use
        # (C,) bool: the camera has learnt images of the empty scene (add_empty); a model learnt
        # only from the tracked frames may hold a subject who stood still
        self.empty_scene = np.zeros(C, bool)
        self._groups = camera_groups(dev, C)  # one on CUDA, one per core on the CPU
        self._slices = ViewCache()  # the groups' sliced views, made once

    def _launch(self, kernel, inputs, outputs) -> None:
        """``kernel``, whose every array argument leads with the camera axis and whose
        cameras are independent: one launch on CUDA, a group of cameras per core on the CPU
        device (views sliced along that axis, the same results bit for bit;
        :mod:`mocap.hostpool`). A thread per (camera, row, run of columns), the run's length
        as the last input (32 columns on the CPU, where a thread costs tens of nanoseconds,
        1 on CUDA)."""
        C, H, W = self.shape
        run = 1 if self.device.is_cuda else 32
        inputs = list(inputs) + [run]

        def group(c0, c1):
            def cams(a):
                return self._slices(a, c0, c1) if isinstance(a, wp.array) else a

            dim = (c1 - c0, H, (W + run - 1) // run)
            wp.launch(kernel, dim=dim, inputs=[cams(a) for a in inputs],
                      outputs=[cams(a) for a in outputs], device=self.device)

        run_parallel([lambda g=g: group(*g) for g in self._groups])

    # -- inputs --------------------------------------------------------------------------
    def _upload(self, images) -> wp.array:
        """The frame as a (C, H, W, channels) uint8 device array: a Warp array of the
        segmenter's as a view, a NumPy one copied into the model's buffer."""
        C, H, W = self.shape
        want = (C, H, W, 3) if self.channels == 3 else (C, H, W)
        if isinstance(images, wp.array):
            shape = tuple(images.shape)
            if shape != want or images.dtype != wp.uint8:
                raise BackgroundError(f"images of shape {shape} ({images.dtype}); this background model holds {want} uint8")
            return images.reshape((C, H, W, self.channels))
        a = np.asarray(images)
        if a.shape != want:
            raise BackgroundError(f"images of shape {a.shape}; this background model holds {want}")
        if a.dtype != np.uint8:
            raise BackgroundError(f"images have dtype {a.dtype}; give uint8 (0..255)")
        self._image.assign(wp.array(np.ascontiguousarray(a).reshape(C, H, W, self.channels), dtype=wp.uint8,
                                    device=self.device))
        return self._image

    @property
    def learnt(self) -> np.ndarray:
        """(C, H, W) bool: pixels whose background colour is used (reads the device)."""
        return self.count.numpy() >= self.min_count

    @property
    def sigma(self) -> np.ndarray:
        """(C,) estimated camera noise, grey levels (reads the device)."""
        return self.sigma_device.numpy().copy()

    def reset(self, cameras) -> None:
        """Forget what was learnt for the cameras (indices) ``cameras``."""
        idx = [int(c) for c in cameras]
        count = self.count.numpy()
        count[idx] = 0
        sigma = self.sigma_device.numpy()
        sigma[idx] = 8.0
        self.count.assign(wp.array(count, dtype=wp.int32, device=self.device))
        self.sigma_device.assign(wp.array(sigma, dtype=wp.float32, device=self.device))
        self.empty_scene[idx] = False

    def update(self, images, person=None, *, margin: bool = True) -> None:
        """Learn from ``images`` ((C, H, W, 3) or (C, H, W) uint8, NumPy or Warp) every pixel
        farther than ``margin_px`` from ``person`` ((C, H, W) NumPy, nonzero = the person's
        silhouettes; None: the whole image is background, as in :meth:`add_empty`);
        ``margin=False``: every pixel outside ``person`` (a mask of what must not learn)."""
        img = self._upload(images)
        C, H, W = self.shape
        if person is None:
            free = np.ones(self.shape, np.uint8)
        else:
            p = np.asarray(person) != 0
            if p.shape != self.shape:
                raise BackgroundError(f"person masks of shape {p.shape}; expected {self.shape}")
            if margin:
                p = self.grown(p)
            free = (~p).astype(np.uint8)
        self._free.assign(wp.array(free, dtype=wp.uint8, device=self.device))
        dev = self.device
        # camera noise from the residuals of the pixels learnt before this frame
        self._sums.zero_()
        self._launch(K.background_stats, [img, self.mean, self.count, self._free, self.sigma_device, self.min_count],
                     [self._sums])
        wp.launch(K.background_sigma, dim=C, inputs=[self._sums, self.min_sigma, 500.0],
                  outputs=[self.sigma_device], device=dev)
        self._launch(K.background_update, [img, self._free, self.max_count], [self.mean, self.count])
        self._updates += 1

    def grown(self, person) -> np.ndarray:
        """``person`` ((N, H, W), nonzero = the person) grown by ``margin_px``: the pixels
        :meth:`update` does not learn (for some of the cameras only, e.g. one batch slot's)."""
        r = max(int(math.ceil(self.margin_px)), 0)
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        return np.stack([cv2.dilate((np.asarray(m) != 0).astype(np.uint8), k) > 0 for m in person])

    def foreground(self, images, *, k: float = 4.0, min_diff: float = 25.0,
                   shadow: tuple = (0.45, 0.95), shadow_chroma: float = 0.1) -> np.ndarray:
        """(C, H, W) bool, on the host: the learnt pixels of ``images`` that are clearly not
        their background, i.e. whose colour is more than ``k`` camera-noise sigmas and
        ``min_diff`` grey levels (the largest channel difference) from it, and that are not
        a shadow cast on it. A shadow darkens the background without changing its hue:
        its colour is ``a B`` with ``a`` in ``shadow`` and a chromatic distortion
        ``|I - a B| / |a B|`` below ``shadow_chroma`` (the brightness-distortion test of
        classic background subtraction; RGB only). Pixels not learnt are False (unknown).
        Computed on the model's device (kernel ``background_foreground``; one read-back of a
        byte per pixel); :meth:`foreground_reference` is the same in NumPy. On the host it
        took 0.12 s per call on the 2-core CPU and 0.22 s on the CUDA machine's, two calls
        a tracked frame (bench/NOTES.md section 16)."""
        img = self._upload(images)
        if self._fg is None:
            self._fg = wp.zeros(self.shape, dtype=wp.uint8, device=self.device)
        self._launch(K.background_foreground,
                     [img, self.mean, self.count, self.sigma_device, self.min_count, float(k), float(min_diff),
                      float(shadow[0]), float(shadow[1]), float(shadow_chroma)], [self._fg])
        return self._fg.numpy() != 0

    def foreground_reference(self, images, *, k: float = 4.0, min_diff: float = 25.0,
                             shadow: tuple = (0.45, 0.95), shadow_chroma: float = 0.1) -> np.ndarray:
        """NumPy statement of :meth:`foreground` (the tests compare the two)."""
        img = np.asarray(images)
        C, H, W = self.shape
        want = (C, H, W, 3) if self.channels == 3 else (C, H, W)
        if img.shape != want:
            raise BackgroundError(f"images of shape {img.shape}; this background model holds {want}")
        B, learnt, sig = self.mean.numpy(), self.learnt, self.sigma[:, None, None]
        I = img.reshape(C, H, W, self.channels).astype(np.float32)
        diff = np.abs(I - B).max(axis=-1)
        fg = learnt & (diff > np.maximum(k * sig, min_diff))
        if self.channels == 3:
            bb = np.maximum((B * B).sum(-1), 1.0)
            a = (I * B).sum(-1) / bb
            chroma = np.linalg.norm(I - a[..., None] * B, axis=-1) / np.sqrt(np.maximum(a * a * bb, 1.0))
            fg &= ~((a >= shadow[0]) & (a <= shadow[1]) & (chroma < shadow_chroma))
        return fg

    def add_empty(self, images) -> None:
        """Learn from images of the empty scene (no person in view)."""
        self.update(images, None)
        self.empty_scene[:] = True

    def terms(self, images, bins: int) -> wp.array | None:
        """(C, H, W) vec2 Warp array of the per-pixel terms of the level set's p2 for
        ``images`` with ``bins`` histogram bins per channel
        (``mocap.kernels.levelset.log_p2``): the log of ``w`` times the model's probability
        of the pixel's colour bin, and log(1 - w); (-1e4, 0) where the pixel is not learnt.
        None until ``min_count`` updates have been made (no pixel can be learnt before).
        The array is the model's own buffer, overwritten by the next call."""
        if self._updates < self.min_count:
            return None
        img = self._upload(images)
        log_bin = self.channels * math.log(256.0 / float(bins))
        self._launch(K.background_terms,
                     [img, self.mean, self.count, self.sigma_device, self.min_count, math.log(self.weight),
                      math.log(1.0 - self.weight), log_bin], [self._terms])
        return self._terms
