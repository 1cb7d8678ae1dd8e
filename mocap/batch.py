"""Batched tracking: several sequences of one camera rig advance together.

:class:`BatchTracker` runs the loop of :class:`~mocap.tracker.Tracker` (DESIGN section 3)
for ``slots`` sequences at once. Every device stage of a frame — posing, rasterisation,
rim extraction, correspondences, constraint rows, normal equations, solves, silhouette
agreement and the level-set segmentation — is one launch for all slots (the kernels take
a leading problem axis; the segmentation treats slots x cameras as cameras). On CUDA the
ICP iterations of a frame's schedule, for all slots, are one graph replay.

A queue feeds the slots: when a sequence ends, the next one starts in its slot, so a
headless run over many recorded sessions of different lengths keeps every slot busy.

What stays per sequence, on the host: reading the masks or images, the Fourier low-pass
contours (3.15), the camera plausibility check, and the rare sampling step, which runs
for the one sequence that needs it through a single-sequence :class:`Tracker` (the same
code as unbatched tracking). The results equal unbatched tracking but for one thing: the
ICP of a frame stops early once every slot's update is below ``tol`` (unbatched: once its
own is), so a slot may run a few more iterations of a converged fit.
With segmentation, the alternation of segmentation and ICP (Fig. 24) likewise stops when
every slot's silhouettes are stable.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .hostpool import ViewCache
from .tracker import (FrameHistory, _folder_frame, Tracker, TrackerConfig, TrackerError, TrackResult, _IcpState,
                      failed_frame_info, predict_pose)

__all__ = ["BatchTracker"]

log = logging.getLogger("mocap")

_DIAG_KEYS = ("iou", "prediction_iou", "pairs", "cameras_used", "iterations", "step", "sampled",
              "failed", "gated", "seconds")


@dataclass
class _Slot:
    """One sequence in progress."""

    index: int  # position in the input list
    sequence: object
    frames: list
    use_masks: bool
    out: object = None
    pos: int = 0  # next frame to track (index into frames)
    poses: list = field(default_factory=list)  # tracked (M, theta), for the prediction
    history: FrameHistory = field(default_factory=FrameHistory)
    rec: dict = field(default_factory=lambda: {k: [] for k in ("frames", "M", "theta", "centres")})
    diag: dict = field(default_factory=lambda: {k: [] for k in _DIAG_KEYS})
    start: tuple = None  # the first frame's pose
    rng: object = None  # the sampling step's random numbers, as a single tracker's
    fresh_background: bool = True  # its cameras' background model is still the previous sequence's
    trusted: tuple = None  # (frame, centres) of its last frame fitted at a plausible speed

    @property
    def done(self) -> bool:
        return self.pos >= len(self.frames)


class BatchTracker(_IcpState):
    """Tracks several sequences seen by the same cameras, ``slots`` at a time.

    Args:
        model: a ``BodyModel`` (``mocap.load_model``).
        cameras: the calibrated cameras every sequence was recorded with.
        slots: sequences advanced together (the batch size of every launch).
        config: a ``TrackerConfig`` (the same for every sequence).
        device: Warp device, e.g. "cpu" or "cuda:0".

    Example::

        bt = mocap.BatchTracker(mocap.load_model("full_body"), seqs[0].cameras, slots=16, device="cuda:0")
        results = bt.track(seqs, outs=[f"results/{i}" for i in range(len(seqs))])
    """

    def __init__(self, model, cameras, *, slots: int = 16, config: TrackerConfig | None = None, device="cpu"):
        from .model import Poser
        from .pose import ChainSolver
        from .render import NodeBuffer, RimBuffer

        if int(slots) < 1:
            raise TrackerError(f"slots must be >= 1, got {slots}")
        # the single-sequence tracker: checks the cameras, holds the model's cut plane,
        # fits first poses and runs the sampling step of one sequence
        # (one model serves every slot: the template's size and build, no per-sequence scale or
        # build fit)
        import dataclasses

        self.one = Tracker(model, cameras, config=dataclasses.replace(config or TrackerConfig(), fit_scale=False, fit_build=False),
                           device=device)
        one = self.one
        self.config, self.model, self.device = one.config, model, one.device
        self.start_errors = {}  # sequence index -> why it had no start (the last track())
        self.cameras, self.size = one.cameras, one.size
        cfg, dev = self.config, self.device
        B, C, J = int(slots), len(self.cameras), model.n_joints
        self.slots = B
        self.poser = Poser(model, device=dev, batch=B)
        self.nb = NodeBuffer(self.cameras, batch=B, device=dev)
        self.nb.attributes = False  # as the single tracker's: bary and node_id at the rim only
        self.dcams = self.nb.device_cameras
        self.rim = RimBuffer(self.nb, capacity=cfg.rim_capacity)
        self.solver = ChainSolver(self.poser, n_problems=B, n_cameras=C, image_capacity=cfg.image_capacity,
                                  rim_capacity=self.rim.capacity, options=cfg.solver)
        self.faces, self.vertex_segment = one.faces, one.vertex_segment
        self.raster_faces = one.raster_faces
        self.partial, self.pivot_rest = one.partial, one.pivot_rest
        self.cut = one.cut  # a partial model's cut plane (contour clipping)
        z = lambda *shape, dtype=wp.float32: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self.M_R, self.M_t, self.theta = z(B, dtype=wp.mat33), z(B, dtype=wp.vec3), z(B, J)
        self.M_R_prior, self.M_t_prior, self.theta_prior = z(B, dtype=wp.mat33), z(B, dtype=wp.vec3), z(B, J)
        self.cam_weight = z(B, C)
        self.img_pts = z(B, C, cfg.image_capacity, dtype=wp.vec2)
        self.img_count = z(B, C, dtype=wp.int32)
        w, h = self.size
        self.img_mask = z(B, C, h, w, dtype=wp.uint8)
        self.solver.set_silhouettes(self.img_mask, self.cut)
        self.overlap = z(B, C, 3, dtype=wp.int32)
        self._graph = None
        self._schedule = None  # the frame's ICP of all slots as one CUDA graph
        self._clip_scratch = None  # the partial model's clipping scratch (_clip_buffers)
        self._clip_slices = ViewCache()  # its per-camera views for the camera groups (_clip_levels)
        self._pool = None  # threads decoding the slots' frames (_reader_pool)
        self._ahead = {}  # (sequence index, frame position) -> future of its read, made a step early
        self._bg = None  # BackgroundModel of slots x cameras, when segmenting
        self._frame_cache = {}  # its results for the step's images (_IcpState._per_frame)

    def _icp(self, masks, n_iter, active, contours=None):
        """ICP rounds of every slot against its fixed silhouettes (B, C, H, W); ``contours``:
        their levels when already made (the reading threads', :meth:`_read`)."""
        one, B = self.one, self.slots
        live = np.asarray(active, bool).reshape(B, 1, 1, 1)
        if contours is None:
            sched, levels, lv = one._contour_levels(np.where(live, masks, 0), n_iter)
        else:
            sched, levels, lv = contours
        # a partial model clips every slot's levels on the device (ScheduleGraph.ops)
        return self._run_schedule(sched, levels, lv, active)

    def _first_levels(self, contours, live, shape):
        """The reading threads' levels of the live slots, stacked (B, C); a slot that is not
        live gets none (no contour: its rows stay empty, as its zeroed masks gave)."""
        from .lowpass import ContourLevels

        if not np.any(live):
            return None
        sched, levels, _ = contours[int(np.flatnonzero(live)[0])]
        empty = None if np.all(live) else self.one._contour_levels(np.zeros(shape, np.uint8), self.config.iterations)[2]
        return sched, levels, ContourLevels.stack([contours[b][2] if live[b] else empty for b in range(self.slots)])

    def _segment(self, images, live, refine=False):
        """Level-set silhouettes (B, C, H, W) of every slot's cameras in one call (slots x
        cameras as cameras), initialised from the device poses. Returns (masks, failed):
        where the batched call fails (a slot whose model is out of every view has an empty
        initial mask) each live slot is segmented alone and those that fail are marked."""
        from .segment import SegmentError

        self._pose_and_render()
        B, C = self.slots, len(self.cameras)
        init = np.array(self.nb.batched["mask"].numpy())  # 255 / 0, as Tracker._segment
        seg = self.one.segmenters()[1 if refine else 0]
        failed = np.zeros(B, bool)
        try:
            flat = init.reshape(B * C, *init.shape[2:])
            flat_images = images.reshape(B * C, *images.shape[2:])
            terms = None
            if self._bg is not None:
                # as Tracker._segment: the model grown into what is clearly not background,
                # the model's results made once a step
                flat, terms = self._background_inputs(self._bg, seg, flat_images, flat)
                init = flat.reshape(init.shape)
            res = seg.segment(flat_images, flat, background=self._bg, background_terms=terms,
                              phi=False)  # prior: the initial masks
            return res.masks.reshape(init.shape), failed
        except SegmentError:
            masks = np.zeros_like(init)
            for b in np.flatnonzero(live):
                try:
                    masks[b] = seg.segment(images[b], init[b], phi=False).masks
                except SegmentError as exc:
                    warnings.warn(f"slot {b}: {exc}; holding the predicted pose")
                    failed[b] = True
            return masks, failed

    def _background_for(self, slots, images):
        """The background model of every slot's cameras (slots x cameras as cameras, as the
        segmentation sees them), made on first use; a slot that took a new sequence starts
        afresh, from that sequence's ``background/`` images when it has them."""
        from .background import BackgroundModel

        cfg = self.config
        if not cfg.background_model:
            return
        # each sequence's empty-scene images are read once, when it enters its slot
        fresh = {}
        for b, s in enumerate(slots):
            if s is not None and s.fresh_background:
                s.fresh_background = False
                fresh[b] = getattr(s.sequence, "background_images", lambda: None)()
        sampled = {}
        if cfg.background_from_frames and any(e is None for e in fresh.values()):
            # without empty-scene images: frames sampled over the sequence, as Tracker does;
            # the device poses are the slots' predictions, a fresh slot's its start pose
            self._pose_and_render()
            start = self.nb.batched["face_id"].numpy() >= 0
            for b, e in fresh.items():
                if e is None:
                    sampled[b] = self.one._background_samples(slots[b].sequence, start[b])
        if (self._bg is None and not cfg.background_learn and all(e is None for e in fresh.values())
                and all(v is None for v in sampled.values())):
            return  # nothing to learn from (a model made later starts from nothing anyway)
        B, C = self.slots, len(self.cameras)
        _, _, h, w = images.shape[:4]
        channels = 3 if images.ndim == 5 else 1
        if self._bg is None:
            self._bg = BackgroundModel(B * C, h, w, channels, margin_px=cfg.background_margin_px,
                                       device=self.device)
        def learn(b, img, exclude):
            """Slot b's cameras learn ``img`` except ``exclude``; the other slots' learn nothing."""
            frame = np.zeros_like(images)
            frame[b] = img
            keep = np.ones((B, C, h, w), bool)
            keep[b] = exclude
            self._bg.update(frame.reshape(B * C, *images.shape[2:]), keep.reshape(B * C, h, w), margin=False)

        for b, empty in fresh.items():
            self._bg.reset(range(b * C, (b + 1) * C))
            for im in (() if empty is None else empty):
                learn(b, self.one._prepare_images(im), False)
            if empty is not None and len(empty):
                self._bg.empty_scene[b * C:(b + 1) * C] = True  # as add_empty marks a single tracker's
            for img, person in (sampled.get(b) or []):
                learn(b, img, self._bg.grown(person))  # the model's margin, as a single tracker's

    def _learn_background(self, images, masks, used, live):
        """Learn every live slot's used cameras from the frame, away from the person (the
        segmented and the model's silhouettes at the device poses)."""
        if self._bg is None or not self.config.background_learn:
            return
        B, C = self.slots, len(self.cameras)
        person = (masks > 0) | (self.nb.batched["face_id"].numpy() >= 0)
        person[~live] = True
        person[~np.asarray(used, bool)] = True
        self._bg.update(images.reshape(B * C, *images.shape[2:]), person.reshape(B * C, *person.shape[2:]))

    # ----------------------------------------------------------------------------------
    def _reader_pool(self):
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=min(8, self.slots), thread_name_prefix="mocap-batch-read")
        return self._pool

    def _read(self, slot, f):
        """Masks (C, H, W) or images (C, H, W[, 3]) of one slot's frame at tracking size, and
        for masks their first round's contour levels (traced here, on the reading thread:
        64 masks' tracing was ~19 ms of a 16-slot step's main thread on an H200's host)."""
        if slot.use_masks:
            masks = self.one._frame_masks(slot.sequence.masks(f))
            return masks, self.one._contour_levels(masks, self.config.iterations)
        return self.one._prepare_images(slot.sequence.frame(f)), None

    def _reads(self, slots) -> dict:
        """{slot index: future of :meth:`_read`} of every slot's current frame: the one read
        ahead in the previous step where there was one. The slots' next frames are submitted
        too, so that they are read while this step tracks (as :meth:`Tracker.track` reads
        ahead one frame)."""
        pool, ahead = self._reader_pool(), self._ahead
        reads = {}
        for b, s in enumerate(slots):
            if s is not None:
                fut = ahead.pop((s.index, s.pos), None)
                reads[b] = fut if fut is not None else pool.submit(self._read, s, s.frames[s.pos])
        for s in slots:
            if s is not None and s.pos + 1 < len(s.frames):
                ahead[(s.index, s.pos + 1)] = pool.submit(self._read, s, s.frames[s.pos + 1])
        return reads

    def _frame(self, slots):
        """Track the next frame of every slot in use (``slots``: list of _Slot or None).
        Slots without a sequence, or whose frame could not be read, shadow a live slot
        (its pose and silhouettes) with zero camera weight, so every launch keeps its shape."""
        one, cfg, model = self.one, self.config, self.model
        B, C = self.slots, len(self.cameras)
        t0 = time.perf_counter()
        preds = [None] * B
        data = [None] * B
        contours = [None] * B  # the masks' first-round levels, made by the reading threads
        failed = np.zeros(B, bool)
        active = np.array([s is not None for s in slots])
        # the slots' frames are decoded in parallel (OpenCV's reading releases the
        # interpreter lock; the batch's host time is mostly this and the contours), and each
        # slot's next frame is read while this step's device work runs (:meth:`_reads`)
        reads = self._reads(slots)
        for b, s in enumerate(slots):
            if s is None:
                continue
            preds[b] = predict_pose(model, s.poses, cfg.velocity_damping) if s.poses else s.start
            try:
                data[b], contours[b] = reads[b].result()
            except (OSError, ValueError) as exc:
                # one unreadable frame must not lose the run: hold the prediction
                warnings.warn(f"sequence {s.index}, frame {s.frames[s.pos]}: {exc}; holding the predicted pose")
                failed[b] = True
        live = active & ~failed
        segmenting = any(s is not None and not s.use_masks for s in slots)
        M = theta = iou = iou_pred = used = masks = None
        iters = 0
        if live.any():
            src = np.where(live, np.arange(B), int(np.flatnonzero(live)[0]))  # shadows
            shape = data[src[0]].shape
            for b in np.flatnonzero(live):
                if data[b].shape != shape:
                    raise TrackerError(f"sequence {slots[b].index}: frames of shape {data[b].shape}, the other "
                                       f"slots' are {shape}; batch sequences of one image format")
            Mp = np.stack([preds[k][0] for k in src])
            thp = np.stack([preds[k][1] for k in src])
            self._upload_poses(Mp, thp)
            self._set_prediction()
            stack = np.stack([data[k] for k in src])
            if segmenting:
                images = stack
                self._frame_cache = {}  # new images (_per_frame)
                self._background_for(slots, images)
                masks, bad = self._segment(images, live)
                failed |= bad
                live &= ~bad
            else:
                masks = stack
            self._pose_and_render()
            iou_pred = self._rendered_agreement(masks)
            on_device = True  # img_mask holds ``masks`` (the agreements and the rim rule read it)
            used = np.zeros((B, C), bool)
            for b in np.flatnonzero(live):
                one.history = slots[b].history
                used[b] = one._plausible_cameras(iou_pred[b])
            self._upload(self.cam_weight, used)
            rounds = max(1, cfg.segmentation_rounds) if segmenting else 1
            for r in range(rounds):
                if live.any():
                    if r > 0:  # re-segmented: the partial model's rim rule reads the new silhouettes
                        self._upload_masks(masks)
                        on_device = True
                    first = None
                    if r == 0 and not segmenting:
                        first = self._first_levels(contours, live, masks.shape[1:])
                    iters += self._icp(masks, cfg.iterations if r == 0 else max(5, cfg.iterations // 2), live, first)
                if r + 1 < rounds and live.any():
                    # Fig. 24: re-segment from the new poses until no silhouette changes
                    new, bad = self._segment(images, live, refine=True)
                    ok = live & ~bad
                    a, c = new[ok] > 0, masks[ok] > 0
                    change = 1.0 - (a & c).sum(axis=(2, 3)) / np.maximum((a | c).sum(axis=(2, 3)), 1)
                    masks[ok] = new[ok]
                    on_device = False
                    if np.all(change < cfg.segmentation_tol):
                        break
            M, theta = self._download_poses()
            self._pose_and_render()
            # the masks again only where re-segmenting changed them since their upload (a
            # 16-slot step's 64 masks are 20 MB)
            iou = self._rendered_agreement(masks, upload=not on_device)
            centres = self.poser.out.centres.numpy().astype(np.float64)  # posed by the agreement's render
            if segmenting:
                self._learn_background(images, masks, used, live)
            steps = self.solver.step_norm.numpy()
            pairs = self.solver.n_pairs.numpy()
        seconds = (time.perf_counter() - t0) / max(1, int(active.sum()))
        from .model import pose as pose_numpy

        for b, s in enumerate(slots):
            if s is None:
                continue
            f = s.frames[s.pos]
            if failed[b]:
                Mf, thf = preds[b]
                info = failed_frame_info(C)
                cf = pose_numpy(model, Mf, thf).centres
            else:
                Mf, thf, sampled, extra = M[b], theta[b], False, 0
                cf = centres[b]
                one.history, one._rng = s.history, s.rng
                if one._wants_sampling(iou[b], used[b]):
                    # the sampling step of this sequence alone, by the single-sequence code
                    one._upload_pose(Mp[b], thp[b])
                    one._set_prediction()
                    one._upload_pose(Mf, thf)
                    one._upload(one.cam_weight, used[b][None])
                    Mf, thf, iou[b], sampled, extra = one._sampling_step(masks[b], Mf, thf, iou[b], used[b], thp[b])
                    if sampled:
                        cf = pose_numpy(model, Mf, thf).centres
                gated = False
                fps = float(getattr(s.sequence, "fps", 30.0) or 30.0)
                if s.trusted is not None and s.poses and one._too_fast(cf, s.trusted, f, fps):
                    # implausibly fast (TrackerConfig.max_joint_speed): unlike Tracker.track,
                    # which fits such a frame again from the last pose first, the batch holds
                    # the last pose (a refit would cost every slot another ICP round)
                    warnings.warn(f"sequence {s.index}, frame {f}: the fit moved joints implausibly fast; "
                                  "holding the previous pose")
                    Mf, thf = s.poses[-1]
                    cf, gated = pose_numpy(model, Mf, thf).centres, True
                else:
                    s.trusted = (f, np.asarray(cf, np.float64))
                one._remember(iou_pred[b], iou[b], used[b], thf)
                info = {"iou": iou[b].copy(), "prediction_iou": iou_pred[b].copy(), "pairs": pairs[b].copy(),
                        "cameras_used": used[b].copy(), "iterations": iters + extra, "step": float(steps[b]),
                        "sampled": sampled, "gated": gated, "seconds": seconds}
            s.poses.append((Mf, thf))
            del s.poses[:-2]
            s.rec["frames"].append(_folder_frame(s.sequence, f))
            s.rec["M"].append(Mf)
            s.rec["theta"].append(thf)
            s.rec["centres"].append(cf)
            for k in _DIAG_KEYS:
                s.diag[k].append(bool(failed[b]) if k == "failed" else info[k])
            s.pos += 1

    def _result(self, slot) -> TrackResult:
        return TrackResult.from_records(self.model, slot.rec, slot.diag, fps=getattr(slot.sequence, "fps", 30.0),
                                        camera_names=[c.name for c in self.one.full_cameras])

    def _check_cameras(self, i, seq):
        cams = list(seq.cameras)
        mine = self.one.full_cameras
        if len(cams) != len(mine):
            raise TrackerError(f"sequence {i} has {len(cams)} cameras, the batch tracker {len(mine)}: "
                               "batch only sequences of one camera rig (one calibration)")
        for a, c in zip(mine, cams):
            same = (a.size == c.size and np.allclose(a.K, c.K, rtol=1e-6, atol=1e-6)
                    and np.allclose(a.R, c.R, atol=1e-6) and np.allclose(a.t, c.t, atol=1e-6)
                    and np.allclose(a.dist, c.dist, atol=1e-8))
            if not same:
                raise TrackerError(f"sequence {i}: camera {c.name!r} differs from the batch tracker's "
                                   f"{a.name!r}; batch only sequences of one calibration (make one "
                                   "BatchTracker per camera rig)")

    def track(self, sequences, *, inits=None, frames=None, use_masks=None, outs=None, progress=None,
              save_every: int = 25) -> list[TrackResult]:
        """Track ``sequences`` (``mocap.Sequence``), ``slots`` at a time; returns one
        ``TrackResult`` per sequence, in order, or None for a sequence whose start failed
        (no automatic start on its silhouettes, a bad initial pose): its error message is in
        :attr:`start_errors` (index -> message) and the other sequences are tracked.

        Args:
            inits: per sequence, what :meth:`Tracker.track` takes as ``init`` (None: its
                ground-truth first frame, else the automatic initial pose), or ``"auto"``
                for :meth:`Tracker.auto_initial_pose` whatever the sequence holds.
            frames: per sequence, its frame indices (default: all frames).
            use_masks: use the sequences' masks (default: where present); else segment.
            outs: per sequence, a results folder (or None); each is written every
                ``save_every`` frames of its sequence and when it ends, so an interrupted
                batch keeps what was done.
            progress: a callable ``progress(frames_done, frames_total)`` or None.
        """
        seqs = list(sequences)
        n = len(seqs)
        if n == 0:
            raise TrackerError("no sequences to track")

        def per(arg, name):
            if arg is None:
                return [None] * n
            arg = list(arg)
            if len(arg) != n:
                raise TrackerError(f"{name} has {len(arg)} entries for {n} sequences")
            return arg

        inits, frame_lists, outs = per(inits, "inits"), per(frames, "frames"), per(outs, "outs")
        pending = []
        for i, seq in enumerate(seqs):
            self._check_cameras(i, seq)
            fl = list(range(seq.n_frames)) if frame_lists[i] is None else list(frame_lists[i])
            if not fl:
                raise TrackerError(f"sequence {i}: no frames to track")
            has = getattr(seq, "has_masks", False)
            um = has if use_masks is None else bool(use_masks)
            if um and not has:
                raise TrackerError(f"sequence {i}: use_masks=True but it has no masks/ folder")
            pending.append(_Slot(index=i, sequence=seq, frames=fl, use_masks=um, out=outs[i],
                                 rng=np.random.default_rng(self.config.seed)))
        if len({s.use_masks for s in pending}) > 1:
            raise TrackerError("some sequences have masks and some not: batch them separately, or pass "
                               "use_masks=False to segment them all")
        total = sum(len(s.frames) for s in pending)
        self.start_errors = {}
        queue = list(reversed(pending))
        slots = [None] * self.slots
        results = [None] * n
        done_frames = 0

        def refill():
            for b in range(self.slots):
                while slots[b] is None and queue:
                    s = queue.pop()
                    init = inits[s.index]
                    try:
                        if isinstance(init, str) and init == "auto":
                            s.start = self.one.auto_initial_pose(s.sequence, s.frames[0])
                        else:
                            s.start = self.one.initial_pose(s.sequence, init, s.frames[0])
                    except TrackerError as exc:
                        # one session without a start does not stop the others
                        self.start_errors[s.index] = str(exc)
                        log.warning("sequence %d (%s): no start, not tracked: %s", s.index,
                                    getattr(s.sequence, "path", "?"), exc)
                        continue
                    slots[b] = s

        try:
            refill()
            while any(s is not None for s in slots):
                self._frame(slots)
                for b, s in enumerate(slots):
                    if s is None:
                        continue
                    done_frames += 1
                    if s.out is not None and (s.done or s.pos % save_every == 0):
                        self._result(s).save(s.out)
                    if s.done:
                        results[s.index] = self._result(s)
                        slots[b] = None
                if progress is not None:
                    progress(done_frames, total)
                refill()
        except BaseException:
            for s in slots:  # the frames done stay on disk
                if s is not None and s.out is not None and s.rec["frames"]:
                    self._result(s).save(s.out)
            raise
        finally:
            for fut in self._ahead.values():  # reads ahead of an interrupted run
                fut.cancel()
            self._ahead.clear()
        return results
