"""Pose estimation of kinematic chains from contour correspondences (3.1.3, 3.2, 5).

``ChainSolver`` holds the device buffers of one linear step of the silhouette ICP and
launches, in order and without host synchronisation (so a CUDA graph can capture it):

1. ``correspond.match_pairs``: image ray <-> rim point pairs by point-line distance (3.4),
   both directions, with a per-camera histogram of the pair distances;
2. ``correspond.pair_thresholds``: outlier threshold ``max(k * median, floor)``;
3. ``constraints.chain_rows``: three rows per pair for the root twist and the joints of
   the point's chain (DESIGN section 3 step 4e);
4. ``constraints.normal_equations``: ``A^T A | A^T r`` of all cameras together;
5. ``constraints.solve_damped``: damping, temporal prior, Cholesky solve on the device
   (CUDA: ``assemble_damped`` and the tiled ``solve_tiled``, a block per problem);
6. ``constraints.update_pose``: ``M <- exp(xi^) M``, joint angles clamped to limits,
   three-axis joints by a rotation increment (no gimbal lock); CUDA's ``solve_tiled``
   applies it in the same block.

The NumPy functions at the bottom are the references the tests compare the kernels with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from . import geometry
from .hostpool import ViewCache, camera_groups, launch, run_parallel
from .kernels import constraints as kc
from .kernels import correspond as kk
from .render import clear_keys

__all__ = [
    "SolverOptions",
    "ChainSolver",
    "match_pairs_numpy",
    "chain_rows_numpy",
    "solve_damped_numpy",
]


@dataclass(frozen=True, kw_only=True)
class SolverOptions:
    """Options of one linear step.

    Fields:
        k_median: pairs farther than k times the median pair distance are outliers.
        floor_px: ... but the threshold is never below this many pixels (DESIGN section 3:
            once the torso fits, a fast arm's pairs would otherwise all be rejected) ...
        floor_final_px, floor_decay: ... over the low-pass iterations of a frame's
            schedule (Fig. 12), when the fast arm is caught; over the next ``floor_decay``
            unfiltered iterations the floor falls geometrically to ``floor_final_px``
            (:meth:`floors`). With the floor at 20 px to the end, silhouette the model does
            not explain pulled it off by up to 20 px: the arms hanging beside the hips of
            ``lower_body`` (CMU walk frames 70-99, given masks, 10.1 mm, knee flexion RMS
            3.25 / 3.41 deg, pelvis 13 mm ahead), the thigh a swinging hand passes for
            ``upper_torso`` (elbow RMS 4.2 deg).
        two_sided: also pair every rim point with its nearest image ray.
        damping: Levenberg-Marquardt factor on the diagonal of the normal equations.
        damping_abs: absolute diagonal term; joints without correspondences keep their value.
        max_step: largest change of any angle (rad) or translation (m) in one step.
        prior_weight: temporal-smoothness weight pulling joint angles to the prediction.
        root_prior_rotation, root_prior_translation: the same for the root's rotation
            (per rad) and its pivot's position (per metre); they keep directions that no
            camera constrains (one camera's depth) at the prediction.
        tangent_weight: weight of the residual component along the contour; the paper's
            point-line constraint (3.2) is 1, smaller values let pairs slide along the
            contour as point-to-plane ICP does, which converges in fewer iterations.
        rim_inside_px: in a camera whose image shows parts a partial model lacks (its
            contour was clipped), rim points at least this many pixels inside the image
            silhouette get no rim -> image pair (0: off; ``correspond._rim_pulls``) ...
        rim_inside_reach: ... when they lie beyond the model's cut plane or less than this
            many metres before it (a hand hanging against the thigh of ``upper_torso``).
    """

    k_median: float = 3.0
    floor_px: float = 20.0
    floor_final_px: float = 4.0
    floor_decay: int = 8
    two_sided: bool = True
    damping: float = 1e-3
    damping_abs: float = 1e-7
    max_step: float = 0.25
    prior_weight: float = 1e-6
    root_prior_rotation: float = 1e-5
    root_prior_translation: float = 1e-4
    tangent_weight: float = 0.3
    rim_inside_px: int = 3
    rim_inside_reach: float = 0.15

    def floors(self, schedule) -> list:
        """The outlier floor (pixels) of each iteration of a frame's low-pass ``schedule``
        (cut-offs, None = unfiltered): ``floor_px`` up to the first unfiltered iteration,
        then falling geometrically to ``floor_final_px`` over ``floor_decay`` iterations."""
        first = next((i for i, h in enumerate(schedule) if h is None), len(schedule))
        lo, hi, n = float(self.floor_final_px), float(self.floor_px), max(int(self.floor_decay), 1)
        lo = min(lo, hi)
        return [hi if i <= first else max(lo, hi * (lo / hi) ** ((i - first) / n)) for i in range(len(schedule))]


class ChainSolver:
    """Device buffers and launches of one ICP step for ``B`` problems and ``C`` cameras.

    Args:
        poser: the ``mocap.model.Poser`` of the model being fitted; its device arrays (rest
            vertices, skin weights, segment joints, joint axes and groups) are shared, so
            the rows use exactly the skinning the poser poses with.
        n_problems: leading batch size B (sequences or hypotheses).
        n_cameras: C.
        image_capacity: NI, sampled image-contour points per camera.
        rim_capacity: NR, rim points per camera (the rim buffer's capacity).
        options: ``SolverOptions``.
        tiled: solve the damped normal equations by the tiled Cholesky (one thread block
            per problem) instead of one thread per problem; default: on CUDA, for models of
            up to ``kernels.constraints.TILE_DOFS`` degrees of freedom.
        match_chunk: split the nearest-partner search over threads of this many partners
            each (``match_partial``; default: 128 on CUDA, 0 = one thread per pair on the CPU).
    """

    def __init__(self, poser, *, n_problems: int, n_cameras: int, image_capacity: int,
                 rim_capacity: int, options: SolverOptions | None = None, tiled: bool | None = None,
                 match_chunk: int | None = None):
        model = poser.model
        self.model = model
        self.device = poser.device
        self.options = options or SolverOptions()
        B, C, NI, NR = n_problems, n_cameras, image_capacity, rim_capacity
        self.shape = (B, C, NI, NR)
        NP = NI + NR
        n = model.n_dofs
        if n > 64:
            raise ValueError(f"model {model.name!r} has {n} DOFs; the device solver supports at most 64")
        dev = self.device
        self.n_rows = 3 * C * NP
        # rows per thread of the CUDA normal equations (constraints.normal_equations): 64
        # gave 4x the threads of 256 and 40.4 against 51.9 us a launch (H200, upper_torso,
        # 25,200 rows; bench/NOTES.md section 29); the CPU takes NumPy's BLAS instead
        self.chunk = 64
        self.n_chunks = (self.n_rows + self.chunk - 1) // self.chunk
        # model constants
        self.faces = wp.array(np.asarray(model.faces, np.int32), dtype=wp.vec3i, device=dev)
        self.face_open = wp.array(np.asarray(model.face_open, np.int32), dtype=wp.int32, device=dev)
        self.rest_vertices = poser.rest
        self.skin_index, self.skin_weight = poser.skin_index, poser.skin_weight
        self.segment_joint = poser.segment_joint
        self.chain = wp.array(np.asarray(model.chain, np.int32), dtype=wp.int32, device=dev)
        self.on_chain = wp.array(_on_chain(model.chain, model.n_joints), dtype=wp.int32, device=dev)
        seg, seg_w = _face_segments_cached(model.faces, poser.skin_index.numpy(), poser.skin_weight.numpy())
        self.face_seg = wp.array(seg, dtype=wp.int32, device=dev)
        self.face_seg_w = wp.array(seg_w, dtype=wp.vec3, device=dev)
        # chain_rows' threads a pair: CUDA one per joint column (and one for the rest), the
        # CPU backend one (a thread's dispatch is its cost there)
        self.row_parts = model.n_joints + 1 if dev.is_cuda else 1
        self.joint_axis, self.joint_group = poser.joint_axis, poser.joint_group
        self.joint_limits = wp.array(np.asarray(model.joint_limits, np.float32), dtype=wp.float32, device=dev)
        self.prior_weight = wp.full(model.n_joints, self.options.prior_weight, dtype=wp.float32, device=dev)
        # per-step buffers
        self.img_n = wp.zeros((B, C, NI), dtype=wp.vec3, device=dev)
        self.img_m = wp.zeros((B, C, NI), dtype=wp.vec3, device=dev)
        self.pair_rim = wp.zeros((B, C, NP), dtype=wp.int32, device=dev)
        self.pair_n = wp.zeros((B, C, NP), dtype=wp.vec3, device=dev)
        self.pair_m = wp.zeros((B, C, NP), dtype=wp.vec3, device=dev)
        self.pair_dist = wp.zeros((B, C, NP), dtype=wp.float32, device=dev)
        self.hist = wp.zeros((B, C, kk.HIST_BINS), dtype=wp.int32, device=dev)
        self._hist_clean = True  # hist all zero (``step``'s pair_thresholds empties it again)
        self.threshold = wp.zeros((B, C), dtype=wp.float32, device=dev)
        self.n_pairs = wp.zeros((B, C), dtype=wp.int32, device=dev)
        self.A = wp.zeros((B, self.n_rows, n), dtype=wp.float32, device=dev)
        self.rhs = wp.zeros((B, self.n_rows), dtype=wp.float32, device=dev)
        self.n_used = wp.zeros(B, dtype=wp.int32, device=dev)
        self.H = wp.zeros((B, n, n + 1), dtype=wp.float32, device=dev)
        self._zero_counts = wp.zeros((1, 1), dtype=wp.int32, device=dev)  # normal_equations without counts
        self.L = wp.zeros((B, n, n), dtype=wp.float32, device=dev)
        self.delta = wp.zeros((B, n), dtype=wp.float32, device=dev)
        # CUDA: the damped system padded to the tile size and solved by one block per
        # problem (solve_tiled); the single-thread solve_damped took 152 us of a 0.7 ms ICP
        # iteration on an H100 (bench/NOTES.md section 8). The CPU keeps solve_damped.
        self.tiled = bool(self.device.is_cuda and n <= kc.TILE_DOFS) if tiled is None else bool(tiled)
        # the smallest tile size that holds the unknowns (kernels.constraints.TILE_SIZES)
        self.tile = next(t for t in kc.TILE_SIZES if t >= n) if self.tiled else None
        self._tile = None  # (A, g, delta) of the tiled solve, made on first use
        self.step_norm = wp.zeros(B, dtype=wp.float32, device=dev)
        # which rim points get a rim -> image pair (correspond._rim_pulls): the tracker points
        # the mask at its image silhouettes and the contour clipping writes ``unmodelled``
        self.unmodelled = wp.zeros((B, C), dtype=wp.int32, device=dev)
        self.rule = kk.RimRule()
        self._group_rules = {}  # (c0, c1): the rule of a camera group's slices (match)
        self.rule.mask = wp.zeros((B, C, 1, 1), dtype=wp.uint8, device=dev)
        self.rule.unmodelled = self.unmodelled
        self.rule.inside_px = int(self.options.rim_inside_px)
        self.rule.cut = wp.vec3(0.0, 1.0, 0.0)
        # CUDA: pairs by match_partial / match_finish in chunks of this many partners
        self.match_chunk = int(match_chunk if match_chunk is not None else (128 if self.device.is_cuda else 0))
        self._keys = None  # (B, C, NI + NR) keys of match_partial, made on first use
        # match_pairs' chunk bounds (match_bounds) and the rim's Z-order (rim_order: its keys,
        # scratch, order and digit counts), made on first use
        self._bounds = None
        self._order = None
        # the CPU device: the pair search (one thread per pair) of a group of cameras per core
        self._groups = camera_groups(dev, C)
        self._slices = ViewCache()  # the groups' sliced views, made once
        self._used_per_group = wp.zeros((len(self._groups), B), dtype=wp.int32, device=dev)
        # the CPU: each camera's share of H, and each group's scratch (_group_products)
        self._H_cam = np.zeros((C, B, n, n + 1), np.float32) if dev.is_cpu else None
        self._H_tmp = np.zeros((len(self._groups), n, n + 1), np.float32) if dev.is_cpu else None
        # (B,) counters of chain_rows' used pairs: n_used itself for one group
        self._used_rows = ([self.n_used] if len(self._groups) == 1
                           else [self._used_per_group[g] for g in range(len(self._groups))])

    def set_silhouettes(self, img_mask, cut=None):
        """The image silhouettes (B, C, H, W) uint8 the rim -> image rule reads (a device
        array updated in place per frame; see ``SolverOptions.rim_inside_px``) and the
        partial model's cut plane ``(z_cut, side)`` (model frame)."""
        self.rule.mask = img_mask
        if cut is not None:
            self.rule.cut = wp.vec3(float(cut[0]), float(cut[1]), float(self.options.rim_inside_reach))

    def set_image_points(self, cams, img_pts, img_count):
        """Rays of the sampled image contours (B, C, NI) for the coming steps (3.1.1)."""
        B, C, NI, _ = self.shape
        launch(kk.contour_rays, dim=(B, C, NI),
                  inputs=[img_pts, img_count, cams["K"], cams["dist"], cams["R"], cams["center"]],
                  outputs=[self.img_n, self.img_m], device=self.device)

    def step(self, cams, img_count, rim_point, rim_uv, rim_count, face_id, bary, cam_weight,
             R_post, t_post, axis_w, point_w, pivot_rest, theta, theta_prior, M_R, M_t, vertices,
             prior_R, prior_t, floor_px=None):
        """One linear step (launches only). Updates ``M_R``, ``M_t`` and ``theta`` in place.
        ``floor_px``: this iteration's outlier floor (default ``options.floor_px``)."""
        B, C, NI, NR = self.shape
        o = self.options
        dev = self.device
        n = self.model.n_dofs
        self.n_used.zero_()
        self.A.zero_()  # chain_rows writes only the rows of used pairs
        self.rhs.zero_()
        self.match(cams, img_count, rim_point, rim_count, rim_uv, M_R, M_t)
        launch(kk.pair_thresholds, dim=(B, C),
                  inputs=[self.hist, float(o.k_median), float(o.floor_px if floor_px is None else floor_px)],
                  outputs=[self.threshold, self.n_pairs], device=dev)
        self._hist_clean = True  # pair_thresholds empties the histogram it read
        shared = [self.faces, self.face_open, self.rest_vertices, self.segment_joint, R_post, t_post,
                  self.face_seg, self.face_seg_w, self.chain, self.on_chain, axis_w, point_w, M_R, M_t,
                  wp.vec3(*pivot_rest), vertices, float(o.tangent_weight), self.row_parts]
        per_camera = [self.pair_rim, self.pair_n, self.pair_m, self.pair_dist, self.threshold, cam_weight, rim_point,
                      rim_uv, face_id, bary]
        # a camera's rows are its own block of A and rhs; the count of used pairs, one atomic
        # per problem shared by the cameras, goes to a counter per group when there are
        # several (the CPU device), summed on the host; with one (CUDA) straight to n_used
        NP = NI + NR
        sl = self._slices
        if len(self._groups) > 1:
            self._used_per_group.zero_()

        def group(g, c0, c1):
            r0, r1 = 3 * c0 * NP, 3 * c1 * NP
            launch(kc.chain_rows, dim=(B, c1 - c0, NP, self.row_parts),
                      inputs=[sl(a, c0, c1, axis=1) for a in per_camera] + shared,
                      outputs=[sl(self.A, r0, r1, axis=1), sl(self.rhs, r0, r1, axis=1), self._used_rows[g]],
                      device=dev)
            if dev.is_cpu:
                self._group_products(g, c0, c1, img_count, rim_count)

        if dev.is_cpu:
            with _one_blas_thread():
                run_parallel([lambda g=g, c=c: group(g, *c) for g, c in enumerate(self._groups)])
            self._sum_products()
        else:
            run_parallel([lambda g=g, c=c: group(g, *c) for g, c in enumerate(self._groups)])
            self.normal_equations(img_count, rim_count)
        if len(self._groups) > 1:
            self.n_used.numpy()[:] = self._used_per_group.numpy().sum(axis=0)  # host views of the CPU's memory
        if self.tiled:  # the tiled solve applies the step itself
            self.solve(theta, theta_prior, M_R, M_t, prior_R, prior_t, pivot_rest, apply=True)
            return
        delta = self.solve(theta, theta_prior, M_R, M_t, prior_R, prior_t, pivot_rest)
        launch(kc.update_pose, dim=(B, theta.shape[1] + 1),
                  inputs=[delta, wp.vec3(*pivot_rest), self.joint_axis, self.joint_group,
                          self.joint_limits],
                  outputs=[M_R, M_t, theta, self.step_norm], device=dev)

    def normal_equations(self, img_count=None, rim_count=None):
        """``H = [A^T A | A^T rhs]`` (eq. 12's least squares over the stacked rows) of every
        problem, from the rows ``chain_rows`` wrote; ``img_count`` and ``rim_count`` (B, C),
        when given, the slots in use, whose rows alone can be non-zero.

        CUDA: with ``tiled`` (n <= ``kernels.constraints.TILE_DOFS``)
        ``constraints.normal_equations_tiled`` (one problem: blocks of row slices summed
        in a shared copy of H) or ``normal_equations_direct`` (a batch: each thread adds
        to H), blocks of rows staged in shared memory, the blocks whose rows hold no slot
        in use skipped (the other rows past the counts are zero: ``step`` zeroes ``A`` and
        ``chain_rows`` writes used pairs' rows only); else
        ``constraints.normal_equations``, chunks of rows summed by a thread per entry (upper
        triangle). The CPU: NumPy's BLAS (``A`` and ``rhs`` are host memory there, viewed
        without a copy), the whole symmetric matrix. A kernel walking the rows and skipping
        zeros took 4.1 ms a call on this 2-core machine against 0.7 ms for the two products
        (upper_torso's 25,200 x 26 rows, half of them used; bench/NOTES.md section 39), and
        its float32 running sums over ~12,000 rows were 20x less exact (relative error
        4e-6 against 2e-7 of the blocked sums, from a float64 reference). BLAS runs on one
        thread here (:func:`_one_blas_thread`)."""
        B = self.shape[0]
        n = self.model.n_dofs
        if self.device.is_cpu:
            a, r, h = self.A.numpy(), self.rhs.numpy(), self.H.numpy()
            at = a.transpose(0, 2, 1)
            with _one_blas_thread():
                np.matmul(at, a, out=h[:, :, :n])
                np.matmul(at, r[:, :, None], out=h[:, :, n:])
            return
        self.H.zero_()
        if self.tiled:
            T = self.tile
            counted = img_count is not None and rim_count is not None
            if counted:
                _, _, NI, NR = self.shape
            else:
                img_count = rim_count = self._zero_counts
                NI = NR = 0
            # one problem: sliced blocks meeting in a shared H (its ~400 blocks' atomics on
            # the same entries were half the launch); a batch: the blocks add to H directly
            # (measured faster for 16 problems; bench/NOTES.md section 53)
            if B == 1:
                kernel, (roles, slices) = kc.normal_equations_by_size[T], kc.ne_layout(T)
            else:
                kernel, roles, slices = kc.normal_equations_direct_by_size[T], kc.ne_layout(T)[0], 1
            wp.launch_tiled(kernel, dim=(B, -(-self.n_rows // (kc.NE_ROWS * slices))),
                            inputs=[self.A, self.rhs, img_count, rim_count, int(NI), int(NR)], outputs=[self.H],
                            block_dim=roles * slices, device=self.device)
            return
        launch(kc.normal_equations, dim=(B, self.n_chunks, n, n + 1),
               inputs=[self.A, self.rhs, self.chunk], outputs=[self.H], device=self.device)

    def _group_products(self, g: int, c0: int, c1: int, img_count, rim_count):
        """The CPU: cameras c0..c1-1's shares of :meth:`normal_equations` into
        ``_H_cam[c]``, on the camera group's own thread right after its rows (the groups'
        products run side by side; one product of all rows was ~1 ms of each ~11 ms ICP
        iteration on one core while the other waited, bench/NOTES.md section 44). Only the
        row ranges that can hold a pair are multiplied: a camera's image slots below its
        image count and rim slots below its rim count (every other row is zero,
        ``match_pairs`` pairs none of those slots), each problem by its own counts. A
        camera's share does not depend on the grouping or on the other problems, and
        :meth:`_sum_products` adds them in camera order: the same H whatever the number of
        groups, and a batch's problem as the sequence alone."""
        B, C, NI, NR = self.shape
        NP = NI + NR
        n = self.model.n_dofs
        a, r = self.A.numpy(), self.rhs.numpy()
        ic, rc = img_count.numpy(), rim_count.numpy()
        tmp = self._H_tmp[g]
        for c in range(c0, c1):
            hc = self._H_cam[c]
            hc.fill(0.0)
            base = 3 * c * NP
            for b in range(B):
                for lo, count, cap in ((0, int(ic[b, c]), NI), (NI, int(rc[b, c]), NR)):
                    r0 = base + 3 * lo
                    r1 = r0 + 3 * max(min(count, cap), 0)
                    if r1 > r0:
                        blk = a[b, r0:r1]
                        bt = blk.T
                        np.matmul(bt, blk, out=tmp[:, :n])
                        np.matmul(bt, r[b, r0:r1], out=tmp[:, n])
                        hc[b] += tmp

    def _sum_products(self):
        """H of the step: the cameras' shares (:meth:`_group_products`) added in camera order."""
        h = self.H.numpy()
        h[:] = self._H_cam[0]
        for c in range(1, self._H_cam.shape[0]):
            h += self._H_cam[c]

    def settle(self):
        """Before a replay of captured steps: the histogram empty, as a captured ``step``
        expects it (its ``pair_thresholds`` empties it for the next; a search run on its own
        since, as the benchmarks do, leaves it full)."""
        if not self._hist_clean:
            self.hist.zero_()
            self._hist_clean = True

    def match(self, cams, img_count, rim_point, rim_count, rim_uv, M_R, M_t):
        """The pairs of both directions (3.4) into ``pair_*`` and their distance histogram
        (``hist``, from empty): one thread per pair, skipping the chunks of partners
        whose bounds (``match_bounds``) rule them out, or with ``match_chunk`` the partner
        loops split into chunks merged by an atomic minimum (the same pairs)."""
        B, C, NI, NR = self.shape
        o, dev = self.options, self.device
        rule = self.rule
        rule.uv, rule.M_R, rule.M_t = rim_uv, M_R, M_t
        outs = [self.pair_rim, self.pair_n, self.pair_m, self.pair_dist, self.hist]
        if not self._hist_clean:  # a search whose histogram no pair_thresholds emptied
            self.hist.zero_()
        self._hist_clean = False
        if not self.match_chunk:
            if self._bounds is None:
                ncr = (NR + kk.RIM_CHUNK - 1) // kk.RIM_CHUNK
                nci = (NI + kk.LINE_CHUNK - 1) // kk.LINE_CHUNK
                ncs = (ncr + kk.RIM_SUPER - 1) // kk.RIM_SUPER
                self._bounds = (wp.zeros((B, C, ncr), dtype=wp.vec3, device=dev),
                                wp.zeros((B, C, ncr), dtype=wp.float32, device=dev),
                                wp.zeros((B, C, nci), dtype=wp.vec2, device=dev),
                                wp.zeros((B, C, ncs), dtype=wp.vec3, device=dev),
                                wp.zeros((B, C, ncs), dtype=wp.float32, device=dev))
                self._order = [wp.zeros((B, C, NR), dtype=wp.int32, device=dev) for _ in range(3)]
                self._order.append(wp.zeros((B, C, 128), dtype=wp.int32, device=dev))
            bounds = self._bounds
            keys, tmp, order, counts = self._order
            n_bound = max(bounds[0].shape[2], bounds[2].shape[2])

            def group(c0, c1):
                # a camera's pair threads read and write only its own slices (its histogram
                # included): groups of cameras run side by side on the CPU (mocap.hostpool)
                def cv(a, axis=1):
                    return self._slices(a, c0, c1, axis=axis)

                r = rule
                if len(self._groups) > 1:  # the rule's per-camera arrays, sliced alike
                    # one struct a group, kept: the CPU's launch cache replays a launch whose
                    # struct is the same one with the same fields (mocap.hostpool.LaunchCache)
                    r = self._group_rules.get((c0, c1))
                    if r is None:
                        r = self._group_rules[(c0, c1)] = kk.RimRule()
                    r.uv, r.mask, r.unmodelled = cv(rule.uv), cv(rule.mask), cv(rule.unmodelled)
                    r.inside_px, r.M_R, r.M_t, r.cut = rule.inside_px, rule.M_R, rule.M_t, rule.cut
                ins = [cv(self.img_n), cv(self.img_m), cv(img_count), cv(rim_point), cv(rim_count)]
                launch(kk.rim_order, dim=(B, c1 - c0), inputs=[cv(rim_uv), cv(rim_count)],
                          outputs=[cv(keys), cv(tmp), cv(counts), cv(order)], device=dev)
                launch(kk.match_bounds, dim=(B, c1 - c0, n_bound), inputs=ins + [cv(order), cv(cams["center"], 0)],
                          outputs=[cv(a) for a in bounds], device=dev)
                launch(kk.match_pairs, dim=(B, c1 - c0, NI + NR),
                          inputs=ins + [cv(cams["R"], 0), cv(cams["t"], 0), cv(cams["focal"], 0),
                                        cv(cams["center"], 0), cv(order)] + [cv(a) for a in bounds]
                          + [int(o.two_sided), r],
                          outputs=[cv(a) for a in outs], device=dev)

            run_parallel([lambda g=g: group(*g) for g in self._groups])
            return
        ch = self.match_chunk
        if self._keys is None:
            # every key kk.NO_KEY once: match_finish empties each key it reads
            self._keys = wp.zeros((B, C, NI + NR), dtype=wp.uint64, device=dev)
            clear_keys(self._keys)
        launch(kk.match_partial, dim=(B, C, NI + NR, (max(NI, NR) + ch - 1) // ch),
                  inputs=[self.img_n, self.img_m, img_count, rim_point, rim_count, int(o.two_sided), rule, ch],
                  outputs=[self._keys], device=dev)
        launch(kk.match_finish, dim=(B, C, NI + NR),
                  inputs=[self._keys, self.img_n, self.img_m, rim_point, cams["R"], cams["t"], cams["focal"]],
                  outputs=outs, device=dev)

    def solve(self, theta, theta_prior, M_R, M_t, prior_R, prior_t, pivot_rest, apply: bool = False) -> wp.array:
        """The damped normal equations ``H`` with the temporal and root priors, solved on the
        device (one thread per problem, or with ``tiled`` one block per problem). Returns the
        (B, n) or (B, T) update (T: the tile size, zero padding), bounded by ``max_step``.
        ``apply`` (``tiled`` only): the solve's block also applies the update to ``M_R``,
        ``M_t`` and ``theta`` and writes ``step_norm``, as ``update_pose`` does."""
        B = self.shape[0]
        o, dev = self.options, self.device
        root_w = wp.vec2(float(o.root_prior_rotation), float(o.root_prior_translation))
        piv = wp.vec3(*pivot_rest)
        if apply and not self.tiled:
            raise ValueError("ChainSolver.solve(apply=True) needs the tiled solve; launch update_pose after it")
        if not self.tiled:
            launch(kc.solve_damped, dim=B,
                      inputs=[self.H, self.n_used, theta, theta_prior, self.prior_weight, float(o.damping),
                              float(o.damping_abs), float(o.max_step), M_R, M_t, prior_R, prior_t, piv, root_w],
                      outputs=[self.L, self.delta], device=dev)
            return self.delta
        T = self.tile
        if self._tile is None or self._tile[1].shape[1] != T:
            self._tile = tuple(wp.zeros(shape, dtype=wp.float32, device=dev) for shape in ((B, T, T), (B, T), (B, T)))
        A, g, delta = self._tile
        launch(kc.assemble_damped, dim=(B, T, T),
                  inputs=[self.H, self.n_used, theta, theta_prior, self.prior_weight, float(o.damping),
                          float(o.damping_abs), M_R, M_t, prior_R, prior_t, piv, root_w],
                  outputs=[A, g], device=dev)
        wp.launch_tiled(kc.solve_tiled_by_size[T], dim=B,
                        inputs=[A, g, float(o.max_step), int(bool(apply)), piv, self.joint_axis, self.joint_group,
                                self.joint_limits],
                        outputs=[delta, M_R, M_t, theta, self.step_norm], block_dim=T, device=dev)
        return delta


_BLAS = None


def _one_blas_thread():
    """A context in which NumPy's BLAS uses one thread (the setting before is restored).

    The CPU tracker's kernels run on host threads of their own (``mocap.hostpool``) right
    after each ICP step's products; OpenBLAS's threads spin for a while after a call, and on
    the 2-core machine they took the cores from those kernels: two BLAS threads made the
    segmented frame 20-60 % slower, one made it faster (bench/NOTES.md section 39)."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


_FACE_SEGMENTS: dict = {}  # content key -> (_face_segments' tables), the latest few


def _face_segments_cached(faces, skin_index, skin_weight) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_face_segments`, kept for the last few meshes and skinnings by their content: a
    track's build fit makes 32 solvers of one mesh and skinning (builds change the vertices
    only), and each table took ~16 ms on the 2-core CPU (~0.5 s of the first frame; a content
    key is ~0.4 ms). The tables are read-only; the solver copies them to the device."""
    import hashlib

    arrays = [np.ascontiguousarray(faces, np.int64), np.ascontiguousarray(skin_index, np.int64),
              np.ascontiguousarray(skin_weight, np.float32)]
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        h.update(repr(a.shape).encode())
        h.update(a.view(np.uint8).data)
    key = h.hexdigest()
    hit = _FACE_SEGMENTS.get(key)
    if hit is None:
        hit = _face_segments(*arrays)
        for a in hit:
            a.setflags(write=False)
        if len(_FACE_SEGMENTS) >= 8:
            _FACE_SEGMENTS.pop(next(iter(_FACE_SEGMENTS)))
        _FACE_SEGMENTS[key] = hit
    return hit


def _face_segments(faces, skin_index, skin_weight) -> tuple[np.ndarray, np.ndarray]:
    """Each face's distinct skin segments for ``constraints.chain_rows``: (F, G) int32, the
    segments of its corners' slots with a weight above zero in order of first appearance
    (corner by corner, slot by slot), -1 padded; and (F, G, 3) float32, each one's skin
    weight at the three corners (summed over a corner's slots of that segment, 0 where it
    has none). G is the most any face has (at least 1)."""
    faces = np.asarray(faces, np.int64)
    F = faces.shape[0]
    K = np.asarray(skin_index).shape[1]
    seg = np.asarray(skin_index, np.int64)[faces].reshape(F, 3 * K)  # slots corner by corner
    w = np.asarray(skin_weight, np.float32)[faces].reshape(F, 3 * K)
    valid = w > 0.0
    pos = np.arange(3 * K)
    same = (seg[:, :, None] == seg[:, None, :]) & valid[:, :, None] & valid[:, None, :]  # (F, p, q)
    # a slot's group is that of the first slot of its segment; a segment's rank among the
    # face's first slots is its group index
    first_of = np.argmax(same, axis=2)  # the first q with the same segment (p itself at most)
    is_first = valid & (first_of == pos[None])
    rank = np.cumsum(is_first, axis=1) - 1
    group = np.take_along_axis(rank, first_of, axis=1)
    G = max(int(is_first.sum(axis=1).max(initial=0)), 1)
    out_seg = -np.ones((F, G), np.int32)
    out_w = np.zeros((F, G, 3), np.float32)
    f_i, p_i = np.nonzero(is_first)
    out_seg[f_i, rank[f_i, p_i]] = seg[f_i, p_i]
    f_i, p_i = np.nonzero(valid)
    np.add.at(out_w, (f_i, group[f_i, p_i], p_i // K), w[f_i, p_i])
    return out_seg, out_w


def _on_chain(chain, n_joints: int) -> np.ndarray:
    """(S, J) int32: 1 where joint j is on segment s's chain (``chain``: (S, D), -1 padded)."""
    chain = np.asarray(chain, np.int64)
    out = np.zeros((chain.shape[0], n_joints), np.int32)
    s, d = np.nonzero(chain >= 0)
    out[s, chain[s, d]] = 1
    return out


# ------------------------------------------------------------------------------------
# NumPy references
# ------------------------------------------------------------------------------------

def match_pairs_numpy(img_n, img_m, img_count, rim_point, rim_count, R, t, focal, two_sided=True,
                      rim_uv=None, img_mask=None, unmodelled=None, inside_px=0, M=None, cut=None):
    """Reference of ``correspond.match_pairs`` for one problem: arrays (C, ...); with
    ``unmodelled`` (C,) set, rim points (pixels ``rim_uv`` (C, NR, 2)) at least ``inside_px``
    inside ``img_mask`` (C, H, W) and short of ``cut = (z_cut, side, reach)`` (model frame
    of the root motion ``M``) get no rim -> image pair."""
    C, NI = img_n.shape[:2]
    NR = rim_point.shape[1]
    pair_rim = -np.ones((C, NI + NR), np.int64)
    pair_n = np.zeros((C, NI + NR, 3))
    pair_m = np.zeros((C, NI + NR, 3))
    pair_d = np.zeros((C, NI + NR))
    for c in range(C):
        X = rim_point[c, : rim_count[c]].astype(np.float64)
        n = img_n[c, : img_count[c]].astype(np.float64)
        m = img_m[c, : img_count[c]].astype(np.float64)
        if len(X) == 0 or len(n) == 0:
            continue
        # D[i, j] = || X_j x n_i - m_i ||
        D = np.linalg.norm(np.cross(X[None, :, :], n[:, None, :]) - m[:, None, :], axis=-1)
        z = (X @ np.asarray(R[c], np.float64).T + t[c])[:, 2]
        j = np.argmin(D, axis=1)
        pair_rim[c, : len(n)] = j
        pair_n[c, : len(n)], pair_m[c, : len(n)] = n, m
        pair_d[c, : len(n)] = D[np.arange(len(n)), j] * focal[c] / np.maximum(z[j], 1e-3)
        if two_sided:
            k = np.argmin(D, axis=0)
            sl = slice(NI, NI + len(X))
            pair_rim[c, sl] = np.arange(len(X))
            pair_n[c, sl], pair_m[c, sl] = n[k], m[k]
            pair_d[c, sl] = D[k, np.arange(len(X))] * focal[c] / np.maximum(z, 1e-3)
            if unmodelled is not None and unmodelled[c] and inside_px > 0:
                H, W = img_mask.shape[1:]
                x, y = np.rint(rim_uv[c, : len(X)]).astype(int).T
                e = inside_px
                ok = (x - e >= 0) & (x + e < W) & (y - e >= 0) & (y + e < H)
                inside = np.zeros(len(X), bool)
                xs, ys = x[ok], y[ok]
                m_ = img_mask[c] > 0
                inside[ok] = (m_[ys, xs] & m_[ys, xs - e] & m_[ys, xs + e] & m_[ys - e, xs] & m_[ys + e, xs])
                hgt = (X - M[:3, 3]) @ M[:3, 2]
                inside &= cut[1] * (hgt - cut[0]) < cut[2]
                drop = NI + np.flatnonzero(inside)
                pair_rim[c, drop] = -1
                pair_n[c, drop] = pair_m[c, drop] = 0.0
                pair_d[c, drop] = 0.0
    return pair_rim, pair_n, pair_m, pair_d


def chain_rows_numpy(pair_rim, pair_n, pair_m, pair_dist, threshold, cam_weight, rim_point,
                     rim_face, rim_bary, faces, face_open, rest_vertices, T_segment, skin_index,
                     skin_weight, chain, axis_w, point_w, pivot, n_dofs, vertices=None,
                     tangent_weight=1.0):
    """Reference of ``constraints.chain_rows`` for one problem (arrays without the B axis).
    ``rim_face`` (C, NR) and ``rim_bary`` (C, NR, 3) are the node-buffer face and
    barycentrics at each rim pixel; ``T_segment`` (S, 4, 4) the segments' transforms."""
    C, NP = pair_rim.shape
    A = np.zeros((3 * C * NP, n_dofs))
    r = np.zeros(3 * C * NP)
    used = 0
    eye = np.eye(3)
    for c in range(C):
        for p in range(NP):
            j = pair_rim[c, p]
            if j < 0 or cam_weight[c] <= 0 or pair_dist[c, p] > threshold[c]:
                continue
            f = rim_face[c, j]
            if f < 0 or face_open[f]:
                continue
            w = cam_weight[c]
            row = (c * NP + p) * 3
            X = rim_point[c, j].astype(np.float64)
            n = pair_n[c, p].astype(np.float64)
            Wm = np.eye(3)
            if vertices is not None and tangent_weight != 1.0:
                p0, p1, p2 = (np.asarray(vertices[k], np.float64) for k in faces[f])
                N = np.cross(p1 - p0, p2 - p0)
                N = N - (N @ n) * n
                if np.linalg.norm(N) > 1e-12:
                    N /= np.linalg.norm(N)
                    Wm = Wm - (1.0 - tangent_weight) * np.outer(N, N)
            r[row : row + 3] = -w * (Wm @ (np.cross(X, n) - pair_m[c, p]))
            for k in range(3):
                A[row : row + 3, k] = w * (Wm @ np.cross(np.cross(eye[k], X - pivot), n))
                A[row : row + 3, 3 + k] = w * (Wm @ np.cross(eye[k], n))
            for corner in range(3):
                v = faces[f, corner]
                for s in range(skin_index.shape[1]):
                    ws = skin_weight[v, s] * rim_bary[c, j, corner] * w
                    if ws <= 0:
                        continue
                    seg = skin_index[v, s]
                    Xs = T_segment[seg, :3, :3] @ rest_vertices[v] + T_segment[seg, :3, 3]
                    for jj in chain[seg]:
                        if jj < 0:
                            break
                        col = Wm @ np.cross(np.cross(axis_w[jj], Xs - point_w[jj]), n)
                        A[row : row + 3, 6 + jj] += ws * col
            used += 1
    return A, r, used


def solve_damped_numpy(A, rhs, used, theta, theta_prior, prior_weight, damping, damping_abs, max_step,
                       root_residual=None, root_weight=(0.0, 0.0)):
    """Reference of ``normal_equations`` + ``solve_damped`` for one problem.
    ``root_residual`` (6,): rotation vector to the predicted root rotation and the pivot's
    move to its predicted place; ``root_weight`` (rotation, translation)."""
    n = A.shape[1]
    s = 1.0 / max(used, 1)
    H = (A.T @ A) * s
    g = (A.T @ rhs) * s
    H[np.diag_indices(n)] = H[np.diag_indices(n)] * (1.0 + damping) + damping_abs
    J = n - 6
    H[6 + np.arange(J), 6 + np.arange(J)] += prior_weight
    g[6:] += prior_weight * (np.asarray(theta_prior) - np.asarray(theta))
    if root_residual is not None:
        wr = np.repeat(np.asarray(root_weight, float), 3)
        H[np.arange(6), np.arange(6)] += wr
        g[:6] += wr * np.asarray(root_residual, float)
    return np.clip(np.linalg.solve(H, g), -max_step, max_step)


def update_root_numpy(M, delta, pivot):
    """Reference of the root part of ``constraints.update_pose``."""
    Rw = geometry.exp_so3(delta[:3])
    out = np.eye(4)
    out[:3, :3] = Rw @ M[:3, :3]
    out[:3, 3] = Rw @ (M[:3, 3] - pivot) + pivot + delta[3:6]
    return out
