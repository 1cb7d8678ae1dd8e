"""HostUploads: copies into fixed device arrays through reused buffers."""

import numpy as np
import pytest
import warp as wp

from mocap.staging import HostUploads


def test_uploads_land_and_reuse_their_buffer(device, rng):
    up = HostUploads()
    masks = wp.zeros((1, 2, 5, 7), dtype=wp.uint8, device=device)
    rot = wp.zeros(3, dtype=wp.mat33, device=device)
    for _ in range(3):  # the second and third copies reuse the first's buffer
        m = (rng.random((1, 2, 5, 7)) > 0.5).astype(np.uint8) * 255
        R = rng.normal(size=(3, 3, 3))
        up.copy(masks, m)
        up.copy(rot, R)  # float64 cast to the destination's float32
        np.testing.assert_array_equal(masks.numpy(), m)
        np.testing.assert_allclose(rot.numpy(), R.astype(np.float32))
    up.copy(masks, 0)  # a scalar broadcasts
    assert not masks.numpy().any()


def test_uploads_refuse_a_strided_destination(device):
    a = wp.zeros((4, 4), dtype=wp.float32, device=device)
    with pytest.raises(ValueError, match="contiguous"):
        HostUploads().copy(a[:, 1], np.ones(4))
