"""Motion and result files: BVH (read and write); TRC, MOT and CSV writers live beside it, and
the reader of other systems' 3D keypoints (``mocap.io.keypoints``)."""

from __future__ import annotations

from mocap.io.bvh import BVHError, BVHMotion, euler_to_matrix, matrix_to_euler, read_bvh, write_bvh

__all__ = ["BVHError", "BVHMotion", "read_bvh", "write_bvh", "euler_to_matrix", "matrix_to_euler"]
