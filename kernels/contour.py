"""Silhouette boundaries: the model's 3D rim (paper 3.1.5) and image-contour pixels.

A boundary pixel is a foreground pixel (mask != 0) with at least one background 4-neighbour;
pixels outside the image count as background, so every contour is closed.

Boundary pixels are written into fixed-capacity buffers (cap per camera) in row-major order
with a device-side count, in three launches and without a host round trip:

1. ``count_boundary_rows`` — one thread per (batch, camera, row): boundary pixels per row.
2. ``scan_boundary_rows`` — one thread per (batch, camera): exclusive prefix sum over the rows,
   the total, and a stride ``s = ceil(total / cap)`` (1 when everything fits). The kept pixels
   are those whose row-major rank r has r % s == 0, at slot r / s: a uniform subsample of the
   contour instead of an arbitrary truncation; ``count = ceil(total / s) <= cap``.
3. ``write_boundary`` (image silhouettes: pixel positions) or ``write_rim`` (model silhouette:
   pixel positions, the 3D surface point, its node and segment) — one thread per
   (batch, camera, row), walking its row from its prefix offset.

Row-major order makes the result deterministic (the same on CPU, CUDA and the NumPy
reference). Pixel positions are (u, v) = (col, row), the pixel centre in ``Camera``'s
convention.

The rim point of a pixel is the barycentric blend of the posed vertices of the face seen there
(DESIGN section 2), not its snapped node; its segment is ``vertex_segment`` of the pixel's node
(the face vertex nearest to that point), so a face that straddles two segments is split where
its nodes are.
"""

import warp as wp


@wp.func
def is_boundary(mask: wp.array4d(dtype=wp.uint8), batch: int, cam: int, row: int, col: int) -> bool:
    if mask[batch, cam, row, col] == wp.uint8(0):
        return False
    height = mask.shape[2]
    width = mask.shape[3]
    if row == 0 or col == 0 or row == height - 1 or col == width - 1:
        return True
    if mask[batch, cam, row - 1, col] == wp.uint8(0):
        return True
    if mask[batch, cam, row + 1, col] == wp.uint8(0):
        return True
    if mask[batch, cam, row, col - 1] == wp.uint8(0):
        return True
    if mask[batch, cam, row, col + 1] == wp.uint8(0):
        return True
    return False


@wp.kernel
def count_boundary_rows(
    mask: wp.array4d(dtype=wp.uint8),  # (B, C, H, W) foreground where != 0
    # outputs
    row_count: wp.array3d(dtype=wp.int32),  # (B, C, H) boundary pixels per row
):
    """One thread per (batch, camera, row)."""
    batch, cam, row = wp.tid()
    n = int(0)
    for col in range(mask.shape[3]):
        if is_boundary(mask, batch, cam, row, col):
            n += 1
    row_count[batch, cam, row] = n


@wp.kernel
def scan_boundary_rows(
    row_count: wp.array3d(dtype=wp.int32),  # (B, C, H)
    capacity: int,  # slots per camera in the output buffer
    # outputs
    row_offset: wp.array3d(dtype=wp.int32),  # (B, C, H) exclusive prefix sum of row_count
    total: wp.array2d(dtype=wp.int32),  # (B, C) boundary pixels in the whole image
    stride: wp.array2d(dtype=wp.int32),  # (B, C) keep every stride-th pixel
    count: wp.array2d(dtype=wp.int32),  # (B, C) pixels written, <= capacity
):
    """One thread per (batch, camera); a serial scan over the H rows."""
    batch, cam = wp.tid()
    acc = int(0)
    for row in range(row_count.shape[2]):
        row_offset[batch, cam, row] = acc
        acc += row_count[batch, cam, row]
    s = int(1)
    if acc > capacity:
        s = (acc + capacity - 1) / capacity
    total[batch, cam] = acc
    stride[batch, cam] = s
    count[batch, cam] = (acc + s - 1) / s


@wp.kernel
def write_boundary(
    mask: wp.array4d(dtype=wp.uint8),  # (B, C, H, W)
    row_offset: wp.array3d(dtype=wp.int32),  # (B, C, H)
    stride: wp.array2d(dtype=wp.int32),  # (B, C)
    # outputs
    uv: wp.array3d(dtype=wp.vec2),  # (B, C, cap) pixel centres (u, v) = (col, row)
):
    """One thread per (batch, camera, row)."""
    batch, cam, row = wp.tid()
    rank = row_offset[batch, cam, row]
    s = stride[batch, cam]
    for col in range(mask.shape[3]):
        if is_boundary(mask, batch, cam, row, col):
            if rank % s == 0:
                uv[batch, cam, rank / s] = wp.vec2(float(col), float(row))
            rank += 1


@wp.kernel
def write_rim(
    mask: wp.array4d(dtype=wp.uint8),  # (B, C, H, W) model silhouette (NodeBuffer.mask)
    row_offset: wp.array3d(dtype=wp.int32),  # (B, C, H)
    stride: wp.array2d(dtype=wp.int32),  # (B, C)
    face_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W) from kernels.raster.resolve
    bary: wp.array4d(dtype=wp.vec2),  # (B, C, H, W) (b1, b2)
    node_id: wp.array4d(dtype=wp.int32),  # (B, C, H, W)
    vertices: wp.array2d(dtype=wp.vec3),  # (B, V) posed vertices, world, metres
    faces: wp.array(dtype=wp.vec3i),  # (F,)
    vertex_segment: wp.array(dtype=wp.int32),  # (V,) dominant segment of each vertex
    # outputs
    uv: wp.array3d(dtype=wp.vec2),  # (B, C, cap) pixel centres (u, v)
    points: wp.array3d(dtype=wp.vec3),  # (B, C, cap) 3D rim points, world, metres
    node: wp.array3d(dtype=wp.int32),  # (B, C, cap) node (vertex) of each rim pixel
    segment: wp.array3d(dtype=wp.int32),  # (B, C, cap) segment of each rim point
):
    """One thread per (batch, camera, row)."""
    batch, cam, row = wp.tid()
    rank = row_offset[batch, cam, row]
    s = stride[batch, cam]
    for col in range(mask.shape[3]):
        if is_boundary(mask, batch, cam, row, col):
            if rank % s == 0:
                slot = rank / s
                f = faces[face_id[batch, cam, row, col]]
                b = bary[batch, cam, row, col]
                X = (
                    (1.0 - b[0] - b[1]) * vertices[batch, f[0]]
                    + b[0] * vertices[batch, f[1]]
                    + b[1] * vertices[batch, f[2]]
                )
                n = node_id[batch, cam, row, col]
                uv[batch, cam, slot] = wp.vec2(float(col), float(row))
                points[batch, cam, slot] = X
                node[batch, cam, slot] = n
                segment[batch, cam, slot] = vertex_segment[n]
            rank += 1
