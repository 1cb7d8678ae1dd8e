"""Host-to-device copies into fixed device arrays, without a device allocation per copy.

``fixed.assign(wp.array(host, device=cuda))`` allocates a device temporary and copies from
pageable memory (a staged copy that returns only when done) at every call. The tracker makes
such copies several times a frame (the masks, 1.3 MB at 4 x 656 x 490; the poses; the camera
weights). :class:`HostUploads` keeps one pinned host buffer per destination instead: the host
array is written into it and copied to the destination asynchronously on the device's stream;
the buffer is written again only once that copy is done (an event). On the CPU device the host
array is written straight into the destination's memory.
"""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["HostUploads"]


class HostUploads:
    """Copies of NumPy arrays into Warp arrays through reused pinned buffers (CUDA)."""

    def __init__(self):
        self._stage = {}  # destination pointer -> [pinned host array, event of its last copy]

    def copy(self, dst: wp.array, src) -> None:
        """Copy ``src`` (anything NumPy broadcasts to ``dst.numpy()``'s shape, cast to its
        dtype) into the contiguous array ``dst``. Launch order is kept: the copy runs on
        ``dst``'s device's current stream, after the work already queued there."""
        if not dst.is_contiguous:
            raise ValueError("HostUploads copies into contiguous arrays only")
        dev = dst.device
        if not dev.is_cuda:
            dst.numpy()[...] = src  # the CPU device's memory is the host's
            return
        entry = self._stage.get(dst.ptr)
        if entry is None or entry[0].shape != dst.shape or entry[0].dtype != dst.dtype:
            entry = self._stage[dst.ptr] = [wp.empty(dst.shape, dtype=dst.dtype, device="cpu", pinned=True), None]
        stage, done = entry
        if done is not None:
            wp.synchronize_event(done)  # its previous copy has left the buffer
        stage.numpy()[...] = src
        wp.copy(dst, stage)
        entry[1] = wp.get_stream(dev).record_event()
