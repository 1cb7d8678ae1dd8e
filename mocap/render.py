"""The node look-up buffer F (paper Fig. 11, 3.1.5), the model rim and image contours.

``NodeBuffer`` rasterises posed triangle meshes into all cameras in one launch (kernels in
``mocap.kernels.raster``; conventions — pixel centres, edge rule, near plane, distortion — are
documented there). A leading batch axis of pose hypotheses is one more thread index: with
``batch=1`` the buffers are (C, H, W), with ``batch=B`` they are (B, C, H, W). All cameras
must share one image size; pad calibrations of mixed sizes to the largest (principal point
unchanged, ``Camera.with_size``) and crop afterwards.

``RimBuffer`` extracts the model silhouette's boundary pixels with their 3D surface points and
segments, ``ContourBuffer`` the boundary pixels of any (C, H, W) uint8 mask; both write into
fixed-capacity buffers with device-side counts (``mocap.kernels.contour``).

Every launch here is asynchronous and allocation-free after the first call with a given
vertex count, so a whole tracking iteration can be captured as a CUDA graph.

References for tests: ``raycast_reference`` (trimesh ray casting, Embree when available) for
the rasteriser, ``boundary_reference`` and ``rim_reference`` (NumPy) for the contour kernels.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np
import warp as wp

from .camera import Camera, device_cameras
from .hostpool import ViewCache, camera_groups, launch, run_parallel

__all__ = [
    "RenderError",
    "NodeBuffer",
    "NodeBufferArrays",
    "RimBuffer",
    "ContourBuffer",
    "FrontFaces",
    "front_faces",
    "raycast_reference",
    "boundary_reference",
    "rim_reference",
    "DEFAULT_NEAR",
]

# metres: triangles with a vertex nearer to a camera than this are not drawn (see raster.py)
DEFAULT_NEAR = 0.01


class RenderError(ValueError):
    """Inputs to the rasteriser or contour extraction are malformed."""


def _raster_module():
    from .kernels import raster

    return raster


def clear_keys(keys: wp.array):
    """Empty a contiguous 64-bit key buffer (every bit set: the raster's ``EMPTY_KEY``, the
    pair search's ``NO_KEY``) on its device by a kernel (``kernels.raster.clear_keys``):
    unlike ``fill_`` it allocates nothing, so it may run inside a conditional CUDA graph
    node (the ICP's stop-rule loop)."""
    raster = _raster_module()
    wp.launch(raster.clear_keys, dim=keys.size, inputs=[keys.reshape((keys.size,)), raster.EMPTY_KEY],
              device=keys.device)


def _contour_module():
    from .kernels import contour

    return contour


@dataclass
class NodeBufferArrays:
    """Host copy of a node look-up buffer; leading axes (C, H, W) or (B, C, H, W).

    Fields:
        face_id: int32, front-most face per pixel, -1 = background.
        bary: float32 (..., 2), barycentrics (b1, b2) of that face; b0 = 1 - b1 - b2.
        depth: float32, camera-frame z in metres, -1 on background.
        node_id: int32, the face vertex nearest to the pixel's surface point, -1 = background.
    """

    face_id: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    node_id: np.ndarray


def _faces_array(faces, device) -> wp.array:
    """Faces as a (F,) vec3i Warp array on ``device`` (a view when already there)."""
    if isinstance(faces, wp.array):
        if faces.dtype == wp.vec3i and faces.ndim == 1:
            arr = faces
        elif faces.dtype == wp.int32 and faces.ndim == 2 and faces.shape[1] == 3:
            arr = faces.view(wp.vec3i) if faces.is_contiguous else faces.contiguous().view(wp.vec3i)
        else:
            raise RenderError(
                f"faces must be a (F,) vec3i or (F, 3) int32 array, got dtype {faces.dtype} "
                f"shape {faces.shape}"
            )
        if str(arr.device) != str(wp.get_device(device)):
            raise RenderError(f"faces live on {arr.device}, the buffer on {device}: copy them first")
        return arr
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise RenderError(f"faces must be an integer (F, 3) array, got {f.dtype} {f.shape}")
    return wp.array(f.astype(np.int32), dtype=wp.vec3i, device=device)


def _openings(faces) -> tuple[np.ndarray, np.ndarray] | None:
    """The vertices on a triangle mesh's openings (its edges used by one face only: a partial
    model's cut), and faces that close them (a fan over each loop, wound against the loop's
    edges). None when the mesh is not wound consistently (an edge used by more than two
    faces, or twice in one direction) or its open edges do not form loops."""
    f = np.asarray(faces, np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise RenderError(f"faces must be an integer (F, 3) array, got shape {f.shape}")
    if f.size == 0:
        return None
    n_v = int(f.max()) + 1
    start, end = f.ravel(), f[:, [1, 2, 0]].ravel()
    directed = np.unique(start * n_v + end, return_counts=True)
    if directed[1].max() > 1:
        return None
    if np.unique(np.minimum(start, end) * n_v + np.maximum(start, end), return_counts=True)[1].max() > 2:
        return None
    open_edge = ~np.isin(end * n_v + start, directed[0])
    b_start, b_end = start[open_edge], end[open_edge]
    if len(np.unique(b_start)) != len(b_start) or set(b_start.tolist()) != set(b_end.tolist()):
        return None
    nxt = dict(zip(b_start.tolist(), b_end.tolist()))
    caps, seen = [], set()
    for v0 in b_start.tolist():
        if v0 in seen:
            continue
        loop = [v0]
        seen.add(v0)
        while (v := nxt[loop[-1]]) != v0:
            loop.append(v)
            seen.add(v)
        caps += [(loop[0], loop[i + 1], loop[i]) for i in range(1, len(loop) - 1)]
    return np.unique(b_start).astype(np.int32), np.asarray(caps, np.int64).reshape(-1, 3)


@dataclass(frozen=True)
class FrontFaces:
    """A consistently wound mesh for a ``NodeBuffer`` that skips its back faces (made by
    ``front_faces``; ``kernels.raster.raster_faces``' ``cull``). The buffers are those of
    the whole mesh: a back face is drawn where it may show through an opening.

    faces: (F,) vec3i; cull: 1 for an outward-wound mesh, -1 for an inward-wound one;
    opening: (R,) int32 vertices on the mesh's openings, or None for a closed mesh;
    on_opening: (V,) int32, 1 at those vertices (CUDA's bounds pass reads it; a
    ``NodeBuffer`` makes it from ``opening`` where it is None)."""

    faces: wp.array
    cull: int
    opening: wp.array | None
    on_opening: wp.array | None = None


def front_faces(faces, rest_vertices, device) -> FrontFaces | None:
    """The ``FrontFaces`` of a mesh, its winding's sense from its parts' signed volumes at
    rest (their openings closed by fans), or None where it is not wound consistently, its
    parts disagree, or none encloses a volume (then every face is drawn from both sides)."""
    f = np.asarray(faces, np.int64)
    found = _openings(f)
    if found is None:
        return None
    rim, caps = found
    V = np.asarray(rest_vertices, np.float64)
    allf = np.concatenate([f, caps])
    # each connected part's signed volume: the parts that enclose one must agree (a part wound
    # the other way would lose its front faces); a sheet's (none) either way, as every pixel
    # of it lies within its opening's hull, where back faces are kept
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = coo_matrix((np.ones(allf.size), (allf.ravel(), allf[:, [1, 2, 0]].ravel())), shape=(len(V), len(V)))
    n_parts, label = connected_components(edges, directed=False)
    tet = np.einsum("ij,ij->i", V[allf[:, 0]], np.cross(V[allf[:, 1]], V[allf[:, 2]])) / 6.0
    volume = np.bincount(label[allf[:, 0]], weights=tet, minlength=n_parts)
    enclosing = np.abs(volume) > 1e-6 * np.ptp(V, axis=0).prod()
    signs = np.unique(np.sign(volume[enclosing]))
    if len(signs) != 1:
        return None
    if not len(rim):
        return FrontFaces(faces=_faces_array(f, device), cull=int(signs[0]), opening=None)
    flags = np.zeros(len(V), np.int32)
    flags[rim] = 1
    return FrontFaces(faces=_faces_array(f, device), cull=int(signs[0]),
                      opening=wp.array(rim, dtype=wp.int32, device=device),
                      on_opening=wp.array(flags, dtype=wp.int32, device=device))


def _ordered_int(x: np.ndarray) -> np.ndarray:
    """kernels.raster.ordered_int of float32 values: int32 keys in the floats' order."""
    u = np.asarray(x, np.float32).view(np.uint32).astype(np.int64)
    return np.where(u < 0x80000000, u, -(u & 0x7FFFFFFF) - 1).astype(np.int32)


class NodeBuffer:
    """Per-pixel front-most face, barycentrics, depth and node for C cameras (and B poses).

    Args:
        cameras: list of ``Camera``, all of one image size (width, height).
        batch: pose hypotheses per launch; 1 gives (C, H, W) buffers, B > 1 gives (B, C, H, W).
        device: Warp device ("cpu", "cuda:0").
        near: metres; triangles with a vertex nearer to a camera are skipped.

    Buffers (Warp arrays, preallocated; (B,) leading only when batch > 1):
        face_id (C, H, W) int32, -1 = background;
        bary (C, H, W) vec2 (b1, b2); depth (C, H, W) float32 camera z, -1 = background;
        node_id (C, H, W) int32 vertex index, -1 = background;
        silhouette (C, H, W) uint8, 255 on the model, 0 elsewhere.

    With ``attributes`` set False (a tracker's buffers) bary, depth and node_id are not
    written by the raster pass; a ``RimBuffer`` extraction writes bary and node_id at the
    rim pixels it keeps, and every other pixel holds stale values (``to_numpy`` refuses).
    """

    # threads per triangle in the raster pass on CUDA (kernels.raster.raster_faces); the
    # attribute ``split`` of an instance may be changed (the buffers do not depend on it)
    CUDA_SPLIT = 8
    # whether CUDA buffers visit only the model's boxes too (``use_bounds``, the CPU's way:
    # no key clear, resolve and the rim scan inside the boxes); the buffers are the same.
    # CUDA finds the boxes by a block reduction (kernels.raster.project_vertices_bounds): with
    # the CPU's one thread a view it doubled the frame (bench/NOTES.md sections 42, 51)
    CUDA_BOUNDS = True
    # ... and resolve those boxes with this many threads a row (kernels.raster.resolve's lanes)
    CUDA_LANES = 64

    def __init__(self, cameras, *, batch: int = 1, device="cpu", near: float = DEFAULT_NEAR):
        cams = list(cameras)
        if not cams or not all(isinstance(c, Camera) for c in cams):
            raise RenderError("cameras must be a non-empty list of mocap.Camera")
        sizes = {c.size for c in cams}
        if len(sizes) != 1:
            raise RenderError(
                f"all cameras must share one image size, got {sorted(sizes)}: pad the smaller "
                "ones with Camera.with_size(largest) and crop the buffers afterwards"
            )
        if int(batch) < 1:
            raise RenderError(f"batch must be >= 1, got {batch}")
        if not near > 0:
            raise RenderError(f"near must be a positive distance in metres, got {near}")
        self.cameras = cams
        self.batch = int(batch)
        self.device = wp.get_device(device)
        self.near = float(near)
        self.width, self.height = cams[0].size
        self.n_cameras = len(cams)
        dev = self.device
        self._groups = camera_groups(dev, self.n_cameras)  # one on CUDA, one per core on the CPU
        self._slices = ViewCache()  # the groups' sliced views, made once
        self.device_cameras = device_cameras(cams, dev)
        self.K, self.dist = self.device_cameras["K"], self.device_cameras["dist"]
        self.R, self.t = self.device_cameras["R"], self.device_cameras["t"]
        shape = (self.batch, self.n_cameras, self.height, self.width)
        self._keys = wp.zeros(shape, dtype=wp.uint64, device=dev)
        self._face_id = wp.zeros(shape, dtype=wp.int32, device=dev)
        self._bary = wp.zeros(shape, dtype=wp.vec2, device=dev)
        self._depth = wp.zeros(shape, dtype=wp.float32, device=dev)
        self._node_id = wp.zeros(shape, dtype=wp.int32, device=dev)
        self._mask = wp.zeros(shape, dtype=wp.uint8, device=dev)
        # CPU backend: per-view pixel boxes of the model (kernels.raster.model_bounds), the
        # current one and the last; both start as the whole image so that the first resolve
        # writes every pixel. Keys start empty and resolve empties the ones it reads.
        self.use_bounds = self.CUDA_BOUNDS or not dev.is_cuda
        # whether resolve writes bary, depth and node_id at every pixel (True), or face_id and
        # the mask only (False: a tracker's buffer, whose rim extraction computes them at the
        # rim's pixels, the only ones its constraint rows read; ~2/3 of resolve's time)
        self.attributes = True
        # threads per triangle of the raster pass (kernels.raster.raster_faces): several on
        # CUDA, one on the CPU backend
        self.split = self.CUDA_SPLIT if dev.is_cuda else 1
        box = np.array([0, self.height - 1, 0, self.width - 1] * 2, np.int32)
        self._bounds = wp.array(np.broadcast_to(box, (self.batch, self.n_cameras, 8)).copy(), dtype=wp.int32,
                                device=dev)
        if self.use_bounds:
            clear_keys(self._keys)
        # CUDA's running extremes of the projected vertices (kernels.raster.project_vertices_bounds),
        # emptied again by each finish_bounds
        self._extent = None
        if dev.is_cuda:
            far = int(_raster_module().FAR_INT)
            empty = np.array([far, -far, far, -far, 0, 0], np.int32)
            self._extent = wp.array(np.broadcast_to(empty, (self.batch, self.n_cameras, 6)).copy(), dtype=wp.int32,
                                    device=dev)
            # ... and of the openings' vertices (kernels.raster.opening_box), emptied likewise
            none = _ordered_int(np.array([3e38, -3e38, 3e38, -3e38], np.float32))
            self._hole_extent = wp.array(np.broadcast_to(none, (self.batch, self.n_cameras, 4)).copy(),
                                         dtype=wp.int32, device=dev)
        # raster_faces' box of a FrontFaces' openings (kernels.raster.opening_box); empty (u0 >
        # u1) without openings, as it starts
        self._openings = wp.array(np.broadcast_to(np.array([1, 0, 1, 0], np.float32),
                                                  (self.batch, self.n_cameras, 4)).copy(), dtype=wp.float32, device=dev)
        self._no_rim = wp.zeros(0, dtype=wp.int32, device=dev)
        self._uvz = None  # (B, C, V) vec3, allocated on the first rasterize
        self.vertices4 = None  # (B, V) vec3 view of the last vertices rasterised
        self.faces = None  # (F,) vec3i of the last faces rasterised

    # --- views ------------------------------------------------------------------------
    def _view(self, arr):
        return arr[0] if self.batch == 1 else arr

    @property
    def face_id(self) -> wp.array:
        return self._view(self._face_id)

    @property
    def bary(self) -> wp.array:
        return self._view(self._bary)

    @property
    def depth(self) -> wp.array:
        return self._view(self._depth)

    @property
    def node_id(self) -> wp.array:
        return self._view(self._node_id)

    @property
    def silhouette(self) -> wp.array:
        return self._view(self._mask)

    @property
    def batched(self) -> dict[str, wp.array]:
        """The buffers with their (B, C, H, W) shape whatever ``batch`` is (for kernels)."""
        return {
            "face_id": self._face_id,
            "bary": self._bary,
            "depth": self._depth,
            "node_id": self._node_id,
            "mask": self._mask,
        }

    @property
    def uvz(self) -> wp.array | None:
        """(B, C, V) vec3: projected vertices (u, v, z) of the last rasterisation."""
        return self._uvz

    # --- work ----------------------------------------------------------------------------
    def _vertices2d(self, vertices) -> wp.array:
        if not isinstance(vertices, wp.array):
            v = np.asarray(vertices, dtype=np.float32)
            if v.ndim == 2 and v.shape[-1] == 3:
                v = v[None]
            if v.ndim != 3 or v.shape[-1] != 3:
                raise RenderError(f"vertices must be (V, 3) or (B, V, 3), got {v.shape}")
            vertices = wp.array(v, dtype=wp.vec3, device=self.device)
        if vertices.dtype != wp.vec3:
            raise RenderError(f"vertices must have dtype vec3, got {vertices.dtype}")
        if str(vertices.device) != str(self.device):
            raise RenderError(f"vertices live on {vertices.device}, the buffer on {self.device}")
        if vertices.ndim == 1:
            vertices = vertices.reshape((1, vertices.shape[0]))
        if vertices.ndim != 2 or vertices.shape[0] != self.batch:
            raise RenderError(
                f"vertices must be (V,) (batch 1) or ({self.batch}, V) vec3 for this buffer, "
                f"got shape {vertices.shape}"
            )
        return vertices

    def rasterize(self, vertices, faces) -> "NodeBuffer":
        """Rasterise the posed mesh(es) into every camera.

        Args:
            vertices: posed vertices, world metres: wp.array (V,) vec3 for batch 1 or (B, V)
                vec3 (a NumPy (V, 3) / (B, V, 3) array is copied over, which synchronises).
            faces: wp.array (F,) vec3i or (F, 3) int32 (or a NumPy (F, 3) integer array),
                every face drawn from both sides; or a ``FrontFaces``, its back faces skipped
                where they cannot be seen (the same buffers).

        No host synchronisation; allocation only when the vertex count changes.
        """
        raster = _raster_module()
        verts = self._vertices2d(vertices)
        cull, opening, on_opening = 0, None, None
        if isinstance(faces, FrontFaces):
            cull, opening = faces.cull, faces.opening
            if opening is not None and self.device.is_cuda:
                on_opening = self._opening_flags(faces, verts.shape[1])
            faces = _faces_array(faces.faces, self.device)
        else:
            faces = _faces_array(faces, self.device)
        # the vertices on the mesh's openings (none: an empty box), whose box raster_faces'
        # back faces are drawn within; the box comes with the model's box
        rim = self._no_rim if opening is None else opening
        holes = self._openings
        n_vert = verts.shape[1]
        if self._uvz is None or self._uvz.shape[2] != n_vert:
            self._uvz = wp.zeros((self.batch, self.n_cameras, n_vert), dtype=wp.vec3, device=self.device)
        self.vertices4 = verts
        self.faces = faces
        B, C, H, W = self.batch, self.n_cameras, self.height, self.width
        dev = self.device
        if not self.use_bounds:
            clear_keys(self._keys)
        run = 1 if dev.is_cuda else 32  # columns per thread (see kernels.raster.resolve)

        def draw(c0, c1):
            # every buffer sliced along the camera axis: a camera's threads touch only its own
            # pixels (the atomic minimum included), so groups of cameras may run side by side
            def cams(a):
                return self._slices(a, c0, c1, axis=1)

            def rig(a):  # the cameras' own (C, ...) arrays
                return self._slices(a, c0, c1, axis=0)

            if self.use_bounds and dev.is_cuda:
                # the projection and the boxes in one launch, a block of vertices reduced in
                # shared memory (a thread a view walking every vertex, the CPU's way, cost CUDA
                # ~0.5 ms a call)
                blk = raster.BOUNDS_BLOCK
                flags = self._no_rim if on_opening is None else on_opening
                wp.launch(raster.project_vertices_bounds, dim=(B, c1 - c0, -(-n_vert // blk) * blk),
                          inputs=[verts, rig(self.K), rig(self.dist), rig(self.R), rig(self.t), W, H, self.near,
                                  flags],
                          outputs=[cams(self._uvz), cams(self._extent), cams(self._hole_extent)], device=dev,
                          block_dim=blk)
                launch(raster.finish_bounds, dim=(B, c1 - c0), inputs=[W, H],
                       outputs=[cams(self._extent), cams(self._hole_extent), cams(self._bounds), cams(holes)],
                       device=dev)
            elif self.use_bounds:
                # the CPU backend: a thread a view projects its vertices and bounds them in one
                # pass (kernels.raster.model_bounds' project_first)
                launch(raster.model_bounds, dim=(B, c1 - c0),
                       inputs=[verts, rig(self.K), rig(self.dist), rig(self.R), rig(self.t), 1, cams(self._uvz), W, H,
                               self.near, rim],
                       outputs=[cams(self._bounds), cams(holes)], device=dev)
            else:
                launch(raster.project_vertices, dim=(B, c1 - c0, n_vert),
                       inputs=[verts, rig(self.K), rig(self.dist), rig(self.R), rig(self.t)], outputs=[cams(self._uvz)],
                       device=dev)
            if not self.use_bounds and opening is not None:
                launch(raster.opening_bounds, dim=(B, c1 - c0), inputs=[cams(self._uvz), rim, self.near],
                       outputs=[cams(holes)], device=dev)
            if faces.shape[0] > 0:
                split = self.split
                launch(raster.raster_faces, dim=(B, c1 - c0, faces.shape[0], split),
                          inputs=[cams(self._uvz), faces, W, H, self.near, split, cull, cams(holes)],
                          outputs=[cams(self._keys)],
                          device=dev)
            if dev.is_cpu and self.use_bounds and not self.attributes and sys.byteorder == "little":
                self._resolve_host(c0, c1)
            else:
                lanes = self.CUDA_LANES if dev.is_cuda and self.use_bounds else 0
                launch(raster.resolve, dim=(B, c1 - c0, H, lanes if lanes else (W + run - 1) // run),
                          inputs=[cams(self._keys), cams(self._uvz), verts, faces, run, cams(self._bounds),
                                  int(self.use_bounds), int(self.attributes), lanes],
                          outputs=[cams(self._face_id), cams(self._bary), cams(self._depth), cams(self._node_id),
                                   cams(self._mask)],
                          device=dev)

        # CUDA: one group, one launch each over all cameras (graph-capturable); the CPU
        # device: a group of cameras per core (mocap.hostpool)
        run_parallel([lambda g=g: draw(*g) for g in self._groups])
        return self

    def _opening_flags(self, front: FrontFaces, n_vert: int) -> wp.array:
        """``front.on_opening``, or where it is missing (a FrontFaces made by hand) or is not
        of this mesh's vertex count, flags made once from ``front.opening`` (this reads the
        openings back: do it before a graph capture, as a first rasterize does)."""
        flags = front.on_opening
        if flags is not None and flags.shape[0] == n_vert:
            return flags
        known = getattr(self, "_made_flags", None)
        if known is not None and known[0] is front.opening and known[1].shape[0] == n_vert:
            return known[1]
        rim = front.opening.numpy()
        if rim.size and (rim.min() < 0 or rim.max() >= n_vert):
            raise RenderError(f"FrontFaces.opening names vertices outside 0..{n_vert - 1}: it is not of this mesh")
        made = np.zeros(n_vert, np.int32)
        made[rim] = 1
        self._made_flags = (front.opening, wp.array(made, dtype=wp.int32, device=self.device))
        return self._made_flags[1]

    def _resolve_host(self, c0: int, c1: int):
        """``raster.resolve`` without attributes (face id and mask only) over the boxes, for
        cameras c0..c1-1 on the CPU device, in NumPy over the host memory: the kernel's
        ~4 ns a pixel is mostly its thread's and loop's cost (bench/NOTES.md section 50).
        The same values: each camera's union of its current and previous box (clipped to
        the image) gets the key's face (low 32 bits) and 255, or -1 and 0 where the key is
        empty, and its keys are emptied."""
        keys, face_id, mask = self._keys.numpy(), self._face_id.numpy(), self._mask.numpy()
        bounds = self._bounds.numpy()
        H, W = self.height, self.width
        empty_key = np.uint64(0xFFFFFFFFFFFFFFFF)
        for b in range(self.batch):
            for c in range(c0, c1):
                bx = bounds[b, c]
                r0, r1 = max(int(min(bx[0], bx[4])), 0), min(int(max(bx[1], bx[5])), H - 1)
                x0, x1 = max(int(min(bx[2], bx[6])), 0), min(int(max(bx[3], bx[7])) + 1, W)
                if r0 > r1 or x0 >= x1:
                    continue
                k = keys[b, c, r0:r1 + 1, x0:x1]
                fid = face_id[b, c, r0:r1 + 1, x0:x1]
                # a key's low 32 bits (little-endian: the first word) are its face, as int32;
                # an empty key's are all set, i.e. -1, and a face id is never that
                np.copyto(fid, k.view(np.int32)[:, ::2])
                np.multiply(fid >= 0, np.uint8(255), out=mask[b, c, r0:r1 + 1, x0:x1])
                k.fill(empty_key)

    # --- host helpers ----------------------------------------------------------------------
    def mask(self) -> np.ndarray:
        """bool (C, H, W) (or (B, C, H, W)): pixels where the model is seen."""
        return self.face_id.numpy() >= 0

    def to_numpy(self) -> NodeBufferArrays:
        """Host copies of the buffers (synchronises)."""
        if not self.attributes:
            raise RenderError("this node buffer keeps face_id and the mask only (attributes=False): "
                              "set attributes = True and rasterise again for bary, depth and node_id")
        return NodeBufferArrays(
            face_id=self.face_id.numpy(),
            bary=self.bary.numpy(),
            depth=self.depth.numpy(),
            node_id=self.node_id.numpy(),
        )


# --- rim and contours ----------------------------------------------------------------------


class _BoundaryScan:
    """Run counts, offsets, bases, totals and strides shared by the two contour buffers."""

    def __init__(self, batch: int, n_cameras: int, height: int, width: int, capacity: int, device):
        if int(capacity) < 1:
            raise RenderError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        dev = wp.get_device(device)
        self.device = dev
        runs = -(-int(width) // int(_contour_module().RUN))
        self._run_count = wp.zeros((batch, n_cameras, height, runs), dtype=wp.int32, device=dev)
        self._run_offset = wp.zeros((batch, n_cameras, height, runs), dtype=wp.int32, device=dev)
        self._run_bits = wp.zeros((batch, n_cameras, height, runs), dtype=wp.uint32, device=dev)
        self._base = wp.zeros((batch, n_cameras), dtype=wp.int32, device=dev)
        self._total = wp.zeros((batch, n_cameras), dtype=wp.int32, device=dev)
        self._stride = wp.zeros((batch, n_cameras), dtype=wp.int32, device=dev)
        self._count = wp.zeros((batch, n_cameras), dtype=wp.int32, device=dev)
        self._no_bounds = wp.zeros((1, 1, 4), dtype=wp.int32, device=dev)  # unused when scanning all
        # CUDA: the scan by a launch of our own (wp.utils.array_scan allocates CUB's scratch
        # at each call, which the ICP's stop-rule loop, a conditional graph node, may not);
        # the CPU keeps Warp's host scan
        self._scan_views = ((self._run_count.reshape((batch * n_cameras, height * runs)),
                             self._run_offset.reshape((batch * n_cameras, height * runs)))
                            if dev.is_cuda else None)
        # runs per thread of the per-run kernels (contour.count_boundary_runs, write_rim): one
        # on CUDA, a whole row on the CPU backend, where a thread's dispatch is the cost
        self.per = 1 if dev.is_cuda else runs
        # the per-run kernels touch only their camera's slices: on the CPU device, groups of
        # cameras side by side on the host threads (mocap.hostpool; one group on CUDA)
        self.groups = camera_groups(dev, n_cameras)
        self.slices = ViewCache()

    def thread_shape(self, cameras: int | None = None) -> tuple:
        """The per-run kernels' launch: (batch, camera, row, ``per`` runs), for ``cameras``
        of them (default all)."""
        B, C, H, R = self._run_count.shape
        return (B, C if cameras is None else int(cameras), H, -(-R // self.per))

    def per_group(self, fn) -> None:
        """``fn(cams, n)`` for each camera group, side by side: ``cams(a)`` slices a per-camera
        array (B, C, ...) to the group's cameras, ``n`` is their number."""
        def group(c0, c1):
            fn(lambda a: self.slices(a, c0, c1, axis=1), c1 - c0)

        run_parallel([lambda g=g: group(*g) for g in self.groups])

    def scan(self, mask4: wp.array, bounds: wp.array | None = None):
        """``bounds``: (B, C, >= 4) boxes holding all of the mask's foreground (a node
        buffer's on the CPU backend), or None to scan the whole image."""
        contour = _contour_module()
        use = int(bounds is not None)

        def count(cams, n):
            launch(contour.count_boundary_runs, dim=self.thread_shape(n),
                   inputs=[cams(mask4), cams(bounds) if use else self._no_bounds, use, self.per],
                   outputs=[cams(self._run_count), cams(self._run_bits)], device=self.device)

        self.per_group(count)
        if self._scan_views is None:
            wp.utils.array_scan(self._run_count.flatten(), self._run_offset.flatten(), inclusive=False)
        else:
            counts, offsets = self._scan_views
            wp.launch_tiled(contour.scan_camera_runs, dim=(counts.shape[0],), inputs=[counts], outputs=[offsets],
                            block_dim=contour.SCAN_BLOCK, device=self.device)
        launch(contour.finish_boundary_scan, dim=self._base.shape,
                  inputs=[self._run_count, self._run_offset, self.capacity],
                  outputs=[self._base, self._total, self._stride, self._count], device=self.device)

    def offsets(self) -> list:
        return [self._run_count, self._run_offset, self._base, self._total, self._stride]


class RimBuffer:
    """The model's 3D rim (3.1.5): silhouette boundary pixels of a ``NodeBuffer`` with the 3D
    surface point seen there (barycentric blend of the posed face) and its segment.

    Buffers ((B,) leading only when the node buffer's batch > 1), ``cap`` = capacity:
        uv (C, cap) vec2 pixel centres (u, v) = (col, row);
        points (C, cap) vec3 world metres; node (C, cap) int32 vertex; segment (C, cap) int32;
        count (C,) int32 slots filled; total (C,) int32 boundary pixels before subsampling
        (a uniform subsample is kept when total > cap, see ``mocap.kernels.contour``).
    Slots past ``count`` hold stale data.
    """

    def __init__(self, node_buffer: NodeBuffer, *, capacity: int):
        nb = node_buffer
        self.node_buffer = nb
        self.batch = nb.batch
        self._scan = _BoundaryScan(nb.batch, nb.n_cameras, nb.height, nb.width, capacity, nb.device)
        self.capacity = self._scan.capacity
        shape = (nb.batch, nb.n_cameras, self.capacity)
        dev = nb.device
        self._uv = wp.zeros(shape, dtype=wp.vec2, device=dev)
        self._points = wp.zeros(shape, dtype=wp.vec3, device=dev)
        self._node = wp.zeros(shape, dtype=wp.int32, device=dev)
        self._segment = wp.zeros(shape, dtype=wp.int32, device=dev)

    def _view(self, arr):
        return arr[0] if self.batch == 1 else arr

    @property
    def batched(self) -> dict[str, wp.array]:
        """The buffers with their (B, C, cap) shape (counts (B, C)) whatever ``batch`` is,
        for kernels: uv, points, node, segment, count, total."""
        return {"uv": self._uv, "points": self._points, "node": self._node, "segment": self._segment,
                "count": self._scan._count, "total": self._scan._total}

    uv = property(lambda self: self._view(self._uv))
    points = property(lambda self: self._view(self._points))
    node = property(lambda self: self._view(self._node))
    segment = property(lambda self: self._view(self._segment))
    count = property(lambda self: self._view(self._scan._count))
    total = property(lambda self: self._view(self._scan._total))

    def extract(self, vertex_segment) -> "RimBuffer":
        """Rim of the node buffer's last rasterisation. ``vertex_segment``: (V,) int32 Warp
        array on the buffer's device (dominant segment per vertex; a NumPy array is copied)."""
        nb = self.node_buffer
        if nb.vertices4 is None:
            raise RenderError("rasterize the node buffer before extracting its rim")
        if not isinstance(vertex_segment, wp.array):
            vertex_segment = wp.array(np.asarray(vertex_segment, dtype=np.int32), dtype=wp.int32,
                                      device=nb.device)
        if vertex_segment.shape != (nb.vertices4.shape[1],) or vertex_segment.dtype != wp.int32:
            raise RenderError(
                f"vertex_segment must be a ({nb.vertices4.shape[1]},) int32 array, got "
                f"{vertex_segment.dtype} {vertex_segment.shape}"
            )
        contour = _contour_module()
        bufs = nb.batched
        self._scan.scan(bufs["mask"], nb._bounds if nb.use_bounds else None)

        def write(cams, n):
            launch(contour.write_rim, dim=self._scan.thread_shape(n),
                   inputs=[cams(self._scan._run_bits), *[cams(a) for a in self._scan.offsets()[1:]],
                           cams(bufs["face_id"]),
                           cams(nb._uvz), nb.vertices4, nb.faces, vertex_segment, self._scan.per],
                   outputs=[cams(a) for a in (self._uv, self._points, self._node, self._segment, bufs["bary"],
                                              bufs["node_id"])],
                   device=nb.device)

        self._scan.per_group(write)
        return self

    def to_numpy(self) -> list[dict[str, np.ndarray]]:
        """The filled slots per camera (flattened hypothesis-major, b * C + c when batched):
        dicts of uv (n, 2), points (n, 3), node (n,), segment (n,). Synchronises."""
        cnt = self._scan._count.numpy().reshape(-1)
        fields = {}
        for name in ("uv", "points", "node", "segment"):
            a = getattr(self, "_" + name).numpy()
            fields[name] = a.reshape((-1, self.capacity) + a.shape[3:])
        return [{k: v[i, : cnt[i]] for k, v in fields.items()} for i in range(cnt.size)]


class ContourBuffer:
    """Boundary pixels of a (C, H, W) uint8 mask (nonzero = foreground), e.g. the image
    silhouette from segmentation or given masks.

    Buffers: uv (C, cap) vec2 pixel centres (u, v) = (col, row); count (C,) int32 slots
    filled; total (C,) int32 boundary pixels before subsampling.
    """

    def __init__(self, n_cameras: int, height: int, width: int, *, capacity: int, device="cpu"):
        self.shape = (int(n_cameras), int(height), int(width))
        self.device = wp.get_device(device)
        self._scan = _BoundaryScan(1, self.shape[0], self.shape[1], self.shape[2], capacity, self.device)
        self.capacity = self._scan.capacity
        self._uv = wp.zeros((1, self.shape[0], self.capacity), dtype=wp.vec2, device=self.device)

    uv = property(lambda self: self._uv[0])
    count = property(lambda self: self._scan._count[0])
    total = property(lambda self: self._scan._total[0])

    def extract(self, mask) -> "ContourBuffer":
        """Boundary pixels of ``mask``: wp.array (C, H, W) uint8 on this device (NumPy is
        copied over)."""
        if not isinstance(mask, wp.array):
            m = np.asarray(mask)
            if m.dtype == bool:
                m = m.astype(np.uint8)
            mask = wp.array(np.ascontiguousarray(m, dtype=np.uint8), dtype=wp.uint8, device=self.device)
        if mask.dtype != wp.uint8 or tuple(mask.shape) != self.shape:
            raise RenderError(f"mask must be a {self.shape} uint8 array, got {mask.dtype} {mask.shape}")
        if str(mask.device) != str(self.device):
            raise RenderError(f"mask lives on {mask.device}, the buffer on {self.device}")
        mask4 = mask.reshape((1,) + self.shape)
        contour = _contour_module()
        self._scan.scan(mask4)
        wp.launch(contour.write_boundary, dim=self._scan._run_count.shape,
                  inputs=[mask4, *self._scan.offsets()],
                  outputs=[self._uv], device=self.device)
        return self

    def to_numpy(self) -> list[np.ndarray]:
        """Per camera the filled (n, 2) pixel positions (synchronises)."""
        cnt = self.count.numpy()
        uv = self.uv.numpy()
        return [uv[c, : cnt[c]] for c in range(cnt.size)]


# --- references ----------------------------------------------------------------------------


def raycast_reference(vertices, faces, camera: Camera, *, near: float = DEFAULT_NEAR):
    """Front-most face, depth and barycentrics of every pixel centre by ray casting (trimesh,
    Embree through embreex when installed, else trimesh's triangle intersector), in float64.

    The same rules as the rasteriser: faces with a vertex nearer than ``near`` are left out;
    rays go through pixel centres (u, v) = (col, row), undistorted. With lens distortion the
    rasteriser's straight image edges differ from these exact rays by the edges' bowing.

    Returns (face_id (H, W) int32 -1 = background, depth (H, W) float64 -1 = background,
    bary (H, W, 2) float64 (b1, b2)).
    """
    import trimesh

    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    w, h = camera.size
    face_id = np.full((h, w), -1, np.int32)
    depth = np.full((h, w), -1.0)
    bary = np.zeros((h, w, 2))
    z = camera.to_camera(V)[:, 2]
    keep = np.flatnonzero(np.all(z[F] >= near, axis=1))
    if keep.size == 0:
        return face_id, depth, bary
    mesh = trimesh.Trimesh(V, F[keep], process=False, validate=False)
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError:  # no Embree: the exact but slower pure-NumPy intersector
        from trimesh.ray.ray_triangle import RayMeshIntersector
    caster = RayMeshIntersector(mesh)
    rows, cols = np.mgrid[0:h, 0:w]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=-1).astype(np.float64)
    n, _ = camera.pixel_rays(uv)
    origins = np.broadcast_to(camera.center, n.shape).copy()
    loc, ray_idx, tri_idx = caster.intersects_location(origins, n, multiple_hits=False)
    if ray_idx.size:
        f_orig = keep[tri_idx]
        d = camera.to_camera(loc)[:, 2]
        r, c = rows.ravel()[ray_idx], cols.ravel()[ray_idx]
        face_id[r, c] = f_orig
        depth[r, c] = d
        bary[r, c] = _barycentric(loc, V[F[f_orig]])[:, 1:]
    return face_id, depth, bary


def _barycentric(X: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentrics (n, 3) of points X (n, 3) in triangles tri (n, 3, 3), least squares."""
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = X - tri[:, 0]
    d11 = np.einsum("ij,ij->i", e1, e1)
    d12 = np.einsum("ij,ij->i", e1, e2)
    d22 = np.einsum("ij,ij->i", e2, e2)
    p1 = np.einsum("ij,ij->i", p, e1)
    p2 = np.einsum("ij,ij->i", p, e2)
    det = d11 * d22 - d12 * d12
    b1 = (d22 * p1 - d12 * p2) / det
    b2 = (d11 * p2 - d12 * p1) / det
    return np.stack([1.0 - b1 - b2, b1, b2], axis=-1)


def kept_ranks(total: int, capacity: int) -> np.ndarray:
    """NumPy twin of the subsample of ``kernels.contour`` (``keep_slot``): the row-major
    ranks of the boundary pixels kept, one per block of ``ceil(total / capacity)``."""
    s = max(1, -(-int(total) // int(capacity)))
    k = np.arange(-(-int(total) // s), dtype=np.int64)
    n = np.minimum(s, total - k * s)
    mult = np.uint64(int(_contour_module().PICK_MULTIPLIER.value))
    pick = ((k.astype(np.uint64) * mult) % np.uint64(2**32)) >> np.uint64(16)
    return k * s + (pick.astype(np.int64) % n)


def boundary_reference(mask, capacity: int) -> list[np.ndarray]:
    """NumPy twin of ``ContourBuffer``: per camera the (count, 2) (u, v) boundary pixels of a
    (C, H, W) mask, row-major, one of every ``ceil(total / capacity)`` kept (:func:`kept_ranks`)."""
    m = np.asarray(mask) != 0
    padded = np.pad(m, ((0, 0), (1, 1), (1, 1)), constant_values=False)
    interior = (padded[:, :-2, 1:-1] & padded[:, 2:, 1:-1] & padded[:, 1:-1, :-2] & padded[:, 1:-1, 2:])
    boundary = m & ~interior
    out = []
    for c in range(m.shape[0]):
        rows, cols = np.nonzero(boundary[c])
        out.append(np.stack([cols, rows], axis=-1)[kept_ranks(rows.size, capacity)].astype(np.float32))
    return out


def rim_reference(face_id, bary, node_id, vertices, faces, vertex_segment, capacity: int):
    """NumPy twin of ``RimBuffer.extract`` for (C, H, W) buffers: per camera a dict of uv
    (n, 2), points (n, 3), node (n,), segment (n,)."""
    face_id = np.asarray(face_id)
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    seg = np.asarray(vertex_segment)
    out = []
    for c, uv in enumerate(boundary_reference(face_id >= 0, capacity)):
        cols, rows = uv[:, 0].astype(int), uv[:, 1].astype(int)
        f = face_id[c, rows, cols]
        b = np.asarray(bary, dtype=np.float64)[c, rows, cols]
        w = np.concatenate([1.0 - b.sum(-1, keepdims=True), b], axis=-1)
        X = np.einsum("nk,nkd->nd", w, V[F[f]])
        n = np.asarray(node_id)[c, rows, cols]
        out.append({"uv": uv, "points": X, "node": n, "segment": seg[n]})
    return out
