"""The tracking loop (paper Fig. 13 and 24; DESIGN section 3).

Per frame, all cameras at once:

1. predict the pose from the previous frames (constant velocity, damped);
2. image silhouettes: given masks, or level-set segmentation (4.19, 4.20) initialised from
   the model projected at the predicted pose;
3. cameras whose silhouette disagrees wildly with the prediction (a corrupted frame, paper
   Fig. 33) are skipped for this frame;
4. ICP with low-pass refinement: the image contours are band-limited by their Fourier series
   (3.15) with a cut-off that rises over the iterations (Fig. 12); every iteration poses the
   model, rasterises the node buffer (Fig. 11), re-extracts the rim (so self-occlusion is
   handled, 3.1.5), pairs rays and rim points (3.4) and takes one damped linear step of the
   kinematic chain (3.1.3, 3.2) — all as Warp launches without a host synchronisation;
5. segmentation and pose alternate (Fig. 24): the new pose initialises the next segmentation;
6. when the silhouettes still disagree, a sampling step scores perturbed hypotheses in one
   batched rasterisation and ICP continues from the best.

The loop state lives in Warp arrays; the host reads the pose once per ICP round.
"""

from __future__ import annotations

import copy
import json
import logging
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import warp as wp

from . import geometry
from .hostpool import ViewCache, camera_groups, run_parallel
from .kernels import constraints as ck
from .kernels import correspond as kk
from .lowpass import ContourLevels, harmonic_schedule
from .staging import HostUploads
from .pose import ChainSolver, SolverOptions

__all__ = ["TrackerConfig", "Tracker", "TrackResult", "TrackerError"]

log = logging.getLogger(__name__)


class TrackerError(ValueError):
    """Inputs the tracker cannot work with (cameras, image sizes, initial pose)."""


@dataclass
class FrameHistory:
    """What a tracker remembers of a sequence's recent frames: the per-camera agreement
    with the prediction (camera check), the mean final agreement (sampling trigger), and
    the last frame's joint angles (a sampling-step hypothesis)."""

    prediction_iou: list = field(default_factory=list)
    final_iou: list = field(default_factory=list)
    theta_prev: np.ndarray | None = None


@dataclass(frozen=True, kw_only=True)
class TrackerConfig:
    """Tracker options (keyword-only).

    Fields:
        iterations: ICP iterations per frame (DESIGN section 3: 25-40 for fast arms).
        harmonics_start: Fourier cut-off (harmonics) of the first ICP iteration (3.15).
        harmonics_growth: factor by which the cut-off rises per iteration (Fig. 12).
        harmonics_full: cut-off from which contours are used unfiltered.
        lowpass: False disables the low-pass schedule (contours always unfiltered).
        image_capacity: sampled image-contour points per camera.
        rim_capacity: rim points per camera.
        solver: options of the linear step (outlier threshold, damping, prior).
        tol: stop the ICP of a frame once every update is below this (rad / m), checked
            every third iteration once the schedule is at its last cut-off and outlier floor;
            0 runs the fixed count. On CUDA the rule runs inside the frame's graph (a
            conditional node, ``ScheduleGraph``; CUDA 12.4+, else the fixed count). The updates
            of a converged frame do not vanish: pairs change between iterations, and the
            largest component keeps jittering at 1e-3 to 1e-2. Measured (2026-12-18, bundled
            jumping jacks, CPU), 2e-4 -> 2e-3: upper_torso given masks 40 -> 21-36 iterations
            a frame, 1.15 -> 1.16 mm (elbow RMS 0.10 / 0.60 -> 0.13 / 0.63 deg); with
            segmentation 60-80 -> 18-44, 2.05 -> 2.07 mm; full_body unchanged (it never
            stops: more joints, more jitter); 4e-3 cost 0.1 mm.
        segmentation_rounds: most alternations of segmentation and ICP (Fig. 24) when no masks.
        segmentation_tol: ... stopped early once no camera's silhouette changes by more
            than this share (1 - IoU of two consecutive segmentations).
        segment_iterations: level-set iterations per segmentation when ``segment`` is None.
            Each round starts from the model projected at the round's pose, which is close
            (the prediction, then the fitted pose); further iterations drift into background
            of the person's colours more than they correct the model. Measured (2026-12-18,
            segmentation, noisy renders, mean joint error), 40 -> 15: bundled jumping jacks
            upper_torso 8 frames 2.84 -> 2.05 mm; full_body walking in front of a lab photo
            6.10 -> 4.71 mm (left elbow RMS 6.47 -> 3.63 deg); walking, girth 1.1, limbs
            1.05, 5.44 -> 4.86 mm; jumping jacks, girth 1.12, 2.67 -> 2.83 mm (elbow RMS
            0.97 / 1.33 -> 1.12 / 1.53 deg), within the run-to-run spread of ~0.3 mm.
        segment_refine_lambda: shape-term weight of the later segmentation rounds (the
            first round's is the segmenter's, 0.05). At 1.0 (the default until 2026-12-18)
            the pull reaches the data term's clip 4 px from the model's contour: those
            rounds returned the model's own silhouette, and ICP fitted the model to
            itself. On the Pose2Sim footage the legs, lost against the black walkway,
            were never found again: by frame 10 of 30 the model stood on its head (ankles
            at 1.1-1.5 m, neck 0.6 m), with a model/silhouette agreement of 0.93 (the
            silhouettes followed the model). Measured 2026-12-18 (CPU; Pose2Sim, 30
            frames, frames with the neck 0.3 m above the pelvis / a foot below 0.2 m):
            `mocap track`, 1.0: 8 / 8 of 30; 0.05: 30 / 15 and 27 / 16 in two runs (the
            feet up to 0.4 m up, legs bent under a trunk the build fit made x1.06-1.09 long);
            from a given start pose at the template's size, 1.0: 7 / 7 of 12; 0.05:
            30 / 30 of 30 (the arms followed, too). The price on synthetic renders (level set,
            full_body): bundled noisy jumping jacks, 8 frames, 1.49 -> 2.03 mm (elbow
            RMS 1.67 / 0.39 -> 2.25 / 0.63 deg); walking with arm swing in front of a lab
            photo, 12 frames, 4.71 -> 6.20 mm (3.63 / 3.39 -> 4.53 / 4.01 deg). 0.3 lay
            between (1.80 and 5.80 mm) and still lost the Pose2Sim legs in one run of two.
        segment_hist_margin: ... the level set's ``hist_margin`` when ``segment`` is None:
            pixels this close to the contour weigh less in the region histograms. The
            segmenter's default (8 px) guards an initial mask dilated by 10 px; the tracker
            starts from the predicted pose, a few pixels off, and at 8 px a forearm (~12 px
            wide) barely entered p1: its lit side went to a pastel background. Measured
            (full_body, noisy images; README): bundled jumping jacks, 8 frames, 8 -> 2 px:
            2.21 -> 1.77 mm, left elbow RMS 3.06 -> 1.95 deg (0 px: 1.54 mm); girth x1.12,
            20 frames: 3.11 -> 2.41 mm; walking in front of a lab photo, 12 frames: 6.47 ->
            6.10 mm (3 px 6.12, 0 px 6.19).
        segment_hole_threshold: ... the level set's ``hole_threshold`` when ``segment`` is
            None: 2 nats, the value every tracker measurement was made with (the segmenter's
            default, 0.5 nat since 2026-12-20, is for starts from a rough mask, whose closed
            gaps between arm and trunk or between the legs must be opened).
        segment_nu, segment_dt: ... the level set's curvature weight ``nu`` and time step
            ``dt`` when ``segment`` is None: 1.5 and 1.0, the values every tracker measurement
            was made with (the segmenter's defaults, 8 and 0.375 since 2026-12-20, hold a
            contour that starts 10 px out in clutter from leaking along it; the tracker's 15
            iterations from the prediction, a few pixels off, need the larger step).
        segment_local_weight: ... the level set's ``local_weight`` when ``segment`` is None:
            the share of the local region statistics in its data force (the segmenter's
            default, 0.75, is for starts from a rough mask; the tracker's start is the
            prediction). Measured (full_body, level set of the noisy images, 0 -> 1; README):
            walking in front of a lab photo, 12 frames, 6.20 -> 1.20 mm (left elbow RMS 4.53
            -> 0.20 deg); bundled jumping jacks, 8 frames, 2.03 -> 1.08 mm; the Pose2Sim
            footage, `mocap track`, trunk upright and a foot down in 27 and 16 of frames 0-29
            -> 30 and 30, 18 and 4 of frames 40-69 -> 30 and 30.
        segment: a ``SegmentConfig`` for the level set (None: its defaults with
            ``segment_iterations``, ``segment_hist_margin``, ``segment_local_weight``,
            ``segment_hole_threshold``, ``segment_nu`` and ``segment_dt``).
        camera_min_iou: a camera whose image silhouette overlaps the predicted model
            silhouette less than this is skipped for the frame (corrupted frame).
        camera_drop: ... and so is one whose agreement fell this much more than the other
            cameras' did, against its own recent median.
        velocity_damping: constant-velocity prediction factor (0 = constant pose).
        sampling: enable the sampling step (with two cameras or more).
        sampling_iou: run it when the mean final silhouette IoU is below this,
        sampling_drop: ... or more than this below its median over the recent frames (a
            limb lost in fast motion costs a few per cent of the IoU).
        n_hypotheses: pose hypotheses per sampling step, rendered in one batch.
        hypothesis_size: longer image side (pixels) at which hypotheses are scored.
        max_image_size: images (and cameras) are scaled down so that their longer side
            is at most this many pixels (the contours need no more).
        clip_to_model: for a partial model, drop the image contour of the parts it lacks
            (kernels ``faces_beyond_cut``, ``clip_to_cut`` and ``compact_clipped``, the first
            launches of the frame's graph; :func:`clip_contours_reference` states the rules).
        cut_margin: metres beyond the partial model's cut plane that image contour is kept
            (negative: contour up to that far inside the cut goes too). Measured at -0.1
            over five CMU motions with upper_torso: mean joint error 29.1 -> 24.6 mm and
            elbow RMS 45.2 -> 34.9 deg (sums over the motions), lower_body walking 9.2 ->
            8.0 mm; but the low-pass schedule then lost its edge from random starts (16 %
            against 20 % without it, 50 starts), so the default stays 0.03.
        cut_keep_px: ... and beyond it, image contour within this many pixels of a modelled
            part that is itself beyond the cut (a hanging hand) is kept too (0: off).
        cut_absent_depth, cut_absent_share: ... but a camera keeps all its contour when at
            most ``cut_absent_share`` of it lies more than ``cut_absent_depth`` metres beyond
            the cut (the image does not show the missing parts: upper_torso on a render of
            the upper torso, walking with arm swing, 40 frames: elbow RMS 12.6 / 0.9 ->
            see README).
        background_model: when segmenting a sequence with images of the empty scene
            (``background/<cam>/``), mix each camera's per-pixel background into the level
            set's background density (:mod:`mocap.background`).
        background_learn: ... and learn it further from the tracked frames, away from the
            person (without empty-scene images: from the frames alone). Off by default:
            measured on synthetic in-place motion it changed little (jumping jacks in front
            of a lab photo, full_body, 20 frames: 6.59 -> 6.27 mm), and on the Pose2Sim
            footage the mean model/silhouette agreement fell 0.891 -> 0.851 over 10 frames
            (a bystander and compression noise differ from the learnt colours and lean
            towards the person).
        background_margin_px: ... pixels around the segmented and the model's silhouettes
            that are not learnt (tracking-resolution pixels).
        background_from_frames: when segmenting a sequence without images of the empty scene,
            learn the background from frames sampled over the whole recording
            (:meth:`Tracker.background_from_frames`): a walking subject's surroundings are
            learnt from the frames they are elsewhere (Pose2Sim footage, 30 frames: the
            model no longer stays behind the walking subject; README, real footage); a
            subject who stays in place leaves the pixels next to them unlearnt (synthetic
            jumping jacks in front of a lab photo: the same errors with and without it).
        segment_grow_px: where a background model is known (``background_model``), the
            level set starts from (and is pulled towards) the model's silhouette grown by
            the pixels that are clearly not background (:meth:`BackgroundModel.foreground`)
            within this many pixels of it and connected to it (0: the model's silhouette
            alone). A limb the prediction lost (an arm raised quickly) is then inside the
            initial mask; from the model's silhouette alone the contour moves ~10 pixels a
            round and never reaches it (Pose2Sim footage, the raised arm of frames 19-29).
            Measured 2026-12-18: where the background behind the person is learnt, the
            raised arms of the Pose2Sim footage are outlined (frame 29, cam_03 and cam_04);
            a subject who stays in place leaves nothing learnt next to them and nothing
            changes (walking with arm swing in front of a lab photo: the same 6.20 mm with
            and without it; bundled jumping jacks 1.44 -> 1.49 mm with the 1.0 shape pull).
        max_joint_speed: a frame whose fit moves any joint centre faster than this (m/s,
            from the last frame fitted within it, at the sequence's fps) is implausible: it is
            fitted again from the previous frame's pose (no velocity), and if that moves as
            fast the previous pose is held (``TrackResult.diagnostics["gated"]``). 0: off.
            A fast wrist or foot (throws, kicks) reaches ~20 m/s; the level set's failures
            on real footage jump farther (Pose2Sim, 60 fps: an ankle 0.8 m up in one frame,
            48 m/s, after which the model stood on its head).
        max_body_speed: ... the same for the median of the centres' speeds (the whole body
            moving: sprinting is ~10 m/s).
        fit_scale: starting from joint centres (ground truth, ``--init-joints``, another
            system's output), also fit the subject's uniform body scale to the bone lengths
            between them and track the model scaled by it, so subjects taller or shorter
            than the template keep their joint centres (``TrackResult.body_scale``).
        scale_tolerance: ... scales within this of 1 keep the template.
        fit_build: fit the subject's build to the first frame's silhouettes before tracking
            (:meth:`Tracker.fit_build`): girth factors (trunk, arms, legs, head) and length
            factors (torso, arms, legs) of the (scaled) template, left and right alike, by
            a line search that re-fits the pose for every trial; kept only when the
            silhouette agreement improves (``TrackResult.build``). A heavier subject tracked
            with the template's build is otherwise pulled off (jumping jacks, girth x1.08 to
            x1.18: 10.7 mm mean joint error with the template, 1.1 mm with the true build).
        build_range: ... the (lowest, highest) factor searched. Up to x1.4: a subject of girth
            x1.3 (walking with arm swing, given masks, 40 frames) was capped at x1.25 (trunk and
            legs) with 6.5 mm mean joint error, elbow RMS 1.18 / 2.97 deg; searched to x1.4
            (found: legs x1.30, trunk x1.27, arms x1.21) 4.1 mm, 0.90 / 2.05 deg.
        build_band_px: ... for a partial model, image-silhouette pixels farther than this
            from the model's silhouette do not count (the legs an upper-body model lacks).
        build_iterations: ... ICP iterations re-fitting the pose for each trial build.
        build_rounds: ... with segmentation, at most this many alternations of segmenting
            the first frame from the current build and fitting the build to it.
        build_prior: ... agreement given up per segment group for a factor 10 % off 1
            (factors the silhouettes barely see stay near 1).
        build_min_gain: ... with segmentation, the mean IoU a trial build must gain to be
            taken (given masks: ``Tracker.BUILD_MIN_GAIN_MASKS``, 1e-4), at the line
            search's steps of ``Tracker.BUILD_GAIN_STEP`` (0.03) and more; a finer step needs
            proportionally less. Level-set
            silhouettes are noisier than the build makes a difference: the template's
            build on a lab photo, first frame, segmented
            silhouettes agreed 0.9311 with the torso x0.97 and x1.00 alike (given masks
            0.9811 against 0.9913), and took x0.97 (neck 15 mm off); a heavier trunk
            (girth x1.12) gains ~0.013 per 0.06 step on segmented silhouettes.
        cuda_graph: on CUDA, capture the ICP iterations of a frame's schedule as one graph
            (``ScheduleGraph``) and replay it per frame.
        cull_back_faces: the raster passes skip the model's back faces except where they may
            show through its openings (a partial model's cut; ``render.FrontFaces``): the
            same buffers, and back faces are half the raster's samples. False, or a mesh not
            wound consistently, draws every face from both sides. None (default): on (the
            CPU's ``raster_faces`` 2.45 -> 1.53-1.60 ms a launch, bench/NOTES.md section 55;
            an H100's 41.1-41.2 -> 36.8-37.0 us, the openings' box +0.4 us in the
            projection, section 57).
        levels_on_device: make the low-pass contour levels (3.15) by kernels on the
            tracker's device, straight into the ICP's buffers (``lowpass.ContourLevels``),
            instead of NumPy's FFT on the host; the boundaries are traced on the host either
            way. None (default): on CUDA only (4 cameras, 14 levels: 2.1 ms a round
            against the host FFTs' 8.1 ms on an H200 machine; a 16-slot batch step's 64
            masks 12 ms against 121 ms); the Warp CPU device's direct transform is slower
            than NumPy's FFT (~70-110 ms a frame against 16 ms). The points agree to float32
            rounding (bit-equal on the CPU device).
        seed: random seed of the sampling step.
    """

    iterations: int = 40
    harmonics_start: int = 12
    harmonics_growth: float = 1.2
    harmonics_full: int = 120
    lowpass: bool = True
    image_capacity: int = 600
    rim_capacity: int = 1500
    solver: SolverOptions = field(default_factory=SolverOptions)
    tol: float = 2e-3
    segmentation_rounds: int = 3
    segmentation_tol: float = 0.002
    segment_iterations: int = 15
    segment_refine_lambda: float = 0.05
    segment_hist_margin: float = 2.0
    segment_local_weight: float = 1.0
    segment_hole_threshold: float = 2.0
    segment_nu: float = 1.5
    segment_dt: float = 1.0
    segment: object = None
    camera_min_iou: float = 0.35
    camera_drop: float = 0.08
    velocity_damping: float = 0.5
    sampling: bool = True
    sampling_iou: float = 0.6
    sampling_drop: float = 0.02
    n_hypotheses: int = 24
    hypothesis_size: int = 256
    max_image_size: int = 700
    clip_to_model: bool = True
    cut_margin: float = 0.03
    cut_keep_px: float = 4.0
    cut_absent_depth: float = 0.3
    cut_absent_share: float = 0.05
    background_model: bool = True
    background_learn: bool = False
    background_margin_px: float = 15.0
    background_from_frames: bool = True
    segment_grow_px: float = 60.0
    max_joint_speed: float = 25.0
    max_body_speed: float = 12.0
    cuda_graph: bool = True
    cull_back_faces: bool | None = None
    levels_on_device: bool | None = None
    fit_scale: bool = True
    scale_tolerance: float = 0.01
    fit_build: bool = True
    build_range: tuple = (0.75, 1.4)
    build_band_px: float = 12.0
    build_iterations: int = 10
    build_rounds: int = 3
    build_prior: float = 0.001
    build_min_gain: float = 0.002
    seed: int = 0

    def _cutoffs(self) -> list:
        """The low-pass cut-offs of the iterations (Fig. 12), whether or not ``lowpass``."""
        return harmonic_schedule(self.iterations, start=self.harmonics_start,
                                 growth=self.harmonics_growth, full=self.harmonics_full)

    def schedule(self) -> list:
        """The per-iteration Fourier cut-offs (None = unfiltered)."""
        return self._cutoffs() if self.lowpass else [None] * self.iterations

    def floors(self, n: int | None = None) -> list:
        """The outlier floor (pixels) of each iteration (``SolverOptions.floors``); ``n``: of
        the last ``n`` iterations, as a shorter round runs the schedule's tail. The same
        with ``lowpass`` off, so that the low-pass comparison changes only the contours."""
        f = self.solver.floors(self._cutoffs())
        return f if n is None or n >= len(f) else f[len(f) - n:]


def _folder_frame(sequence, k) -> int:
    """The folder frame number of selected frame ``k`` (``k`` itself for a sequence-like
    object without ``frame_numbers``)."""
    numbers = getattr(sequence, "frame_numbers", None)
    return int(k) if numbers is None else int(numbers[int(k)])


@dataclass
class TrackResult:
    """Per-frame results of :meth:`Tracker.track`.

    Fields:
        frames: (F,) int frame numbers in the sequence folder (``Sequence.frame_numbers``
            of the tracked frames: with ``--frames 50:62`` they are 50..61, as in the
            ground-truth files and the recording), written in every results file.
        M: (F, 4, 4) float64 root motion per frame.
        theta: (F, J) float64 joint angles, radians.
        centres: (F, N, 3) float64 joint centres, world metres.
        centre_names: names of the N centres.
        dof_names: joint DOF names (J).
        model_name: the body model.
        fps: frames per second of the sequence.
        diagnostics: dict of per-frame arrays: iou (F, C) silhouette agreement (IoU, or for
            a partial model the share of the model silhouette inside the image's), pairs (F, C), cameras_used (F, C),
            prediction_iou (F, C) the same for the predicted pose (camera plausibility),
            iterations (F,), step (F,) last update size, sampled (F,) bool, failed (F,)
            bool, gated (F,) bool (the fit moved implausibly fast and the previous pose was
            held, ``TrackerConfig.max_joint_speed``), seconds (F,).
        camera_names: names of the C cameras.
        model: the ``BodyModel`` tracked (not saved; needed for ``motion.bvh``).
        body_scale: the uniform scale of the template fitted to the subject (``fit_scale``).
        build: the subject's build fitted on top of that scale (``fit_build``):
            ``{"girth": {segment: factor}, "length": {segment: factor}}``, empty when the
            template's build was kept.
    """

    frames: np.ndarray
    M: np.ndarray
    theta: np.ndarray
    centres: np.ndarray
    centre_names: list
    dof_names: list
    model_name: str
    fps: float
    diagnostics: dict
    camera_names: list
    model: object = None
    body_scale: float = 1.0
    build: dict = field(default_factory=dict)

    @classmethod
    def from_records(cls, model, rec: dict, diag: dict, *, fps, camera_names, body_scale: float = 1.0,
                     build=None) -> "TrackResult":
        """Build from per-frame lists: ``rec`` {frames, M, theta, centres}, ``diag`` {name: [...]}."""
        return cls(
            frames=np.array(rec["frames"], int), M=np.array(rec["M"]).reshape(-1, 4, 4),
            theta=np.array(rec["theta"]).reshape(-1, model.n_joints),
            centres=np.array(rec["centres"]).reshape(-1, len(model.centre_names), 3),
            centre_names=list(model.centre_names), dof_names=list(model.joint_names), model_name=model.name,
            fps=float(fps or 30.0), diagnostics={k: np.array(v) for k, v in diag.items()},
            camera_names=list(camera_names), model=model, body_scale=float(body_scale),
            build=dict(build or {}))

    @classmethod
    def load(cls, out) -> "TrackResult":
        """Read a results folder written by :meth:`save` (its pose.npz)."""
        path = Path(out) / "pose.npz"
        if not path.is_file():
            raise TrackerError(f"{path} not found: pass a results folder written by 'mocap track'")
        z = np.load(path, allow_pickle=False)
        diag = {k[5:]: z[k] for k in z.files if k.startswith("diag_")}
        return cls(frames=z["frames"], M=z["M"], theta=z["theta"], centres=z["centres"],
                   centre_names=[str(x) for x in z["centre_names"]],
                   dof_names=[str(x) for x in z["dof_names"]], model_name=str(z["model"]),
                   fps=float(z["fps"]), diagnostics=diag,
                   camera_names=[str(x) for x in z["camera_names"]],
                   body_scale=float(z["body_scale"]) if "body_scale" in z.files else 1.0,
                   build=json.loads(str(z["build"])) if "build" in z.files else {})

    def subject_model(self, template=None):
        """The body model that was tracked: ``template`` (default: the built-in model named
        ``model_name``) scaled by ``body_scale`` and reshaped by ``build``, as the tracker
        made it. The template alone is the wrong shape for a subject whose build was
        fitted (overlays drawn with it show a slimmer or shorter body than was tracked)."""
        if self.model is not None and template is None:
            return self.model
        from .model import load_model
        from .model.ik import reshape_model, scale_model

        model = template if template is not None else load_model(self.model_name)
        if abs(self.body_scale - 1.0) > 1e-9:
            model = scale_model(model, self.body_scale)
        if self.build:
            model = reshape_model(model, lengths=self.build.get("length") or None,
                                  girth=self.build.get("girth") or None)
        return model

    def joints(self) -> dict:
        """Joint centres as ``{name: (F, 3)}``."""
        return {n: self.centres[:, i] for i, n in enumerate(self.centre_names)}

    def summary(self) -> dict:
        d = self.diagnostics
        secs = np.asarray(d.get("seconds", []), float)
        return {
            "model": self.model_name,
            "body_scale": float(self.body_scale),
            "build": self.build,
            "frames": int(len(self.frames)),
            "fps_sequence": float(self.fps),
            "tracking_fps": float(len(secs) / secs.sum()) if secs.size and secs.sum() > 0 else None,
            "mean_iou": float(np.nanmean(d["iou"])) if len(self.frames) else None,
            "frames_sampled": [int(f) for f, s in zip(self.frames, d["sampled"]) if s],
            "frames_failed": [int(f) for f, s in zip(self.frames, d["failed"]) if s],
            "frames_gated": [int(f) for f, s in zip(self.frames, d.get("gated", [])) if s],
            "frames_with_skipped_cameras": [
                int(f) for f, u in zip(self.frames, d["cameras_used"]) if not np.all(u)
            ],
            "cameras": list(self.camera_names),
        }

    def save(self, out) -> Path:
        """Write the results folder of DESIGN section 5: joints.csv, angles.csv, pose.npz,
        summary.json, and the motion files markers.trc and angles.mot (OpenSim),
        motion.json, and motion.bvh (when the model is known)."""
        from .evaluate import anatomical_angles, write_angles_csv, write_joints_csv
        from .io.opensim import write_mot, write_trc

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_joints_csv(out / "joints.csv", self.joints(), self.frames)
        write_angles_csv(out / "angles.csv",
                         {n: np.degrees(self.theta[:, j]) for j, n in enumerate(self.dof_names)},
                         self.frames)
        np.savez_compressed(
            out / "pose.npz", frames=self.frames, M=self.M, theta=self.theta, centres=self.centres,
            centre_names=np.array(self.centre_names), dof_names=np.array(self.dof_names),
            model=self.model_name, fps=self.fps, camera_names=np.array(self.camera_names),
            body_scale=self.body_scale, build=json.dumps(self.build),
            **{f"diag_{k}": np.asarray(v) for k, v in self.diagnostics.items()},
        )
        with open(out / "summary.json", "w") as fh:
            json.dump(self.summary(), fh, indent=2)
        if len(self.frames):
            write_trc(out / "markers.trc", self.joints(), self.fps, frames=self.frames)
            cols = {n: np.degrees(self.theta[:, j]) for j, n in enumerate(self.dof_names)}
            cols.update(anatomical_angles(self.joints()))
            write_mot(out / "angles.mot", cols, self.fps, frames=self.frames)
            from .io.motion_json import write_motion_json

            write_motion_json(out / "motion.json", self.joints(), self.fps, frames=self.frames, angles=cols)
            if self.model is not None:
                from .io.bvh import write_bvh
                from .model.retarget import poses_to_bvh

                write_bvh(out / "motion.bvh", poses_to_bvh(self.model, self.M, self.theta, fps=self.fps))
        return out


def _overlap_parts(device, batch: int = 1) -> int:
    """Threads a pixel row of ``silhouette_overlap``: on CUDA 8 for one problem (a thread a
    row walked 656 pixels in turn: 90 -> 54 us a launch on an H100), fewer for a batch (16
    problems' 8 parts a row contended on their atomics: 105 -> 379 us), 1 on the CPU (a
    thread's dispatch is its cost there); bench/NOTES.md section 51."""
    return max(1, 8 // max(int(batch), 1)) if device.is_cuda else 1


def predict_pose(model, hist, velocity_damping: float):
    """The prediction of the next frame from the tracked ones ``hist`` [(M, theta), ...]:
    damped constant velocity (DESIGN section 3 step 1), joint angles clamped to the limits."""
    if len(hist) >= 2 and velocity_damping > 0:
        (M1, t1), (M0, t0) = hist[-1], hist[-2]
        a = velocity_damping
        dM = geometry.exp_twist(a * geometry.log_twist(M1 @ geometry.invert(M0)))
        lim = np.asarray(model.joint_limits, np.float64)
        return dM @ M1, np.clip(t1 + a * (t1 - t0), lim[:, 0], lim[:, 1])
    return hist[-1]


def failed_frame_info(n_cameras: int) -> dict:
    """Diagnostics of a frame that could not be read (its predicted pose is held)."""
    C = n_cameras
    return {"iou": np.full(C, np.nan), "prediction_iou": np.full(C, np.nan), "pairs": np.zeros(C, int),
            "cameras_used": np.zeros(C, bool), "iterations": 0, "step": np.nan, "sampled": False, "gated": False,
            "seconds": 0.0}


def spread_frames(sequence, n_samples: int = 25) -> list[int]:
    """Indices of up to ``n_samples`` frames spread evenly over the sequence."""
    return [int(i) for i in np.unique(np.linspace(0, sequence.n_frames - 1,
                                                  min(n_samples, sequence.n_frames)).astype(int))]


def grow_into_foreground(init, foreground, radius: float) -> np.ndarray:
    """``init`` ((C, H, W), nonzero inside: the model's silhouettes) grown by the pixels of
    ``foreground`` ((C, H, W) bool) within ``radius`` pixels of it and connected to it
    (8-connected, after removing single-pixel speckle from ``foreground``); (C, H, W) uint8,
    255 inside. Foreground away from the model (a bystander, a moved chair) stays out.

    The cameras are independent: they run side by side on the host pool (OpenCV releases
    the interpreter lock), a frame's segmentation rounds call this once each (bench/NOTES.md
    section 53)."""
    init = np.asarray(init)
    fg = np.asarray(foreground, bool)
    if fg.shape != init.shape:
        raise TrackerError(f"foreground of shape {fg.shape} for silhouettes of shape {init.shape}")
    out = np.empty(init.shape, np.uint8)
    groups = camera_groups(wp.get_device("cpu"), init.shape[0])  # host threads, whatever the device

    def group(c0, c1):
        for c in range(c0, c1):
            _grow_camera(init[c], fg[c], float(radius), out[c])

    run_parallel([lambda g=g: group(*g) for g in groups])
    return out


_K3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))


def _grow_camera(init, fg, radius: float, out) -> None:
    """One camera of :func:`grow_into_foreground`, written into ``out`` (H, W) uint8."""
    model_full = np.greater(init, 0, out=out.view(bool))  # 0 / 1, made 0 / 255 below
    x0, y0, w, h = cv2.boundingRect(out)
    if radius > 0 and w > 0:
        H, W = init.shape
        # every pixel that can join lies within radius of the model: work in the model's box
        # grown by the radius and the 3 x 3 opening's reach (the same result as on the whole
        # image: the box holds every pixel of the components and each distance's path)
        grow = int(np.ceil(radius)) + 3
        y1, x1 = min(y0 + h + grow, H), min(x0 + w + grow, W)
        y0, x0 = max(y0 - grow, 0), max(x0 - grow, 0)
        model = model_full[y0:y1, x0:x1]
        box = out[y0:y1, x0:x1]  # 0 / 1
        f = cv2.morphologyEx(np.ascontiguousarray(fg[y0:y1, x0:x1]).view(np.uint8), cv2.MORPH_OPEN, _K3)
        outside = cv2.compare(box, 0, cv2.CMP_EQ)
        near = (cv2.distanceTransform(outside, cv2.DIST_L2, 3) <= radius).view(np.uint8)
        joined = cv2.bitwise_or(cv2.bitwise_and(f, near), box)
        n, lab = cv2.connectedComponents(joined, connectivity=8)
        keep = np.zeros(n, np.uint8)
        keep[lab[model]] = 1
        keep[0] = 0
        np.take(keep, lab, out=box, mode="clip")  # the model's pixels are in kept components
    out *= np.uint8(255)


def scene_samples(sequence, n_samples: int = 25) -> list:
    """Images (C, H, W, 3) of up to ``n_samples`` frames spread over the whole recording
    (:meth:`mocap.sequence.Sequence.recorded_frame`, the frames outside a ``frames=``
    selection included), or over the selected frames of a sequence that cannot read the
    others. The static scene is learnt from them: within a short selection a subject who
    stays in place is in most of the frames, and a median over them learns the subject
    (Pose2Sim footage, frames 70-99: the median-background silhouettes lost the trunk).
    The recording's frames only, not half of them from the selection: a median needs most
    samples to show the background at a pixel."""
    total = int(getattr(sequence, "n_recorded", 0) or 0)
    if total <= sequence.n_frames or not hasattr(sequence, "recorded_frame"):
        return [sequence.frame(i) for i in spread_frames(sequence, n_samples)]
    numbers = np.unique(np.linspace(0, total - 1, min(n_samples, total)).astype(int))
    return [sequence.recorded_frame(int(n)) for n in numbers]


def _floor_point(V) -> np.ndarray:
    """The point below the centroid of vertices ``V`` (N, 3) at their lowest height: where the
    automatic start stands a posed model, and scales it about."""
    V = np.asarray(V, np.float64)
    return np.array([V[:, 0].mean(), V[:, 1].mean(), V[:, 2].min()])


def median_background(sequence, n_samples: int = 25) -> np.ndarray:
    """(C, H, W, 3) per-pixel median of the images of :func:`scene_samples`."""
    return np.median(np.stack(scene_samples(sequence, n_samples)).astype(np.int16), axis=0)


def median_foreground(sequence, frame: int, *, n_samples: int = 25, threshold: float = 30.0, background=None,
                      kernel: int = 5, close_iterations: int = 3, grow: bool = False):
    """(C, H, W) uint8 foreground of ``frame``: pixels whose colour differs from the
    per-pixel median over ``n_samples`` frames spread over the sequence (or ``background``,
    from :func:`median_background` or images of the empty scene) by more than ``threshold``
    grey levels, cleaned by a morphological opening and ``close_iterations`` closings with a
    ``kernel`` px square and kept to the largest connected blob per camera. A static-camera
    heuristic for real footage. The closing fills holes where the person's colours are the
    background's, and also gaps: three 5 px closings merged an arm hanging beside the trunk
    with it (synthetic, 656 x 490, against an empty-scene background: IoU 0.92-0.97 with the
    true masks, the start folded the arm into the trunk; two 3 px closings 0.96-0.98).

    ``grow``: hysteresis for a background of the empty scene, whose difference elsewhere is
    the pixel noise: the pixels over ``threshold`` are the seeds, and the foreground grows
    from them into the connected pixels over a lower threshold, three times the camera's
    median difference (the noise: most of the image is background), at least 10 and at most
    ``threshold``. Dark trousers over a dark treadmill (synthetic, a lab photo, noise 4)
    differ by 22-30 grey levels in a tenth of the body's pixels, the background by at most
    17 in 99.9 % of its own: the fixed threshold lost the shanks (IoU 0.69-0.74, and the start
    knelt: ankles 0.7 m off); with the growth 0.97-0.98, the start 14 mm off (134 mm
    before) and that 40-frame run 3.1 mm (128 mm). A noisy camera (median difference over
    8) is differenced after a 1 px Gaussian smoothing (noise 8 over the lab photo: IoU
    0.37-0.77 -> 0.91-0.92)."""
    bg = median_background(sequence, n_samples) if background is None else background
    img = np.asarray(sequence.frame(frame), np.int16)
    diff = np.abs(img - bg).max(axis=-1)
    out = np.zeros(diff.shape, np.uint8)
    k = np.ones((int(kernel), int(kernel)), np.uint8)
    def smooth(x):
        return cv2.GaussianBlur(np.asarray(x, np.float32), (0, 0), 1.0)

    for c in range(diff.shape[0]):
        d = diff[c]
        if grow and np.median(d) > 8.0:
            # a noisy camera (median difference over 8, a noise sigma over ~6): the difference of
            # the images smoothed by a 1 px Gaussian, whose noise is ~3x less, at the cost of
            # ~1 px of the outline (which costs more than it gains on a quiet camera)
            d = np.abs(smooth(img[c]) - smooth(bg[c])).max(axis=-1)
        m = (d > threshold).astype(np.uint8)
        if grow:
            low = float(np.clip(3.0 * np.median(d), 10.0, threshold))
            weak = (d > low).astype(np.uint8)
            n, lab = cv2.connectedComponents(weak, connectivity=8)
            seeded = np.zeros(n, bool)
            seeded[np.unique(lab[m > 0])] = True
            seeded[0] = False
            m = seeded[lab].astype(np.uint8)
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, k, iterations=int(close_iterations))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(m)
        if n > 1:
            big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
            m = (lab == big).astype(np.uint8)
        out[c] = m * 255
    return out


def _mask_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(C,) intersection over union of the nonzero pixels of two (C, H, W) mask stacks (0
    where both are empty). uint8 masks by OpenCV (the minimum is nonzero where both are,
    the maximum where either is): NumPy's boolean passes and sums took ~3 ms a comparison
    on the card's host (bench/NOTES.md section 57)."""
    from .segment import count_mask_pixels

    a, b = np.asarray(a), np.asarray(b)
    if a.dtype == b.dtype == np.uint8 and a.shape == b.shape and a.ndim == 3:
        inter = count_mask_pixels(np.minimum(a, b)).astype(np.float64)
        union = count_mask_pixels(np.maximum(a, b)).astype(np.float64)
    else:
        p, q = a > 0, b > 0
        inter, union = (p & q).sum(axis=(1, 2)), (p | q).sum(axis=(1, 2))
    return inter / np.maximum(union, 1)


def _resize_mask(mask, size):
    w, h = size
    if mask.shape[1] == w and mask.shape[0] == h:
        return (mask > 0).astype(np.uint8) * 255
    return (cv2.resize((mask > 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) >= 0.5).astype(np.uint8) * 255


def clip_contours_reference(cameras, pts, cnt, M, cut, config, vertices, face_id, faces):
    """NumPy reference of a partial model's contour clipping (kernels ``faces_beyond_cut``,
    ``clip_to_cut``, ``compact_clipped``), in place on contour levels (L, C, NI, 2) and
    counts (L, C) of one problem.

    Drops image-contour points of body parts a partial model does not have (the legs below
    ``upper_torso``'s cut, the trunk above ``lower_body``'s): a point goes when its ray
    passes the body's vertical axis (model frame, the pose ``M``) beyond the cut plane
    ``cut = (z_cut, side)`` by more than ``config.cut_margin``, unless it lies within
    ``config.cut_keep_px`` pixels (a disc) of the projection of a modelled face that is
    itself beyond the cut (a hand hanging below the waist; ``vertices`` (V, 3) posed and
    ``face_id`` (C, H, W) are that pose's render). Without the first rule a hanging hand
    merged with the thigh in the image pulls the arm towards the leg's contour; without the
    second the hand loses its own contour and the elbow straightens (measured on jumping
    jacks, arms down: elbow flexion 12-17 deg against 29.5 deg true). A camera keeps all its
    contour when at most ``config.cut_absent_share`` of its points (over every level) pass
    more than ``config.cut_absent_depth`` beyond the cut: a silhouette without the missing
    parts (a person behind a desk, a partial render); legs reach a metre below the hips, a
    hanging hand does not reach that depth."""
    z_cut, side = cut
    M = np.asarray(M, np.float64)
    Rt = M[:3, :3].T
    r = int(round(config.cut_keep_px))
    near_part = None
    if r > 0:
        z = (np.asarray(vertices, np.float64) - M[:3, 3]) @ M[:3, :3][:, 2]
        beyond = side * (z[np.asarray(faces)].mean(axis=1) - z_cut) < -config.cut_margin
        lut = np.concatenate([beyond, [False]])
        part = lut[np.where(face_id >= 0, face_id, len(beyond))].astype(np.uint8)
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        disc = (xx * xx + yy * yy <= r * r).astype(np.uint8)
        near_part = np.stack([cv2.dilate(q, disc, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
                              for q in part])
    L, C, NI = pts.shape[:3]
    slot = np.arange(NI)[None, :] < cnt[:, :, None]  # (L, C, NI) filled entries
    for c, cam in enumerate(cameras):
        valid = slot[:, c]
        if not valid.any():
            continue
        p = pts[:, c][valid].astype(np.float64)
        o = Rt @ (cam.center - M[:3, 3])  # camera centre, model frame
        n, _ = cam.pixel_rays(p)
        d = n @ Rt.T  # model-frame directions
        dxy = np.maximum(np.sum(d[:, :2] ** 2, axis=1), 1e-12)
        s = -(d[:, :2] @ o[:2]) / dxy
        h = side * (o[2] + s * d[:, 2] - z_cut)
        keep = h >= -config.cut_margin
        if (h < -config.cut_absent_depth).sum() <= config.cut_absent_share * len(h):
            continue
        if near_part is not None:
            hgt, wid = near_part.shape[1:]
            q = np.rint(p).astype(int)
            keep |= near_part[c, np.clip(q[:, 1], 0, hgt - 1), np.clip(q[:, 0], 0, wid - 1)]
        full = np.zeros((L, NI), bool)
        full[valid] = keep
        for li in range(L):
            kk_ = int(full[li].sum())
            pts[li, c, :kk_] = pts[li, c][full[li]]
            cnt[li, c] = kk_


class ScheduleGraph:
    """The ICP iterations of a frame's whole low-pass schedule as one CUDA graph.

    Before the frame, the image contours of every level ((L, B, C, NI) points and (L, B, C)
    counts) are uploaded in one copy; the graph copies a level into the solver's image
    buffers where the schedule moves to it, computes its rays (3.1.1) and runs the ICP
    iterations, so a frame's ICP is one graph launch and needs no host synchronisation.
    One graph per distinct schedule (the first round's and the shorter later rounds').

    The stop rule (``TrackerConfig.tol``) runs on the device too (``icp_continue``): the
    schedule's iterations up to its first check are launched in turn, the rest is a loop of
    one iteration and the rule, which a graph holds as a conditional while node
    (``wp.capture_while``; CUDA 12.4+, else the graph runs the whole schedule). Eager runs
    (the CPU device) take the same loop, the rule read from host memory.

    ``owner`` (a ``Tracker`` or ``BatchTracker``) provides ``img_pts``, ``img_count``,
    ``solver``, ``dcams``, ``device`` and ``_iteration()``.
    """

    def __init__(self, owner, n_levels: int):
        self.owner = owner
        B, C = owner.img_count.shape
        NI = owner.img_pts.shape[2]
        dev = owner.device
        self.pts = wp.zeros((n_levels, B, C, NI), dtype=wp.vec2, device=dev)
        self.count = wp.zeros((n_levels, B, C), dtype=wp.int32, device=dev)
        self._host_pts = np.zeros((n_levels, B, C, NI, 2), np.float32)
        self._host_count = np.zeros((n_levels, B, C), np.int32)
        self._scratch = {}  # the device levels' work buffers (ContourLevels.write)
        self.graphs = {}
        # a partial model's clipping (_IcpState._clip_levels): scratch
        self.keep = wp.zeros((n_levels, B, C, NI), dtype=wp.int32, device=dev) if owner.cut is not None else None
        # the stop rule: the problems it waits for, the iterations run, the loop's condition
        self.active = wp.zeros(B, dtype=wp.int32, device=dev)
        self.counter = wp.zeros(1, dtype=wp.int32, device=dev)
        self.go = wp.zeros(1, dtype=wp.int32, device=dev)

    def upload(self, contours, active=None):
        """The levels' contours (a ``ContourLevels`` of (B, C) masks: made on the device when
        the owner's ``_levels_on_device()``, else its host arrays uploaded), and the problems
        whose updates the stop rule waits for (``active``: indices or a (B,) bool mask;
        default every problem)."""
        dev = self.owner.device
        if self.owner._levels_on_device():
            contours.write(self.pts, self.count, self._scratch)
        else:
            pts, cnt = contours.arrays()
            L = pts.shape[0]
            self._host_pts[:L], self._host_count[:L] = pts, cnt
            self.owner._upload(self.pts, self._host_pts)
            self.owner._upload(self.count, self._host_count)
        mask = np.ones(self.active.shape[0], np.int32)
        if active is not None:
            mask[:] = 0
            mask[np.asarray(active)] = 1
        self.owner._upload(self.active, mask)

    def first_check(self, sched, floors) -> int:
        """The iteration after which the stop rule is first asked: the first third one at
        the schedule's last cut-off whose outlier floor is down to the final one. From there
        on every iteration must be the same (the loop repeats one), and a check must be left
        before the end; else 0: the schedule runs whole."""
        tol, n = self.owner.config.tol, len(sched)
        if tol <= 0.0:
            return 0
        last, final = sched[-1], floors[-1]
        checks = [it for it in range(3, n + 1, 3) if sched[it - 1] == last and floors[it - 1] <= final]
        if not checks or checks[0] >= n:
            return 0
        k = checks[0]
        if any(sched[i] != last or floors[i] != final for i in range(k, n)):
            return 0
        return k

    def ops(self, sched, levels, floors=None, stop: bool = True, rendered: bool = False) -> int:
        """The launches of the schedule (what the graph holds), ``floors`` the outlier floor
        of each iteration (default ``TrackerConfig.floors``); with ``stop`` the iterations
        after :meth:`first_check` as the loop of the stop rule. Returns that first check
        (0: no loop; :meth:`iterations` tells how many ran). ``rendered``: the poser, node
        buffer and rim already hold the device pose's render (eager launches only: a graph
        renders its own start)."""
        o = self.owner
        if floors is None:
            floors = o.config.floors(len(sched))
        n = len(sched)
        k = self.first_check(sched, floors) if stop else 0
        if o.cut is not None:
            # a partial model drops the contour of the parts it lacks, for the frame's
            # starting pose, on the device (part of the graph); its render serves the
            # first iteration
            o._clip_levels(self.pts, self.count, self.keep, render=not rendered)
            rendered = True
        current = None
        for it, h in enumerate(sched[:k] if k else sched, start=1):
            li = levels.index(h)
            if li != current:
                wp.copy(o.img_pts, self.pts[li])
                wp.copy(o.img_count, self.count[li])
                o.solver.set_image_points(o.dcams, o.img_pts, o.img_count)
                current = li
            o._iteration(render=not rendered, floor_px=floors[it - 1])
            rendered = False
        if k:
            self._rule(k, n)
            wp.capture_while(self.go, self._loop_body, floor_px=floors[-1], n=n)
        return k

    def _rule(self, start: int, n: int):
        wp.launch(ck.icp_continue, dim=1,
                  inputs=[self.owner.solver.step_norm, self.active, wp.float64(self.owner.config.tol), start, n],
                  outputs=[self.counter, self.go], device=self.owner.device)

    def _loop_body(self, floor_px, n):
        self.owner._iteration(floor_px=floor_px)
        self._rule(0, n)

    def iterations(self, sched, k: int) -> int:
        """Iterations run by the last :meth:`ops` (or graph) that returned ``k``."""
        return int(self.counter.numpy()[0]) if k else len(sched)

    def run(self, sched, levels, contours, floors, active=None) -> int:
        """Upload the levels and launch the schedule's graph (captured on first use);
        returns the iterations run (a read-back where the stop rule can end it early)."""
        self.upload(contours, active)
        stop = wp.is_conditional_graph_supported()
        key = (tuple(sched), tuple(floors), stop)
        entry = self.graphs.get(key)
        if entry is None:
            # warm-up (module loads, buffers) outside the capture; the pose is put back
            o = self.owner
            saved = [wp.clone(a) for a in (o.M_R, o.M_t, o.theta)]
            if o.cut is not None:
                o._clip_buffers(*self.count.shape[1:])
            o._iteration()
            for a, b in zip((o.M_R, o.M_t, o.theta), saved):
                wp.copy(a, b)
            with wp.ScopedCapture(device=self.owner.device) as cap:
                k = self.ops(sched, levels, floors, stop)
            entry = self.graphs[key] = (cap.graph, k)
        graph, k = entry
        self.owner.solver.settle()
        wp.capture_launch(graph)
        return self.iterations(sched, k)


class _IcpState:
    """The device state of the silhouette ICP for ``B`` problems and what runs on it, shared
    by :class:`Tracker` (B = 1) and :class:`~mocap.batch.BatchTracker`. Subclasses set
    ``config``, ``device``, ``cameras``, ``size``, ``partial``, ``pivot_rest`` and the
    buffers: ``poser``, ``nb``, ``rim``, ``solver``, ``dcams``, ``faces``,
    ``vertex_segment``, the poses ``M_R``, ``M_t``, ``theta`` and their priors,
    ``cam_weight``, ``img_pts``, ``img_count``, ``img_mask``, ``overlap``, ``cut`` (a
    partial model's cut plane, or None), and ``_graph``, ``_schedule``, ``_clip_scratch``
    (None)."""

    def _per_frame(self, what, stamp, make):
        """What the background model makes of the frame's images (``what``: its foreground
        test, its level-set terms), made by ``make()`` once a frame: the rounds of the
        alternation (Fig. 24) segment the same images against the same model. One entry of
        each kind, the latest, kept in ``_frame_cache`` (which the owner empties when it
        uploads new images into the same buffer); a ``stamp`` that differs (another model,
        an update of it, other images, other bins) makes it again. One entry also suits the
        terms, which are the model's own buffer and overwritten by its next call."""
        entry = self._frame_cache.get(what)
        if entry is None or entry[0] != stamp:
            entry = self._frame_cache[what] = (stamp, make())
        return entry[1]

    def _background_inputs(self, bg, seg, images, init):
        """``init`` grown into ``bg``'s foreground of ``images`` (``segment_grow_px``) and
        ``bg``'s level-set terms for segmenter ``seg``, once a frame (:meth:`_per_frame`)."""
        stamp = (id(bg), bg._updates, id(images))
        if self.config.segment_grow_px > 0:
            # a limb the prediction lost is inside the start where the background is known
            fg = self._per_frame("foreground", stamp, lambda: bg.foreground(images))
            init = grow_into_foreground(init, fg, self.config.segment_grow_px)
        bins = seg.config.bins
        return init, self._per_frame("terms", stamp + (bins,), lambda: bg.terms(images, bins))

    def _upload(self, dst, src):
        """``src`` (NumPy) into the device array ``dst`` without a device allocation
        (:class:`~mocap.staging.HostUploads`, made on first use)."""
        up = self.__dict__.get("_uploads")
        if up is None:
            up = self._uploads = HostUploads()
        up.copy(dst, src)

    def _upload_poses(self, Ms, thetas):
        """Device poses from (B, 4, 4) root motions and (B, J) joint angles."""
        Ms = np.asarray(Ms, np.float64)
        self._upload(self.M_R, Ms[:, :3, :3])
        self._upload(self.M_t, Ms[:, :3, 3])
        self._upload(self.theta, np.asarray(thetas, np.float64))

    def _download_poses(self):
        """(B, 4, 4) root motions (float32 rotations re-orthonormalised) and (B, J) angles."""
        u, _, vt = np.linalg.svd(self.M_R.numpy().astype(np.float64))
        M = np.tile(np.eye(4), (self.M_R.shape[0], 1, 1))
        M[:, :3, :3] = u @ vt
        M[:, :3, 3] = self.M_t.numpy()
        return M, self.theta.numpy().astype(np.float64)

    def _set_prediction(self):
        """The device poses become the priors of the frame (temporal prior, root prior)."""
        self.theta_prior.assign(self.theta)
        self.M_R_prior.assign(self.M_R)
        self.M_t_prior.assign(self.M_t)

    def _pose_and_render(self):
        out = self.poser.pose_device(self.M_R, self.M_t, self.theta)
        self.nb.rasterize(out.vertices, self.raster_faces)
        self.rim.extract(self.vertex_segment)
        return out

    def _upload_masks(self, masks):
        """The image masks (B, C, H, W) into ``img_mask`` (read by the agreement counts and,
        during the ICP, by the partial model's rim rule)."""
        self._upload(self.img_mask, np.asarray(masks, np.uint8))

    def _rendered_agreement(self, masks, upload: bool = True) -> np.ndarray:
        """(B, C) agreement (:meth:`_agreement`) of the image masks (B, C, H, W) with what
        the node buffer holds; counted on the device, only the counts are read back.
        ``upload=False``: ``img_mask`` already holds these masks."""
        if upload:
            self._upload_masks(masks)
        return self._agreement(self._overlap_counts(masks.shape[0]))

    def _overlap_counts(self, batch: int = 1) -> np.ndarray:
        """(B, C, 3) ``silhouette_overlap`` counts of ``img_mask`` against the node buffer."""
        self.overlap.zero_()
        parts = _overlap_parts(self.device, batch)
        sl = self._clip_slices

        def count(c0, c1):
            # a camera's rows add only to its own counts: groups of cameras side by side on
            # the CPU's host threads (one group on CUDA)
            def cams(a):
                return sl(a, c0, c1, axis=1)

            wp.launch(kk.silhouette_overlap, dim=(batch, c1 - c0, self.size[1], parts),
                      inputs=[cams(self.img_mask), cams(self.nb.batched["face_id"]), parts],
                      outputs=[cams(self.overlap)], device=self.device)

        run_parallel([lambda g=g: count(*g) for g in self.nb._groups])
        return self.overlap.numpy()

    def _agreement(self, counts: np.ndarray) -> np.ndarray:
        """Silhouette agreement from ``silhouette_overlap`` counts (..., 3): the IoU for a
        whole-body model; for a partial model (cut below the pelvis or at the waist, whose
        image silhouette also shows the parts it does not model) the share of the model
        silhouette inside the image silhouette."""
        c = np.asarray(counts, np.float64)
        inter, union, area = c[..., 0], c[..., 1], c[..., 2]
        denom = (union - area + inter) if self.partial else union
        return np.where(denom > 0, inter / np.maximum(denom, 1), 0.0)

    def _clip_buffers(self, B, C):
        """Scratch of the clipping (made outside any graph capture)."""
        if self._clip_scratch is None or self._clip_scratch[0].shape != (B, len(self.faces)):
            self._clip_scratch = (wp.zeros((B, len(self.faces)), dtype=wp.uint8, device=self.device),
                                  wp.zeros((B, C), dtype=wp.int32, device=self.device))
        return self._clip_scratch

    def _clip_levels(self, pts, count, keep=None, render: bool = True):
        """Clip contour levels (L, B, C, NI) / (L, B, C) on the device for the device poses
        of a partial model (cut plane ``self.cut``): renders the poses (``render=False``:
        the node buffer holds their render), marks the faces beyond the cut and drops the
        image-contour points the model cannot explain (:func:`clip_contours_reference`
        states the rules). Launches only."""
        cfg = self.config
        z_cut, side = self.cut
        L, B, C, NI = pts.shape
        if keep is None:
            keep = wp.empty((L, B, C, NI), dtype=wp.int32, device=self.device)
        beyond, n_far = self._clip_buffers(B, C)
        out = self._pose_and_render() if render else self.poser.out
        dc = self.dcams
        wp.launch(kk.faces_beyond_cut, dim=(B, len(self.faces)),
                  inputs=[out.vertices, self.faces, self.M_R, self.M_t, float(z_cut), float(side), float(cfg.cut_margin)],
                  outputs=[beyond], device=self.device)
        n_far.zero_()
        sl = self._clip_slices

        def clip(c0, c1):
            # a camera's threads touch only its own points, pixels and far count: groups of
            # cameras side by side on the CPU's host threads (one group on CUDA)
            def on(axis):
                return lambda a: sl(a, c0, c1, axis=axis)

            rig, cams, lev = on(0), on(1), on(2)
            wp.launch(kk.clip_to_cut, dim=(L, B, c1 - c0, NI),
                      inputs=[lev(pts), lev(count), rig(dc["K"]), rig(dc["dist"]), rig(dc["R"]), rig(dc["center"]),
                              self.M_R, self.M_t, float(z_cut), float(side), float(cfg.cut_margin),
                              float(cfg.cut_absent_depth), cams(self.nb.batched["face_id"]), beyond,
                              int(round(cfg.cut_keep_px))],
                      outputs=[lev(keep), cams(n_far)], device=self.device)

        run_parallel([lambda g=g: clip(*g) for g in self.nb._groups])
        wp.launch(kk.compact_clipped, dim=(L, B, C), inputs=[keep, n_far, float(cfg.cut_absent_share)],
                  outputs=[pts, count, self.solver.unmodelled], device=self.device)

    def _iteration(self, render: bool = True, floor_px=None):
        """One ICP iteration (DESIGN section 3 step 4a-4f): launches only, no host sync.
        ``render=False``: the poser and the node buffer already hold the device pose's;
        ``floor_px``: the iteration's outlier floor (``TrackerConfig.floors``)."""
        out = self._pose_and_render() if render else self.poser.out
        rim = self.rim
        self.solver.step(self.dcams, self.img_count, rim.batched["points"], rim.batched["uv"], rim.batched["count"],
                         self.nb.batched["face_id"], self.nb.batched["bary"], self.cam_weight,
                         out.R_post, out.t_post, out.solver_axes, out.points, self.pivot_rest,
                         self.theta, self.theta_prior, self.M_R, self.M_t, out.vertices,
                         self.M_R_prior, self.M_t_prior, floor_px)

    def capture_iteration(self):
        """Capture one ICP iteration as a CUDA graph (after one eager warm-up iteration, so
        every buffer exists); later iterations replay it. Returns the graph, or None where
        Warp cannot capture (CPU device)."""
        if not self.device.is_cuda:
            return None
        if self._graph is None:
            self._iteration()  # warm-up: allocations and module loads happen outside capture
            with wp.ScopedCapture(device=self.device) as cap:
                self._iteration()
            self._graph = cap.graph
        return self._graph

    def iterate(self):
        """Run one ICP iteration: a CUDA-graph replay on CUDA (when enabled), else eager."""
        if self.device.is_cuda and self.config.cuda_graph:
            graph = self.capture_iteration()
            self.solver.settle()
            wp.capture_launch(graph)
        else:
            self._iteration()

    def schedule_graph(self) -> ScheduleGraph:
        """The frame's ICP as one CUDA graph (:class:`ScheduleGraph`), made on first use."""
        if self._schedule is None:
            self._schedule = ScheduleGraph(self, len(dict.fromkeys(self.config.schedule())))
        return self._schedule

    def _levels_on_device(self) -> bool:
        """Whether the contour levels are made on the device (``TrackerConfig.levels_on_device``)."""
        on = self.config.levels_on_device
        return self.device.is_cuda if on is None else bool(on)

    def _run_schedule(self, sched, levels, contours, active, floors=None, rendered: bool = False) -> int:
        """The ICP iterations of ``sched`` against the level contours (a ``ContourLevels`` of
        (B, C) masks): one graph launch on CUDA, elsewhere the same launches eagerly;
        stopped once every ``active`` problem's update is below ``tol`` (checked every third
        iteration at the last cut-off, :meth:`ScheduleGraph.first_check`). Returns the
        iterations run. ``rendered``: the node buffer holds the device poses' render, which
        the eager launches' first iteration then takes (the graph renders its own)."""
        g = self.schedule_graph()
        if floors is None:
            floors = self.config.floors(len(sched))
        if self.device.is_cuda and self.config.cuda_graph:
            return g.run(sched, levels, contours, floors, active)
        g.upload(contours, active)
        return g.iterations(sched, g.ops(sched, levels, floors, rendered=rendered))


class Tracker(_IcpState):
    """Silhouette-based tracker of one body model seen by calibrated cameras.

    Args:
        model: a ``BodyModel`` (``mocap.load_model``) — its skinning is the one fitted.
        cameras: the calibrated cameras, in the order of the images given to ``track``.
        config: a ``TrackerConfig``.
        device: Warp device, e.g. "cpu" or "cuda:0".
    """

    def __init__(self, model, cameras, *, config: TrackerConfig | None = None, device="cpu"):
        from .render import NodeBuffer, RimBuffer

        cams = list(cameras)
        if not cams:
            raise TrackerError("no cameras given: the tracker needs at least one calibrated camera")
        sizes = {c.size for c in cams}
        if len(sizes) != 1:
            raise TrackerError(f"all cameras must have the same image size, got {sorted(sizes)}; "
                               "resize or pad the images and their calibration")
        self.config = config or TrackerConfig()
        self.model = model
        self.device = wp.get_device(device)
        self.full_cameras = cams
        w, h = cams[0].size
        scale = min(1.0, self.config.max_image_size / max(w, h))
        self.scale = scale
        self.cameras = [c.scaled(scale) for c in cams] if scale < 1.0 else cams
        self.size = self.cameras[0].size
        C = len(cams)
        dev = self.device
        cfg = self.config
        self.nb = NodeBuffer(self.cameras, batch=1, device=dev)
        self.nb.attributes = False  # the rim extraction writes bary and node_id where they are read
        self.dcams = self.nb.device_cameras
        self.rim = RimBuffer(self.nb, capacity=cfg.rim_capacity)
        self._images_buffer = None  # the segmented frame's images on the device (_device_images)
        self._frame_cache = {}  # the background model's results for those images (_per_frame)
        self.cam_weight = wp.ones((1, C), dtype=wp.float32, device=dev)
        self.img_pts = wp.zeros((1, C, cfg.image_capacity), dtype=wp.vec2, device=dev)
        self.img_count = wp.zeros((1, C), dtype=wp.int32, device=dev)
        w, h = self.size
        self.img_mask = wp.zeros((1, C, h, w), dtype=wp.uint8, device=dev)  # image silhouettes
        self.overlap = wp.zeros((1, C, 3), dtype=wp.int32, device=dev)  # silhouette_overlap counts
        self._segmenter = None
        self.history = FrameHistory()  # what the camera check and the sampling step remember
        self.background = None  # BackgroundModel of the cameras, learnt while segmenting
        self._rng = np.random.default_rng(cfg.seed)
        self.template = model  # the model as given (fit_scale scales copies of it)
        self._unbuilt = None  # (model, scale) before fit_build reshaped it
        self._start_silhouettes = None  # (M, theta, masks) of an automatic start on trusted silhouettes
        self.set_model(model)

    def set_model(self, model, body_scale: float = 1.0, build=None):
        """Track ``model`` from now on (rebuilds its device buffers; the cameras stay).
        ``body_scale`` records how it was scaled from the template (``fit_scale``), ``build``
        how it was reshaped after that (:meth:`fit_build`). A model of the same joints (a
        scaled or reshaped one) keeps the device pose and the frame's priors."""
        from .model import Poser

        dev, cfg, C = self.device, self.config, len(self.cameras)
        self.model = model
        self.body_scale = float(body_scale)
        self.build = dict(build or {})
        self.poser = Poser(model, device=dev)
        self.solver = ChainSolver(self.poser, n_problems=1, n_cameras=C, image_capacity=cfg.image_capacity,
                                  rim_capacity=self.rim.capacity, options=cfg.solver)
        self.vertex_segment = wp.array(np.asarray(model.vertex_segment, np.int32), dtype=wp.int32, device=dev)
        self.faces = self.solver.faces  # (F,) vec3i, shared with the constraint rows
        # what the raster passes draw: the mesh without the back faces that cannot be seen
        # (render.FrontFaces), where it is wound consistently; else every face from both sides
        from .render import front_faces

        cull = cfg.cull_back_faces is not False  # None: the default, on
        faces_np = np.asarray(model.faces)
        known = getattr(self, "_front", None)
        if not cull:
            front = None
        elif known is not None and np.array_equal(known[0], faces_np):
            front = known[1]  # a build or scale of the same mesh: its openings and winding as they were
        else:
            front = front_faces(faces_np, model.rest_vertices, dev)
            self._front = (faces_np.copy(), front)
        self.raster_faces = self.faces if front is None else front
        J = model.n_joints
        if getattr(self, "theta", None) is None or self.theta.shape[1] != J:
            self.M_R = wp.zeros(1, dtype=wp.mat33, device=dev)
            self.M_t = wp.zeros(1, dtype=wp.vec3, device=dev)
            self.theta = wp.zeros((1, J), dtype=wp.float32, device=dev)
            self.theta_prior = wp.zeros((1, J), dtype=wp.float32, device=dev)
            self.M_R_prior = wp.zeros(1, dtype=wp.mat33, device=dev)
            self.M_t_prior = wp.zeros(1, dtype=wp.vec3, device=dev)
        self.pivot_rest = tuple(float(x) for x in np.asarray(model.rest_vertices, np.float64).mean(axis=0))
        self.partial = bool(np.any(np.asarray(model.face_open)))
        # the cut plane of a partial model (model frame: z of its open rim) and the side kept
        self.cut = None
        if self.partial and self.config.clip_to_model:
            rest = np.asarray(model.rest_vertices, np.float64)
            z_cut = float(rest[np.unique(np.asarray(model.faces)[np.asarray(model.face_open, bool)]), 2].mean())
            self.cut = (z_cut, 1.0 if rest[:, 2].mean() > z_cut else -1.0)
        self.solver.set_silhouettes(self.img_mask, self.cut)
        self._limb_tables = None  # limbs, limb per face, left/right twin per joint (_limbs)
        self._graph = None
        self._schedule = None  # the frame's ICP as one CUDA graph (schedule_graph)
        self._clip_scratch = None  # faces beyond the cut, far-point counts (_clip_buffers)
        self._clip_slices = ViewCache()  # its per-camera views for the camera groups (_clip_levels)
        self._hyp = None  # poser, node buffer and counts of the sampling step, made on first use

    # ----------------------------------------------------------------------------------
    def _upload_pose(self, M, theta):
        M = np.asarray(M, np.float64)
        theta = np.asarray(theta, np.float64)
        if M.shape != (4, 4) or not np.all(np.isfinite(M)) or not geometry.is_rotation(M[:3, :3], 1e-4):
            raise TrackerError("the pose's root motion M must be a finite 4x4 rigid motion")
        if theta.shape != (self.model.n_joints,) or not np.all(np.isfinite(theta)):
            raise TrackerError(f"theta must be {self.model.n_joints} finite joint angles, got shape "
                               f"{theta.shape}; check the initial pose for NaN")
        self._upload_poses(M[None], theta[None])

    def _download_pose(self):
        M, theta = self._download_poses()
        return M[0], theta[0]

    def _icp(self, masks, n_iter, contours=None, floors=None, rendered: bool = False):
        """ICP rounds against fixed image silhouettes (C, H, W); returns iterations run.
        ``contours``: their levels from :meth:`_contour_levels` when already computed;
        ``floors``: the iterations' outlier floors (default ``TrackerConfig.floors``);
        ``rendered``: the node buffer holds the device pose's render (see _run_schedule)."""
        sched, levels, lv = contours if contours is not None else self._contour_levels(masks, n_iter)
        return self._run_schedule(sched, levels, lv, [0], floors, rendered=rendered)

    def _contour_levels(self, masks, n_iter):
        """The low-pass schedule of ``n_iter`` ICP iterations, its distinct cut-offs, and the
        image contours of the masks ((C, H, W), or (B, C, H, W) for a batch) at each:
        (sched, levels, ``ContourLevels`` of (1, C) or (B, C) masks). The boundaries are
        traced here (this may run on the read-ahead thread); the host levels too unless they
        are made on the device (:meth:`_levels_on_device`)."""
        cfg = self.config
        sched = cfg.schedule()[-n_iter:] if n_iter < cfg.iterations else cfg.schedule()
        levels = list(dict.fromkeys(sched))
        masks = np.asarray(masks)
        if masks.ndim == 3:
            masks = masks[None]
        return sched, levels, ContourLevels(masks, cfg.image_capacity, levels, host=not self._levels_on_device())

    def _clip_to_model(self, pts, cnt):
        """Clip host contour levels (L, C, NI, 2), (L, C) in place for the device pose, by
        the same kernels as the frame's ICP (:meth:`_IcpState._clip_levels`)."""
        L, C, NI = pts.shape[:3]
        lp = wp.array(np.ascontiguousarray(pts[:, None], np.float32), dtype=wp.vec2, device=self.device)
        lc = wp.array(np.ascontiguousarray(cnt[:, None], np.int32), dtype=wp.int32, device=self.device)
        self._clip_levels(lp, lc)
        pts[:] = lp.numpy()[:, 0]
        cnt[:] = lc.numpy()[:, 0]

    def _silhouette_iou(self, masks, upload: bool = True, render: bool = True):
        """(C,) agreement (:meth:`_agreement`) of the image masks (C, H, W) and the model at
        the current device pose; counted on the device, only the counts are read back.
        ``render=False``: the node buffer already holds the device pose's render."""
        if render:
            self._pose_and_render()
        return self._rendered_agreement(masks[None], upload)[0]

    def _segment(self, images, refine: bool = False):
        """Image silhouettes by the level set, initialised from (and pulled towards) the
        model projected at the current pose. ``refine``: a later round of the alternation
        (Fig. 24), whose pose already fits, with the stronger ``segment_refine_lambda``
        shape pull so that low-contrast parts (dark clothes on a dark floor) are kept."""
        self._pose_and_render()
        # the raster pass's own silhouette (255 / 0): a quarter of face_id's bytes to read
        # back and no host pass over it
        init = np.array(self.nb.silhouette.numpy())
        seg = self.segmenters()[1 if refine else 0]
        bg, terms = self.background, None
        if bg is not None:
            init, terms = self._background_inputs(bg, seg, images, init)
        # the shape prior is the initial mask (the default): no second signed distance
        res = seg.segment(images, init, background=bg, background_terms=terms, phi=False)
        return res.masks

    def background_model(self, empty_images):
        """A :class:`mocap.background.BackgroundModel` at the tracking resolution, learnt
        from images of the empty scene ((N, C, H, W, 3) or one (C, H, W, 3)); pass it to
        :meth:`track` (``background=``). A sequence's ``background/`` folder is used so
        without asking."""
        from .background import BackgroundModel

        imgs = np.asarray(empty_images)
        if imgs.ndim in (3, 4) and imgs.shape[0] == len(self.cameras) and (imgs.ndim == 3 or imgs.shape[-1] == 3):
            imgs = imgs[None]
        first = self._prepare_images(imgs[0])
        C, h, w = first.shape[:3]
        bgm = BackgroundModel(C, h, w, 3 if first.ndim == 4 else 1, margin_px=self.config.background_margin_px,
                              device=self.device)
        for im in imgs:
            bgm.add_empty(self._prepare_images(im))
        return bgm

    def background_from_frames(self, sequence, M, theta, *, n_samples: int = 25, threshold: float = 30.0):
        """A :class:`mocap.background.BackgroundModel` learnt from ``n_samples`` frames spread
        over ``sequence``'s whole recording (:func:`scene_samples`), for static cameras
        without images of the empty scene:
        in each sample, every pixel within ``threshold`` grey levels of the samples'
        per-pixel median (and away, by the model's margin, from those that are not and from
        the model's silhouette at the start pose ``M``, ``theta``) is learnt. Where the
        subject walks through, the floor and clutter behind them are learnt from the
        frames they are elsewhere; where they stay (the start pose's silhouette) nothing
        is, so a subject standing still is never learnt as background."""
        from .background import BackgroundModel

        self._upload_pose(M, theta)
        self._pose_and_render()
        samples = self._background_samples(sequence, self.nb.face_id.numpy() >= 0, n_samples, threshold)
        if samples is None:
            return None
        C, h, w = samples[0][1].shape
        bgm = BackgroundModel(C, h, w, 3, margin_px=self.config.background_margin_px, device=self.device)
        for img, person in samples:
            bgm.update(img, person)
        return bgm

    def _background_samples(self, sequence, start, n_samples: int = 25, threshold: float = 30.0):
        """[(image, not-to-learn mask)] of :meth:`background_from_frames` at the tracking
        resolution (``start``: (C, h, w) bool, the model's silhouette at the start pose), or
        None when the frames cannot be read or are too few (or grey)."""
        try:
            stack = np.stack([self._prepare_images(img) for img in scene_samples(sequence, n_samples)])
        except (OSError, ValueError):
            return None
        if stack.ndim != 5 or len(stack) < 3:
            return None
        med = np.median(stack, axis=0)
        return [(img, (np.abs(img.astype(np.int16) - med).max(axis=-1) > threshold) | start) for img in stack]

    def _device_images(self, images) -> wp.array:
        """The frame's images ((C, H, W[, 3]) uint8 NumPy) in a device buffer kept between
        frames (reallocated when the shape changes)."""
        a = np.ascontiguousarray(images, np.uint8)
        buf = self._images_buffer
        if buf is None or tuple(buf.shape) != a.shape:
            buf = self._images_buffer = wp.zeros(a.shape, dtype=wp.uint8, device=self.device)
        self._upload(buf, a)
        self._frame_cache = {}  # what was made of the last images (_per_frame)
        return buf

    def _learn_background(self, images, masks, used, render: bool = True):
        """Update :attr:`background` from a tracked frame: every pixel away from both the
        segmented silhouettes and the model's at the device pose, in the cameras used.
        ``render=False``: the node buffer already holds the device pose's render."""
        from .background import BackgroundModel

        if not (self.config.background_model and self.config.background_learn):
            return
        C, h, w = images.shape[:3]
        channels = 3 if images.ndim == 4 else 1
        bgm = self.background
        if bgm is None or bgm.shape != (C, h, w) or bgm.channels != channels:
            bgm = self.background = BackgroundModel(C, h, w, channels, margin_px=self.config.background_margin_px,
                                                    device=self.device)
        if render:
            self._pose_and_render()
        person = (masks > 0) | (self.nb.silhouette.numpy() > 0)
        person[~np.asarray(used, bool)] = True  # a camera skipped this frame (corrupted) teaches nothing
        bgm.update(images, person)

    def segmenters(self):
        """The level-set segmenters of the first round and of the later (``refine``) rounds,
        made on first use."""
        import dataclasses

        from .segment import SegmentConfig, Segmenter

        if self._segmenter is None:
            base = self.config.segment
            if base is None:
                # initialised from the predicted pose the contour starts a few pixels from
                # the silhouette: far fewer steps than a cold start need
                base = SegmentConfig(iterations=self.config.segment_iterations,
                                     hist_margin=self.config.segment_hist_margin,
                                     local_weight=self.config.segment_local_weight,
                                     hole_threshold=self.config.segment_hole_threshold,
                                     nu=self.config.segment_nu, dt=self.config.segment_dt)
            strong = dataclasses.replace(base, shape_lambda=max(base.shape_lambda, self.config.segment_refine_lambda))
            self._segmenter = (Segmenter(base, device=self.device), Segmenter(strong, device=self.device))
        return self._segmenter

    def _plausible_cameras(self, iou_pred):
        """(C,) bool: cameras whose silhouette is plausible this frame. A camera is skipped
        when its agreement with the prediction is below ``camera_min_iou``, or when it fell
        by ``camera_drop`` more than the other cameras' agreement did, against its own
        median over the last frames (motion lowers every camera's agreement alike; a
        corrupted image (Fig. 33) lowers one). The reference is whatever history there is,
        from the first tracked frame on: a corrupted image in frame 1 (its agreement 0.58
        against 0.99 in the other three cameras, above ``camera_min_iou``) used to be fitted
        to, and threw the model 250 mm off for good."""
        cfg = self.config
        used = iou_pred >= cfg.camera_min_iou
        hist = self.history.prediction_iou
        if len(hist) >= 1 and len(iou_pred) >= 3:
            ref = np.median(np.asarray(hist), axis=0)
            drop = ref - iou_pred
            used &= (drop - np.median(drop)) <= cfg.camera_drop
        if not np.any(used):
            used[:] = True  # nothing plausible: trust every camera rather than none
        return used

    def _frame_masks(self, masks):
        """(C, H, W) uint8 0/255 silhouettes at the tracking resolution."""
        masks = np.asarray(masks)
        if masks.ndim != 3 or masks.shape[0] != len(self.cameras):
            raise TrackerError(f"got masks of shape {masks.shape}, expected one (H, W) mask for each of the "
                               f"{len(self.cameras)} cameras")
        return np.stack([_resize_mask(m, self.size) for m in masks])

    def _read_frame(self, sequence, f, use_masks):
        """What a frame's tracking needs from the sequence, made without touching the device
        (so it may run on the read-ahead thread while the device tracks the previous frame):
        the masks at the tracking resolution and their first-round contour levels, or the
        images at the tracking resolution."""
        if use_masks:
            masks = self._frame_masks(sequence.masks(f))
            return {"masks": masks, "contours": self._contour_levels(masks, self.config.iterations)}
        return {"images": self._prepare_images(sequence.frame(f))}

    def _prepare_images(self, images):
        if images is None:
            return None
        imgs = np.asarray(images)
        C = len(self.cameras)
        if imgs.shape[0] != C:
            raise TrackerError(f"got images of {imgs.shape[0]} cameras, the tracker has {C}")
        w, h = self.size
        if imgs.shape[1:3] != (h, w):
            imgs = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in imgs])
        return imgs

    def _hypothesis_buffers(self):
        """Poser and node buffer for ``n_hypotheses`` poses at once, at a coarse image size
        (longer side ``hypothesis_size``): scoring needs silhouettes, not detail."""
        if self._hyp is None:
            from .model import Poser
            from .render import NodeBuffer

            H = self.config.n_hypotheses
            w, h = self.size
            f = min(1.0, self.config.hypothesis_size / max(w, h))
            cams = [c.scaled(f) for c in self.cameras] if f < 1.0 else self.cameras
            nb = NodeBuffer(cams, batch=H, device=self.device)
            nb.attributes = False  # scored by their silhouettes (face_id) alone
            self._hyp = (Poser(self.model, device=self.device, batch=H), nb,
                         wp.zeros((H, len(cams), 3), dtype=wp.int32, device=self.device))
        return self._hyp

    def score_hypotheses(self, masks, Ms, thetas, used=None) -> np.ndarray:
        """Silhouette agreement (mean over the used cameras; IoU, or for a partial model the
        share of its silhouette inside the image's) of ``n_hypotheses`` poses ``Ms``
        (H, 4, 4), ``thetas`` (H, J), rendered in one batched launch per stage."""
        poser, nb, counts = self._hypothesis_buffers()
        w, h = nb.width, nb.height
        small = np.stack([_resize_mask(m, (w, h)) for m in masks])[None]
        out = poser.pose(Ms, thetas)
        nb.rasterize(out.vertices, self.raster_faces)
        counts.zero_()
        parts = _overlap_parts(self.device, len(Ms))
        wp.launch(kk.silhouette_overlap, dim=(len(Ms), len(self.cameras), h, parts),
                  inputs=[wp.array(small, dtype=wp.uint8, device=self.device), nb.batched["face_id"], parts],
                  outputs=[counts], device=self.device)
        score = self._agreement(counts.numpy())
        if used is not None:
            score = score[:, np.asarray(used, bool)]
        return score.mean(axis=1)

    def _limbs(self):
        """Joint index lists of the model's limbs: a limb starts at a root joint or at a
        child of a joint with several children (the arms at the spine, the legs at the
        pelvis, the neck) and holds that joint's chain down to the next branching. Also
        returns, per face, its limb (-1 for the root's segment), and per joint its
        left/right twin (or -1). Derived once from the model."""
        if self._limb_tables is None:
            model = self.model
            parent = [int(p) for p in model.joint_parent]
            J = len(parent)
            kids = np.bincount([p for p in parent if p >= 0], minlength=J)
            head = [j if (parent[j] < 0 or kids[parent[j]] > 1) else -1 for j in range(J)]
            for j in range(J):  # parents precede children
                if head[j] < 0:
                    head[j] = head[parent[j]]
            limbs = [[j for j in range(J) if head[j] == h] for h in dict.fromkeys(head)]
            limb_of_joint = np.full(J + 1, -1)  # index J: the root's segment (joint -1)
            for li, limb in enumerate(limbs):
                limb_of_joint[limb] = li
            seg_joint = np.asarray(model.segment_joint)[np.asarray(model.vertex_segment)[np.asarray(model.faces)[:, 0]]]
            limb_of_face = limb_of_joint[np.where(seg_joint >= 0, seg_joint, J)]
            names = list(model.joint_names)
            twin = {"l_": "r_", "r_": "l_"}
            mirror = np.array([names.index(twin[n[:2]] + n[2:]) if n[:2] in twin and twin[n[:2]] + n[2:] in names
                               else -1 for n in names])
            self._limb_tables = (limbs, limb_of_face, mirror)
        return self._limb_tables

    def _limb_disagreement(self, masks, used):
        """(L,) pixels of each limb (:meth:`_limbs`) of the model at the current pose that
        fall outside the image silhouettes of the used cameras: where a limb the ICP lost
        shows itself."""
        limbs, limb_of_face, _ = self._limbs()
        self._pose_and_render()
        fid = self.nb.face_id.numpy()
        out = np.zeros(len(limbs))
        for c in np.nonzero(np.asarray(used, bool))[0]:
            li = limb_of_face[fid[c][(fid[c] >= 0) & (masks[c] == 0)]]
            out += np.bincount(li[li >= 0], minlength=len(limbs))
        return out

    def _sample(self, masks, M, theta, used, theta_pred=None, theta_prev=None, rounds: int = 4):
        """Sampling step (DESIGN section 3 step 6). Returns (score of the current pose, best
        score, its M, theta).

        A fast limb the ICP lost sits outside the silhouettes while the rest fits, so the
        hypotheses search the limb with the most model pixels outside the image silhouettes
        (and the next one): first that limb at the predicted angles ``theta_pred``, at the
        previous frame's ``theta_prev``, at rest and mirrored from the other side's limb;
        then a pattern search, each of the limb's joints moved by +-step on
        its own, over ``rounds`` batches of ``n_hypotheses`` poses, each centred on the best
        pose so far, the step halving from 0.6 rad; the rest of each batch moves the root's
        heading and position and a random third of the joints a little. Every batch is one
        batched rasterisation scored by silhouette agreement."""
        cfg = self.config
        H = cfg.n_hypotheses
        J = self.model.n_joints
        lim = np.asarray(self.model.joint_limits, np.float64)
        limbs, _, mirror = self._limbs()
        order = [int(li) for li in np.argsort(self._limb_disagreement(masks, used))[::-1][:2]]
        moves = [(j, sgn) for li in order for j in limbs[li] for sgn in (1.0, -1.0)][:max(0, H - 4)]
        # first batch: each suspect limb also at the predicted angles, at the previous
        # frame's, at rest, and mirrored from the other side's limb (symmetric motions)
        starts = []
        for li in order:
            limb = limbs[li]
            for src in [p for p in (theta_pred, theta_prev) if p is not None] + [np.zeros(J)]:
                th = theta.copy()
                th[limb] = np.asarray(src)[limb]
                starts.append(th)
            if np.all(mirror[limb] >= 0):
                th = theta.copy()
                th[limb] = theta[mirror[limb]]
                starts.append(th)
        pc = geometry.transform_points(M, np.asarray(self.pivot_rest))
        T = np.eye(4)
        T[:3, 3] = pc
        s0 = None
        best = (None, M, theta)
        step = 0.6
        for r in range(rounds):
            Mc, thc = best[1], best[2]
            Ms, ths = [Mc], [thc]
            if r == 0:
                for th in starts[:H - 1]:
                    Ms.append(Mc)
                    ths.append(np.clip(th, lim[:, 0], lim[:, 1]))
            for j, sgn in moves[:max(0, H - len(Ms) - 2)]:
                th = thc.copy()
                th[j] += sgn * step
                Ms.append(Mc)
                ths.append(np.clip(th, lim[:, 0], lim[:, 1]))
            while len(Ms) < H:
                dM = geometry.exp_twist(np.concatenate([self._rng.normal(0, [0.0, 0.0, 0.15]),
                                                        self._rng.normal(0, 0.03, 3)]))
                Ms.append(T @ dM @ geometry.invert(T) @ Mc)
                ths.append(np.clip(thc + self._rng.normal(0, 0.25, J) * (self._rng.random(J) < 0.3),
                                   lim[:, 0], lim[:, 1]))
            scores = self.score_hypotheses(masks, np.stack(Ms), np.stack(ths), used)
            if s0 is None:
                s0 = float(scores[0])
                best = (s0, M, theta)
            k = int(np.argmax(scores))
            if scores[k] > best[0]:
                best = (float(scores[k]), Ms[k], ths[k])
            else:
                step *= 0.5
        return s0, best[0], best[1], best[2]

    # ----------------------------------------------------------------------------------
    def track_frame(self, M_pred, theta_pred, *, images=None, masks=None, contours=None):
        """Track one frame from the predicted pose. Returns (M, theta, info dict).
        ``contours``: the first round's contour levels of ``masks`` when already made
        (:meth:`_read_frame`; the masks are then taken as prepared by it)."""
        cfg = self.config
        t0 = time.perf_counter()
        self._upload_pose(M_pred, theta_pred)
        self._set_prediction()
        C = len(self.cameras)
        w, h = self.size
        info = {"sampled": False, "gated": False}
        if masks is not None:
            if contours is None:
                masks = self._frame_masks(masks)
            rounds = 1
        else:
            if images is None:
                raise TrackerError("track_frame needs images or masks")
            # one upload of the frame: the level set's rounds, the background model's
            # foreground test and its update all read the device copy
            images = self._device_images(self._prepare_images(images))
            masks = self._segment(images)
            rounds = max(1, cfg.segmentation_rounds)
        # camera plausibility against the prediction (paper Fig. 33)
        # whether the poser, node buffer and rim hold the device pose's render (the
        # segmentation's, or the agreement's): the next agreement or eager ICP start takes it
        # instead of rendering the same pose again (bench/NOTES.md section 58)
        fresh = images is not None
        iou_pred = self._silhouette_iou(masks, render=not fresh)
        fresh = True
        on_device = masks  # what img_mask holds
        used = self._plausible_cameras(iou_pred)
        self._upload(self.cam_weight, used[None])
        iters = 0
        for r in range(rounds):
            n_iter = cfg.iterations if r == 0 else max(5, cfg.iterations // 2)
            if masks is not on_device:  # re-segmented: the rim rule reads the new silhouettes
                self._upload_masks(masks[None])
                on_device = masks
            iters += self._icp(masks, n_iter, contours if r == 0 else None, rendered=fresh)
            fresh = False
            if r + 1 < rounds:
                # Fig. 24: re-segment from the new pose; stop alternating once the
                # silhouettes no longer change
                new = self._segment(images, refine=True)
                fresh = True
                change = 1.0 - _mask_overlap(new, masks)
                masks = new
                if np.all(change < cfg.segmentation_tol):
                    break
        M, theta = self._download_pose()
        iou = self._silhouette_iou(masks, upload=masks is not on_device, render=not fresh)
        centres = self.poser.out.centres.numpy()[0].astype(np.float64)  # posed by that render
        M, theta, iou, sampled, extra = self._sampling_step(masks, M, theta, iou, used, theta_pred)
        if images is not None:
            # the agreement's render is still the device pose's unless the sampling step ran ICP
            self._learn_background(images, masks, used, render=extra > 0)
        info["sampled"] = sampled
        info["centres"] = None if sampled else centres
        iters += extra
        self._remember(iou_pred, iou, used, theta)
        info.update(iou=iou, prediction_iou=iou_pred, cameras_used=used, iterations=iters,
                    step=float(self.solver.step_norm.numpy()[0]),
                    pairs=self.solver.n_pairs.numpy()[0].copy(), seconds=time.perf_counter() - t0,
                    silhouettes=masks)
        return M, theta, info

    def _sampling_step(self, masks, M, theta, iou, used, theta_pred):
        """The sampling step of a frame whose ICP result (``M``, ``theta``, agreement ``iou``
        per camera) looks lost: below ``sampling_iou``, or ``sampling_drop`` below the
        recent frames' median. Leaves the device pose at the returned one. Returns
        (M, theta, iou, sampled, extra ICP iterations)."""
        cfg = self.config
        iters, sampled = 0, False
        if self._wants_sampling(iou, used):
            s0, s, Ms, ths = self._sample(masks, M, theta, used, theta_pred=theta_pred,
                                          theta_prev=self.history.theta_prev)
            if s > s0:
                self._upload_pose(Ms, ths)
                iters += self._icp(masks, cfg.iterations)
                M2, th2 = self._download_pose()
                iou2 = self._silhouette_iou(masks)
                if np.mean(iou2[used]) > np.mean(iou[used]):
                    M, theta, iou = M2, th2, iou2
                    sampled = True
            self._upload_pose(M, theta)
        return M, theta, iou, sampled, iters

    def _wants_sampling(self, iou, used) -> bool:
        """Whether a frame's final agreement ``iou`` (C,) calls for the sampling step."""
        cfg = self.config
        mean_iou = float(np.mean(iou[used]))
        final = self.history.final_iou
        recent = float(np.median(final)) if len(final) >= 3 else -np.inf
        # one camera's silhouette cannot rank hypotheses that differ in depth (Fig. 16):
        # there the sampling step only trades depth errors for others
        return bool(cfg.sampling and len(self.cameras) >= 2
                    and (mean_iou < cfg.sampling_iou or mean_iou < recent - cfg.sampling_drop))

    def _too_fast(self, centres, trusted, frame, fps) -> bool:
        """Whether the fit of ``frame`` (its joint ``centres`` (N, 3)) moved from the last
        trusted fit (``trusted`` = (frame, centres)) faster than the config's
        ``max_joint_speed`` (any centre) or ``max_body_speed`` (their median). Held frames
        are not trusted: the time since the last fit that was grows, so a subject who moved
        on while poses were held is caught up with."""
        cfg = self.config
        if cfg.max_joint_speed <= 0 and cfg.max_body_speed <= 0:
            return False
        dt = max(abs(int(frame) - int(trusted[0])), 1) / fps
        speed = np.linalg.norm(np.asarray(centres) - trusted[1], axis=-1) / dt
        if not np.all(np.isfinite(speed)):
            return True
        return bool((cfg.max_joint_speed > 0 and speed.max() > cfg.max_joint_speed)
                    or (cfg.max_body_speed > 0 and np.median(speed) > cfg.max_body_speed))

    def _remember(self, iou_pred, iou, used, theta):
        """Record a tracked frame in :attr:`history` (frames with every camera plausible
        only feed the camera check and the sampling trigger)."""
        h = self.history
        if np.all(used):
            h.prediction_iou.append(np.asarray(iou_pred))
            del h.prediction_iou[:-10]
            h.final_iou.append(float(np.mean(iou)))
            del h.final_iou[:-10]
        h.theta_prev = np.asarray(theta, np.float64).copy()

    def track(self, sequence, *, init=None, frames=None, use_masks=None, out=None,
              progress=None, save_every: int = 25, save_silhouettes: bool = True,
              background=None) -> TrackResult:
        """Track a sequence.

        Args:
            sequence: a ``mocap.Sequence`` (``mocap.open_sequence``).
            init: the pose of the first frame: ``(M, theta)``, or a dict of first-frame joint
                centres ``{name: (3,)}`` fitted by inverse kinematics; None uses the
                sequence's ground-truth joints of its first frame when it has them, else
                :meth:`auto_initial_pose`.
            frames: an iterable of frame indices (default: all).
            use_masks: use the sequence's masks instead of segmenting (default: when present).
            out: a results folder; written every ``save_every`` frames and at the end, so an
                interrupted run keeps the frames done.
            progress: a callable ``progress(i, n)`` or None.
            save_silhouettes: with ``out`` and segmentation, also write the silhouettes
                used to ``out/silhouettes/<cam>/<frame>.png`` (tracking resolution).
            background: a :class:`mocap.background.BackgroundModel` to start from (e.g. fed
                images of the empty scene by ``add_empty``, at the tracking resolution);
                None starts an empty one (with ``config.background_model``).
        """
        from .model import pose as pose_numpy

        frames = list(range(sequence.n_frames)) if frames is None else list(frames)
        if not frames:
            raise TrackerError("no frames to track")
        has_masks = getattr(sequence, "has_masks", False)
        if use_masks is None:
            use_masks = has_masks
        if use_masks and not has_masks:
            raise TrackerError("use_masks=True but the sequence has no masks/ folder")
        if self._unbuilt is not None:  # an earlier sequence's subject: back to its scaled template
            self.set_model(*self._unbuilt)
            self._unbuilt = None
        # an automatic start's silhouettes (auto_initial_pose, here or called before with
        # its pose passed as init) for the arms' second search in the fitted build
        start = self._start_silhouettes
        self._start_silhouettes = None
        M, theta = self.initial_pose(sequence, init, frames[0])
        if self._start_silhouettes is None and start is not None and isinstance(init, tuple) and \
                np.array_equal(np.asarray(init[0]), start[0]) and np.array_equal(np.asarray(init[1]), start[1]):
            self._start_silhouettes = start
        # the build fit segments the first frame without a background model: not the
        # previous sequence's (another scene, maybe another size), and not this one's
        # either, which is sampled around the start pose of the template's build (tried:
        # on the Pose2Sim footage the build fit then lengthened the trunk x1.06 and the
        # tracking lost the legs from frame 7; without it x1.00, and they stayed)
        self.background = None
        if self.config.fit_build:
            M, theta = self._fit_build_first_frame(sequence, frames[0], use_masks, M, theta)
            M, theta = self._search_arms_in_build(M, theta)
        if background is None and not use_masks and self.config.background_model:
            empty = getattr(sequence, "background_images", lambda: None)()
            if empty is not None:
                background = self.background_model(empty)
            elif self.config.background_from_frames:
                background = self.background_from_frames(sequence, M, theta)
        self.background = background  # learnt further from this sequence's frames
        model = self.model
        rec = {k: [] for k in ("frames", "M", "theta", "centres")}
        diag = {k: [] for k in ("iou", "prediction_iou", "pairs", "cameras_used", "iterations",
                                "step", "sampled", "failed", "gated", "seconds")}
        hist = []

        def result():
            return TrackResult.from_records(model, rec, diag, fps=getattr(sequence, "fps", 30.0),
                                            camera_names=[c.name for c in self.full_cameras],
                                            body_scale=self.body_scale, build=self.build)

        C = len(self.cameras)
        fps = float(getattr(sequence, "fps", 30.0) or 30.0)
        trusted = None  # (frame, centres) of the last frame fitted at a plausible speed
        # frame f + 1 is read (and its contours made) on a thread while frame f is tracked:
        # decoding and the host's contour work overlap the device's ICP
        reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mocap-read")
        ahead = reader.submit(self._read_frame, sequence, frames[0], use_masks)
        try:
            for i, f in enumerate(frames):
                M_pred, th_pred = predict_pose(model, hist, self.config.velocity_damping) if hist else (M, theta)
                failed = False
                current = ahead
                if i + 1 < len(frames):
                    ahead = reader.submit(self._read_frame, sequence, frames[i + 1], use_masks)
                try:
                    data = current.result()

                    def fit(M0, th0):
                        if use_masks:
                            Mf, thf, info = self.track_frame(M0, th0, masks=data["masks"], contours=data["contours"])
                        else:
                            Mf, thf, info = self.track_frame(M0, th0, images=data["images"])
                        if info["centres"] is None:  # the sampling step moved the pose
                            info["centres"] = pose_numpy(model, Mf, thf).centres
                        return Mf, thf, info

                    remembered = copy.deepcopy(self.history)
                    Mf, thf, info = fit(M_pred, th_pred)
                    if trusted is not None and self._too_fast(info["centres"], trusted, f, fps):
                        # implausibly fast: again from the last pose, without its velocity
                        self.history = copy.deepcopy(remembered)
                        Mf, thf, info = fit(*hist[-1])
                        if self._too_fast(info["centres"], trusted, f, fps):
                            Mf, thf = hist[-1]
                            self.history = remembered
                            self.history.theta_prev = np.asarray(thf, np.float64).copy()
                            info["gated"], info["centres"] = True, rec["centres"][-1]
                            warnings.warn(f"frame {f}: the fit moved joints implausibly fast; "
                                          "holding the previous pose")
                except (OSError, ValueError) as exc:
                    # one unreadable frame must not lose the run: hold the prediction
                    warnings.warn(f"frame {f}: {exc}; holding the predicted pose")
                    Mf, thf, failed = M_pred, th_pred, True
                    info = failed_frame_info(C)
                hist.append((Mf, thf))
                if out is not None and not use_masks and save_silhouettes and "silhouettes" in info:
                    # the segmented silhouettes, for overlays (mocap render) and checks
                    for cam, m in zip(self.full_cameras, info["silhouettes"]):
                        d = Path(out) / "silhouettes" / cam.name
                        d.mkdir(parents=True, exist_ok=True)
                        cv2.imwrite(str(d / f"{_folder_frame(sequence, f):06d}.png"), m)
                centres = info.get("centres")
                if centres is None:
                    centres = pose_numpy(model, Mf, thf).centres
                if not failed and not info.get("gated", False):
                    trusted = (f, np.asarray(centres, np.float64))
                rec["frames"].append(_folder_frame(sequence, f))
                rec["M"].append(Mf)
                rec["theta"].append(thf)
                rec["centres"].append(centres)
                for k in diag:
                    diag[k].append(failed if k == "failed" else info[k])
                if progress is not None:
                    progress(i + 1, len(frames))
                if out is not None and (i + 1) % save_every == 0:
                    result().save(out)
        except BaseException:
            # interrupted or failed at frame k: the frames before k stay on disk
            if out is not None and rec["frames"]:
                result().save(out)
            raise
        finally:
            reader.shutdown(wait=True, cancel_futures=True)
        res = result()
        if out is not None:
            res.save(out)
        return res

    def auto_initial_pose(self, sequence, frame: int = 0, *, n_headings: int = 16, facing: str | None = None):
        """A first-frame pose without any user input, for real footage.

        The person's silhouettes in the first frame (given masks, else the difference of the
        frame from the sequence's images of the empty scene, or without them from the
        per-pixel median of frames spread over the whole recording, :func:`scene_samples`)
        give one centroid ray per camera (difference masks from empty-scene images are
        fitted to as given masks are; through the level set, started from the model, a
        synthetic start landed 119-305 mm off against 31 mm); their least-squares
        intersection places the model on the floor (z = 0) below it, standing in its rest
        pose or, on masks or empty-scene differences, in one of :attr:`START_POSTURES`
        (bent over, crouching). ``n_headings``
        headings in each posture are scored by silhouette agreement, the body scale is
        searched in the best one's posture; the two best headings (each in its best posture)
        and their opposites (silhouettes barely tell front
        from back) are refined by a first-frame fit (to the masks, or with the level-set
        segmentation), then each arm is searched globally (:meth:`_search_arms`: a hand at
        the face, an arm folded behind a slim trunk), and the fit that agrees best with
        those silhouettes is returned.

        ``facing``: the name of a camera the subject faces in that frame. Silhouettes alone
        often cannot tell front from back (measured on the Pose2Sim footage: the fit facing
        away agreed better with the median-background silhouettes); with it only headings
        within 60 degrees of that camera are tried. Without it, a subject who moves over the
        floor is taken to face where they go (:meth:`_travel_direction`).

        Limits: the person must move over the sequence (or the background must be free of
        them in most frames) for the median background; the floor must be the world plane
        z = 0 as in lab calibrations, and the subject standing on it (a first frame in
        mid-air, jumping jacks at their top, lost the fit: 381 mm); the legs start at rest or
        in a start posture (synthetic, given masks: a CMU 01_01 climber crouching with the
        trunk 43 deg forward started 50 mm off standing, 2 mm with the postures; the dip
        before a CMU jump 125 mm, 9 mm).
        It works with ``full_body``; a partial model's agreement (the share of its silhouette inside the
        image's) ranks poses poorly: measured on a synthetic sequence, full_body started
        within 4 mm, upper_torso 44 mm.
        """
        given = getattr(sequence, "has_masks", False)
        bg, clean = None, given
        if not given:
            # images of the empty scene, where the sequence has them, are the background; a
            # median over the recording learns a subject who stays in place (the Pose2Sim
            # footage's frame 70: the difference mask was the ghost of where they had stood).
            # Their difference masks are fitted to as given masks are
            empty = getattr(sequence, "background_images", lambda: None)()
            clean = empty is not None
            bg = np.median(np.asarray(empty, np.int16), axis=0) if clean else median_background(sequence)

        def silhouettes(f):
            if given:
                m = sequence.masks(f)
            elif clean:  # an empty-scene background differs little but where the person is
                m = median_foreground(sequence, f, background=bg, kernel=3, close_iterations=2, grow=True)
            else:
                m = median_foreground(sequence, f, background=bg)
            return np.stack([_resize_mask(x, self.size) for x in m])

        masks = silhouettes(frame)
        centre = self._centroid_point(masks)
        if centre is None:
            raise TrackerError(
                "automatic start: fewer than two cameras see a silhouette in the first frame"
                + ("" if given or clean else
                   " (it differs from the median over the recording only where the subject is not in "
                   "most sampled frames: a subject who stays in place is in that median; record images "
                   "of the empty scene into background/<cam>/, or track a longer recording)")
                + "; pass --init-joints or --init-pose")
        travel = None if facing is not None else self._travel_direction(sequence, frame, centre, silhouettes)
        if self.config.fit_scale and self.model is not self.template:
            self.set_model(self.template)
        # the bent postures only where the silhouettes can be trusted (masks, or the
        # empty-scene difference): on the Pose2Sim footage's median-difference masks a bent
        # posture outscored standing at frame 40, where the subject walks upright, and the
        # run kept the trunk upright in 0 of 30 frames (30 of 30 standing)
        postures = self._start_postures() if clean else self._start_postures()[:1]
        theta0 = postures[0][1]

        def placed(a, k=0):
            pitch, th = postures[k]
            M = np.eye(4)
            M[:3, :3] = geometry.exp_so3([0.0, 0.0, a])
            if k == 0:  # standing at rest: the model's origin (between the feet) on the floor
                Rc = M[:3, :3] @ np.asarray(self.model.rest_vertices, np.float64).mean(axis=0)
                M[:3, 3] = [centre[0] - Rc[0], centre[1] - Rc[1], 0.0]
                return M
            from .model import pose as pose_numpy

            M[:3, :3] = M[:3, :3] @ geometry.exp_so3([pitch, 0.0, 0.0])
            p = _floor_point(pose_numpy(self.model, M, th).vertices)
            floor = float(np.asarray(self.model.rest_vertices)[:, 2].min())
            M[:3, 3] = [centre[0] - p[0], centre[1] - p[1], floor - p[2]]
            return M

        headings = 2 * np.pi * np.arange(n_headings) / n_headings
        allowed = np.ones(n_headings, bool)
        if facing is not None:
            names = [c.name for c in self.cameras]
            if facing not in names:
                raise TrackerError(f"facing={facing!r} is not one of the cameras {names}")
            to_cam = self.cameras[names.index(facing)].center[:2] - centre[:2]
            # the model faces -Y at rest: heading a turns that to (sin a, -cos a)
            fwd = np.stack([np.sin(headings), -np.cos(headings)], axis=1)
            allowed = fwd @ (to_cam / np.linalg.norm(to_cam)) > np.cos(np.radians(60.0))
        # each heading in each start posture; a heading's score is its best posture's
        scores = np.full(n_headings, -1.0)
        posture = np.zeros(n_headings, int)
        for k, a in enumerate(headings):
            if not allowed[k]:
                continue
            for q in range(len(postures)):
                self._upload_pose(placed(a, q), postures[q][1])
                sc = float(np.mean(self._silhouette_iou(masks)))
                if q > 0:  # a bent posture must beat standing clearly
                    sc -= self.START_POSTURE_MARGIN
                if sc > scores[k]:
                    scores[k], posture[k] = sc, q
        top = [int(k) for k in np.argsort(scores)[::-1][:2]]
        from .model.ik import scale_model

        # standing, the subject's build is the uniform scale whose rest-pose silhouettes
        # agree best; a bent posture is only near the subject's, and a scale searched in it
        # fills the difference (a crouch came out x1.10, 65 mm off): there the scale is
        # searched at the fitted pose
        bent = int(posture[top[0]]) > 0
        if self.config.fit_scale and not bent:
            s0 = self._start_scale(self._silhouette_scale(masks, placed(headings[top[0]]), theta0), frame)
            if abs(s0 - 1.0) > self.config.scale_tolerance:
                self.set_model(scale_model(self.template, s0), s0)
        # a silhouette barely tells front from back: refine the two best headings and
        # their opposites by a first-frame fit and keep the one that fits best
        opposite = [(k + n_headings // 2) % n_headings for k in top]
        cands = list(dict.fromkeys(top + [k for k in opposite if allowed[k]]))
        if travel is not None:
            # a subject who walks faces where they go: drop the candidates that would walk
            # backwards (a sidestep, with both of a pair across the way, drops neither)
            ahead = [k for k in cands if np.sin(headings[k]) * travel[0] - np.cos(headings[k]) * travel[1] > -0.5]
            cands = ahead or cands
        images = None if clean else sequence.frame(frame)

        best = (-1.0, None, None)
        for k in cands:
            q = int(posture[k])
            cand = self._start_fit(masks, placed(headings[k], q), postures[q][1], images)
            if cand[0] > best[0]:
                best = cand
        if self.config.fit_scale and bent:
            s1 = self._start_scale(self._silhouette_scale(masks, best[1], best[2], floor_pivot=True), frame)
            if abs(s1 - 1.0) > self.config.scale_tolerance:
                from .model import pose as pose_numpy

                p = _floor_point(pose_numpy(self.model, best[1], best[2]).vertices)
                M1 = best[1].copy()
                M1[:3, 3] = p + s1 * (M1[:3, 3] - p)  # the scaled model posed there: p + s1 (V - p)
                self.set_model(scale_model(self.template, s1), s1)
                cand = self._start_fit(masks, M1, best[2], images)
                if cand[0] > best[0]:
                    best = cand
                else:
                    self.set_model(self.template)
        best = self._search_arms(masks, best, images)
        if self.config.fit_scale and clean:
            best = self._refine_scale(masks, best)
        if not clean:
            self._check_median_start(masks, best, _folder_frame(sequence, frame))
        self.history = FrameHistory()  # the candidates' fits are not a history of this sequence
        # track() searches the arms again in the build it fits (_search_arms_in_build), on
        # trusted silhouettes only
        self._start_silhouettes = (np.array(best[1]), np.array(best[2]), masks) if clean else None
        return best[1], best[2]

    # the least agreement (median IoU over the cameras) of a start on median-difference
    # silhouettes that is tracked from
    START_AGREEMENT = 0.1

    def _check_median_start(self, masks, best, frame):
        """Refuse a start on median-difference silhouettes that agrees with them hardly at
        all (IoU, median over the cameras, under :attr:`START_AGREEMENT`; a
        :class:`TrackerError` that says what to do): the median of the recording then holds
        the subject (who stays near one place in most sampled frames), and the difference is
        fragments or the ghost of where they stood, which no pose fits. Measured (median
        IoU): two synthetic walks that barely leave their spot in 40 / 60 frames (0.25 /
        0.02 m), starts 302 / 387 mm off, 0.07 / 0.02; a CMU walk in place in front of the
        lab photo (24 frames, blur 1 px) 0.01, tracked on 465 mm off at the pelvis (all
        joints 629 mm) with only a warning, the tracker's silhouette agreement 0.89 (its level
        set followed the wrong model): a batch of sessions got a result that looked like
        one. Until 2026-12-19 this was a warning. The Pose2Sim footage, whose rough median
        masks do start the tracking, agrees 0.37 (frame 0) and 0.19 (frame 40), and 0.17 at
        frame 70, where they do not (a ghost): this catches the gross failure only.
        ``frame``: the folder's frame number, for the message."""
        self._upload_pose(best[1], best[2])
        iou = self._silhouette_iou(masks)
        log.info("automatic start at frame %d: agreement with the median-difference silhouettes %s",
                 frame, ", ".join(f"{x:.2f}" for x in iou))
        if np.median(iou) < self.START_AGREEMENT:
            raise TrackerError(
                f"automatic start at frame {frame}: no pose fits the silhouettes from the median over the "
                f"recording (the best agrees IoU {', '.join(f'{x:.2f}' for x in iou)}); the subject likely stays "
                "near one place, so the median holds them. Record images of the empty scene into "
                "background/<cam>/, track a longer recording, or start from --init-joints / --init-pose "
                "(a sequence's ground_truth/joints.csv, or another system's .trc)")

    # the automatic start's postures besides standing at rest (radians): (root pitch, spine
    # flexion, thigh, shank): the trunk pitched forward with the root, each thigh tilted
    # forward and each shank back by the given angles in the world (hip flexion = pitch +
    # thigh, knee flexion = thigh + shank, ankle dorsiflexion = shank), the feet on the
    # floor. A subject bent over (Pose2Sim frame 70) or crouching (a CMU 01_01 climber at
    # 43 deg, the dip before a jump) is not reached by the first frame's ICP from standing
    START_POSTURES = ((0.35, 0.35, 0.0, 0.0), (0.6, 0.6, 0.0, 0.0), (0.8, 0.9, 0.0, 0.0),
                      (0.4, 0.3, 0.6, 0.5), (0.6, 0.4, 1.0, 0.6))
    # ... a bent posture's silhouette agreement (IoU) must beat standing's by this much (the
    # crouching first frames measured won by 0.13-0.17)
    START_POSTURE_MARGIN = 0.02

    def _start_postures(self) -> list:
        """[(root pitch, theta (J,))] of the automatic start: standing at rest first, then
        :attr:`START_POSTURES` where the model has the legs and spine to bend (clipped to
        its joint limits)."""
        n = self.model.n_joints
        out = [(0.0, np.zeros(n))]
        names = list(self.model.joint_names)
        need = [side + j for side in ("l_", "r_") for j in ("hip_flex", "knee_flex", "ankle_dorsi")] + ["spine_flex"]
        if not all(j in names for j in need):
            return out
        lim = np.asarray(self.model.joint_limits, np.float64)
        for pitch, spine, thigh, shank in self.START_POSTURES:
            th = np.zeros(n)
            th[names.index("spine_flex")] = spine
            for side in ("l_", "r_"):
                th[names.index(side + "hip_flex")] = pitch + thigh
                th[names.index(side + "knee_flex")] = thigh + shank
                th[names.index(side + "ankle_dorsi")] = shank
            out.append((float(pitch), np.clip(th, lim[:, 0], lim[:, 1])))
        return out

    def _centroid_point(self, masks):
        """The least-squares intersection of the rays through the silhouettes' centroids
        (3.1.1: Plücker lines of the centroid pixels) of the cameras that see one; None
        when fewer than two do."""
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for cam, m in zip(self.cameras, masks):
            ys, xs = np.nonzero(m)
            if len(xs) < 50:
                continue
            n, _ = cam.pixel_rays(np.array([[xs.mean(), ys.mean()]]))
            P = np.eye(3) - np.outer(n[0], n[0])
            A += P
            b += P @ cam.center
        if np.linalg.matrix_rank(A) < 3:
            return None
        return np.linalg.solve(A, b)

    # the automatic start's travel cue: the silhouettes' centroid point this long after the
    # first frame (seconds; 15 frames when the frame rate is unknown) must have moved this
    # far over the floor (metres) to tell which way the subject walks
    TRAVEL_SECONDS = 0.5
    TRAVEL_MIN = 0.15

    def _travel_direction(self, sequence, frame, centre, silhouettes):
        """Unit (x, y) direction over the floor in which the subject moves after ``frame``
        (the centroid point of :meth:`_centroid_point` ``TRAVEL_SECONDS`` later against
        ``centre``), or None when it moves less than ``TRAVEL_MIN`` or the sequence is too
        short. Silhouettes barely tell front from back, but people walk forwards: on the
        Pose2Sim footage the median-background silhouettes agreed better with the fit
        facing away, and the subject walks towards cam_02."""
        fps = getattr(sequence, "fps", None)
        step = int(round(self.TRAVEL_SECONDS * fps)) if fps else 15
        later = min(frame + max(step, 1), sequence.n_frames - 1)
        if later - frame < 3:
            return None
        try:
            c2 = self._centroid_point(silhouettes(later))
        except (OSError, ValueError):
            return None
        if c2 is None:
            return None
        d = (c2 - centre)[:2]
        dist = float(np.linalg.norm(d))
        return d / dist if dist >= self.TRAVEL_MIN else None

    # the automatic start's search of each arm (radians): shoulder flexion x abduction x
    # elbow flexion, every other joint of the arm at rest. The first fit from arms lowered
    # can leave an arm where no ICP pull reaches it: a hand at the face fitted as an arm
    # held out along two cameras' line of sight, whose pairs the outlier rule then drops
    # (CMU 01_01, first frame: wrists 394 / 368 mm off), or an arm hanging along a slim
    # trunk folded behind it (r wrist 249 mm); the sampling step's local search does not
    # reach a pose that far, nor did the two presets alone (arms held out at 0.8 / 1.6 rad)
    ARM_GRID = ((-0.6, 0.0, 0.7, 1.4, 2.1, 2.8), (-0.8, -0.3, 0.3, 1.0, 1.7, 2.4), (0.0, 0.9, 1.7))
    ARM_KEEP = 3  # configurations of each arm carried into the combined ranking
    ARM_REFITS = 2  # best combinations refitted by a first-frame fit
    ARM_PRESETS = (0.8, 1.6)  # ... and both arms straight, abducted by this much

    def _search_arms(self, masks, best, images=None):
        """Global search of the arms from the first-frame fit ``best`` (score, M, theta):
        each arm over :attr:`ARM_GRID` (the other arm as fitted), scored by silhouette
        agreement in batches of rendered hypotheses (:meth:`score_hypotheses`); the
        :attr:`ARM_KEEP` best of each arm, refined by a pattern search of the same score
        (:meth:`_pattern_search`), are combined, the combinations ranked the same way, and
        the :attr:`ARM_REFITS` best, and both arms straight at each of :attr:`ARM_PRESETS`,
        refitted by a first-frame fit (to ``masks``, or with the segmentation of ``images``
        judged against ``masks``); last, each arm's settings among those fits are combined,
        ranked, and the best new combination refitted. The rendered ranking only proposes;
        a refit is kept when its full-size agreement beats the fit given. Returns the best
        (score, M, theta) of the fit given and the refits."""
        names = list(self.model.joint_names)
        # the refinements (pattern search, merge) where the silhouettes are trusted (masks,
        # the empty-scene difference: no images given); on median-difference silhouettes,
        # rough (IoU 0.2-0.6 with the fitted model on the Pose2Sim footage), they fitted the
        # arms to the masks' errors: frames 0-29 with a foot down 30 -> 26 of 30
        refine = images is None
        sides, mains = [], []
        for side in ("l_", "r_"):
            dofs = [side + n for n in ("shoulder_flex", "shoulder_abd", "elbow_flex")]
            if all(d in names for d in dofs):
                sides.append([names.index(d) for d in dofs])
                mains.append(sides[-1] + [names.index(side + "shoulder_rot")] if side + "shoulder_rot" in names
                             else sides[-1])
        if not sides:
            return best
        lim = np.asarray(self.model.joint_limits, np.float64)
        limbs, _, _ = self._limbs()
        M0, th0 = best[1], np.asarray(best[2], np.float64)
        grid = np.array(np.meshgrid(*self.ARM_GRID, indexing="ij")).reshape(3, -1).T
        H = self.config.n_hypotheses

        def scored(thetas, M=M0):
            thetas = np.clip(np.asarray(thetas), lim[:, 0], lim[:, 1])
            out = []
            for k in range(0, len(thetas), H):
                chunk = thetas[k:k + H]
                pad = np.concatenate([chunk, np.repeat(chunk[-1:], H - len(chunk), axis=0)])
                out.append(self.score_hypotheses(masks, np.repeat(M[None], H, axis=0), pad)[:len(chunk)])
            return thetas, np.concatenate(out)

        def distinct(rows):  # the distinct settings of ``rows``, in their order
            return list({tuple(np.round(r, 6)): np.asarray(r) for r in rows}.values())

        kept = []
        for dofs, main in zip(sides, mains):
            arm = sorted({j for limb in limbs if set(dofs) & set(limb) for j in limb})
            ths = np.repeat(th0[None], len(grid) + 1, axis=0)  # row 0: the arm as fitted
            ths[1:, arm] = 0.0
            ths[1:, dofs] = grid
            ths, sc = scored(ths)
            top = [int(k) for k in np.argsort(-sc)[:self.ARM_KEEP]]
            if refine:
                # the grid is coarse (~40 deg): each kept setting is refined by a pattern
                # search of the same score over the arm's main DOFs (shoulder flexion,
                # abduction, rotation, elbow flexion); a slim subject's hanging arm ranked a
                # grid point 34 deg off above the one nearest the truth
                ths, sc = self._pattern_search(scored, ths[top], sc[top], main)
            else:
                ths, sc = ths[top], sc[top]
            kept.append((arm, distinct(ths[k][arm] for k in np.argsort(-sc))))
        combos = [th0.copy()]
        for choice in np.ndindex(*[len(v) for _, v in kept]):
            th = th0.copy()
            for (arm, vals), k in zip(kept, choice):
                th[arm] = vals[k]
            combos.append(th)
        combos, sc = scored(combos)
        arms = [arm for arm, _ in kept]
        both = [j for arm in arms for j in arm]
        # a combination that only repeats the fit given would refit it again
        fresh = [int(k) for k in np.argsort(-sc)
                 if not np.allclose(combos[int(k)][both], np.clip(th0, lim[:, 0], lim[:, 1])[both])]
        refits = [combos[k] for k in fresh[:self.ARM_REFITS]]
        # and both arms straight, abducted alike (arms held out: a T pose, jumping jacks)
        for a in self.ARM_PRESETS:
            th = th0.copy()
            th[[j for arm, _ in kept for j in arm]] = 0.0
            th[[dofs[1] for dofs in sides]] = a  # the abductions
            refits.append(np.clip(th, lim[:, 0], lim[:, 1]))
        cand = best
        fits = [best]
        for th_start in refits:
            fitted = self._start_fit(masks, M0, th_start, images)
            fits.append(fitted)
            if fitted[0] > cand[0]:
                cand = fitted
        # the arms barely interact in the silhouettes, but each refit is ranked by both: one
        # that found the left arm may have lost the right (a slim subject started in the
        # template's build, arms by the sides: a T-pose refit put the left arm within 5 deg
        # and the right behind the back, and outscored the fit given). Each arm's settings
        # of the fits are combined at the best fit's root, ranked, and the best
        # combination that is not a fit already is refitted
        if not refine:
            return cand
        options = [distinct(np.asarray(f[2])[arm] for f in fits) for arm in arms]
        merged = []
        for choice in np.ndindex(*[len(v) for v in options]):
            th = np.asarray(cand[2], np.float64).copy()
            for arm, vals, k in zip(arms, options, choice):
                th[arm] = vals[k]
            if not any(np.allclose(th[both], np.asarray(f[2])[both]) for f in fits):
                merged.append(th)
        if merged:
            merged, sc = scored(merged, M=cand[1])  # at the best fit's root
            fitted = self._start_fit(masks, cand[1], merged[int(np.argmax(sc))], images)
            if fitted[0] > cand[0]:
                cand = fitted
        return cand

    ARM_STEPS = (0.3, 0.15, 0.08)  # the pattern search's step sizes, radians

    @classmethod
    def _pattern_search(cls, scored, thetas, scores, dofs, rounds: int = 3):
        """Coordinate pattern search of the poses ``thetas`` (K, J) with their ``scores``
        (K,) over the joints ``dofs``: at each of :attr:`ARM_STEPS`, up to ``rounds`` times,
        every pose's 2 len(dofs) neighbours (one DOF +-step) are scored together by
        ``scored`` (returns the clipped thetas and their scores) and each pose moves to its
        best neighbour where that scores higher. Returns (thetas, scores)."""
        thetas = np.array(thetas, np.float64)
        scores = np.array(scores, np.float64)
        K, n = len(thetas), 2 * len(dofs)
        for step in cls.ARM_STEPS:
            for _ in range(rounds):
                nb = np.repeat(thetas, n, axis=0).reshape(K, n, -1)
                for i, d in enumerate(dofs):
                    nb[:, 2 * i, d] += step
                    nb[:, 2 * i + 1, d] -= step
                nb, sc = scored(nb.reshape(K * n, -1))
                nb, sc = nb.reshape(K, n, -1), sc.reshape(K, n)
                k = np.argmax(sc, axis=1)
                better = sc[np.arange(K), k] > scores + 1e-6
                if not better.any():
                    break
                thetas[better] = nb[np.arange(K), k][better]
                scores[better] = sc[np.arange(K), k][better]
        return thetas, scores

    def _start_fit(self, masks, M, theta, images=None):
        """A first-frame fit of the automatic start from (``M``, ``theta``): to ``masks``, or
        with the segmentation of ``images`` judged against ``masks`` (the level set is pulled
        towards the model, so its own agreement would flatter a wrong candidate). Returns
        (mean silhouette agreement, M, theta)."""
        if images is None:
            M, theta, info = self.track_frame(M, theta, masks=masks)
            return float(np.mean(info["iou"])), M, theta
        M, theta, _ = self.track_frame(M, theta, images=images)
        self._upload_pose(M, theta)
        return float(np.mean(self._silhouette_iou(masks))), M, theta

    SCALE_SEARCH = np.round(np.arange(0.80, 1.2001, 0.02), 2)  # the automatic start's body scales

    def _start_scale(self, s0: float, frame: int) -> float:
        """The automatic start's scale ``s0``, or 1 (with a warning) when it lies at the
        bound of :attr:`SCALE_SEARCH`: a failed search, not a build."""
        if min(abs(s0 - self.SCALE_SEARCH[0]), abs(s0 - self.SCALE_SEARCH[-1])) < 1e-6:
            # (the Pose2Sim footage started at frame 70, the subject bent over with the
            # arms out: 0.80, and the model sat small inside the subject for 30 frames)
            warnings.warn(
                f"automatic start at frame {frame}: the subject's scale came out at the bound of the "
                f"search ({s0:.2f} of the template's), so the start is probably wrong: the pose there is "
                "far from the start postures or the silhouettes are poor; the template's "
                "size is kept. Start at another frame (--frames START:STOP), or give the first pose "
                "(--init-joints / --init-pose)",
                stacklevel=3)
            return 1.0
        return float(s0)

    def _silhouette_scale(self, masks, M, theta, floor_pivot: bool = False) -> float:
        """The uniform body scale (of the template, one of :attr:`SCALE_SEARCH`) whose
        silhouettes, posed at ``M``, ``theta``, agree best with ``masks``: scaling the model
        about its origin (between the feet) is a similarity about ``M``'s translation,
        V_s = t + s (V - t). ``floor_pivot``: about the point on the floor below the posed
        vertices' centroid instead, as the start places a bent posture (its centroid over
        the silhouettes' centroid point, its lowest point on the floor; the model's origin
        is off the floor there: a crouching start came out x1.06, 33 mm off, against x1.00
        and 2 mm about that point)."""
        from .model import pose as pose_numpy

        V = pose_numpy(self.template, M, theta).vertices
        t = _floor_point(V) if floor_pivot else M[:3, 3]
        best = (-1.0, 1.0)
        for s in self.SCALE_SEARCH:
            self.nb.rasterize((t + s * (V - t)).astype(np.float32), self.raster_faces)
            score = float(np.mean(self._rendered_agreement(masks[None])[0]))
            if score > best[0]:
                best = (score, float(s))
        return best[1]

    # segment groups of the build fit: (what, segments sharing one factor)
    BUILD_GROUPS = (
        ("girth", ("pelvis", "torso")),
        ("girth", ("l_upperarm", "r_upperarm", "l_forearm", "r_forearm", "l_hand", "r_hand")),
        ("girth", ("l_thigh", "r_thigh", "l_shank", "r_shank", "l_foot", "r_foot")),
        # a bigger head the model cannot widen is explained by a longer torso (walking,
        # every segment x1.12 thicker: torso x1.12 long, elbow flexion biased 3.5 / 5.6 deg)
        ("girth", ("head",)),
        ("length", ("torso",)),
        ("length", ("l_upperarm", "r_upperarm", "l_forearm", "r_forearm")),
        ("length", ("l_thigh", "r_thigh", "l_shank", "r_shank")),
    )
    # the line search's steps, coarse to fine. The finest (2026-12-19): the start's uniform
    # scale, fitted with the template's girth, takes a thicker subject for a taller one, and
    # the trade of torso against leg length that undoes it is a 1-2 % move that 0.03
    # overshoots (a CMU walk, every segment x1.1 thicker, given masks, 24 frames: scale
    # x1.02, torso x0.94, pelvis 12.5 mm and spine 15.4 mm too high, 5.4 mm mean; with 0.015:
    # torso x0.955, legs x0.985, 5.1 / 7.9 mm, 3.1 mm mean, the run 66 s against 56 s on the
    # CPU; the slim subject of _search_arms_in_build 2.5 -> 2.6 mm, the girth-x1.3 one 4.1 ->
    # 3.9 mm, arms x1.21 -> x1.23)
    BUILD_STEPS = (0.06, 0.03, 0.015)
    BUILD_MIN_GAIN_MASKS = 1e-4  # a step's least gain in IoU on given masks (build_min_gain: segmented)
    # a step under this changes the silhouettes less: its least gain shrinks with it
    # (segmented: 0.002 -> 0.001 at 0.015; the thick T-pose walk above, level set, 24 frames:
    # pelvis 11.7 -> 4.2 mm, 5.7 -> 3.8 mm mean, elbow RMS 3.34 / 0.95 -> 3.26 / 1.49; the CMU
    # jump over the lab photo (template build) the same 5.9 mm; Pose2Sim frames 0-29 30 / 30
    # upright with a foot down, its build x1.06 -> x1.07 in trunk girth and torso length)
    BUILD_GAIN_STEP = 0.03

    def _search_arms_in_build(self, M, theta):
        """After an automatic start and the build fit: the arms searched again
        (:meth:`_search_arms`) on the start's silhouettes with the subject's build, where it
        differs from the template's. The start searched them in the template's build, whose
        trunk hides a slim subject's hanging arms: measured on a synthetic subject x0.90,
        girth x0.85, limbs x1.06 (CMU 14_14, given masks), both arms stayed 30-40 deg off
        after the build fit (elbows 36 / 43 mm, wrists 46 / 54 mm, the run kept them for 11
        frames); searched again 2.9 mm, the largest error of any joint 8 mm. Only on
        trusted silhouettes (masks, the empty-scene difference): on the Pose2Sim footage's
        median-difference ones the second search took frames 0-29 with a foot down from 26
        to 14 of 30."""
        start, self._start_silhouettes = self._start_silhouettes, None
        if start is None or not self.build:
            return M, theta
        masks = start[2]
        self._upload_pose(M, theta)
        score = float(np.mean(self._silhouette_iou(masks)))
        best = self._search_arms(masks, (score, M, theta))
        self.history = FrameHistory()  # the refits are not a history of this sequence
        return best[1], best[2]

    def _fit_build_first_frame(self, sequence, f0, use_masks, M, theta):
        """:meth:`fit_build` on frame ``f0``: its masks; or the silhouettes segmented from its
        images at the start pose, segmented again from the reshaped model and fitted again
        while the build changes (the level set starts from, and is pulled towards, the
        model's silhouettes: a heavier subject segmented from the template's looks less
        heavy), at most ``build_rounds`` times. A frame that cannot be read keeps the
        template's build."""
        try:
            if use_masks:
                M, theta = self.fit_build(self._frame_masks(sequence.masks(f0)), M, theta)
            else:
                images = self._prepare_images(sequence.frame(f0))
                for _ in range(max(1, int(self.config.build_rounds))):
                    before = dict(self.build)
                    M, theta, _ = self.track_frame(M, theta, images=images)
                    # segmented again at the fitted pose with the first round's weak shape
                    # pull: the later rounds' strong pull keeps the model's build
                    M, theta = self.fit_build(self._segment(images), M, theta, segmented=True)
                    if self.build == before:
                        break
        except (OSError, ValueError) as exc:
            warnings.warn(f"frame {f0}: {exc}; tracking with the build found so far")
        self.history = FrameHistory()  # the fits of the start are not a history of this sequence
        return M, theta

    # the bones whose summed lengths give a limb group's length factor (left and right)
    LIMB_BONES = {
        ("l_upperarm", "r_upperarm", "l_forearm", "r_forearm"): (("shoulder", "elbow"), ("elbow", "wrist")),
        ("l_thigh", "r_thigh", "l_shank", "r_shank"): (("hip", "knee"), ("knee", "ankle")),
    }

    def _limb_lengths_from_joints(self, centres: dict):
        """Start the build's arm and leg lengths from first-frame joint centres ``centres``
        ({name: (3,)}): the ratio of their summed bone lengths (shoulder-elbow-wrist,
        hip-knee-ankle, both sides) to the current model's at its inverse-kinematics fit
        to them. The silhouettes' line search (:meth:`fit_build`) goes on from there;
        another system's joint centres, defined otherwise, only move its start. Only the
        limbs: a neck or spine centre differs too much between systems to set the torso's
        length. Returns that fit when the model stays as it was (None when it changed).
        The model's lengths are taken in the fitted pose, not at rest: the
        shoulder's joint point migrates with the arm (4.21), and the template's own
        shoulder-elbow distance is 7 % shorter with the arms down than at rest (a CMU walk's
        first frame started the template subject's arms at x0.964, and the line search
        stopped at x0.994: left elbow flexion biased by -1.6 deg over the walk)."""
        from .model import pose as pose_numpy
        from .model.ik import fit_joint_centres

        model = self.model
        known = [n for n in model.centre_names if n in centres]
        ik = fit_joint_centres(model, known, np.stack([np.asarray(centres[n], np.float64) for n in known])[None])
        posed = pose_numpy(model, ik.M[0], ik.theta[0]).centres
        fitted = {n: np.asarray(posed[i], np.float64) for i, n in enumerate(model.centre_names)}
        factors = {}
        for (kind, segs), group in zip(self.BUILD_GROUPS, self._build_groups(model)):
            bones = self.LIMB_BONES.get(segs) if kind == "length" else None
            if bones is None or not group[1]:
                continue
            target = have = 0.0
            for side in ("l_", "r_"):
                names = [(side + a, side + b) for a, b in bones]
                if all(a in centres and b in centres and a in fitted and b in fitted for a, b in names):
                    target += sum(np.linalg.norm(np.asarray(centres[a]) - np.asarray(centres[b])) for a, b in names)
                    have += sum(np.linalg.norm(fitted[a] - fitted[b]) for a, b in names)
            if have > 0 and np.isfinite(target):
                lo, hi = self.config.build_range
                f = float(np.clip(round(target / have, 3), lo, hi))
                if abs(f - 1.0) > 0.01:
                    factors[group] = f
        if not factors:
            return ik
        base, scale = model, self.body_scale
        self.set_model(self._build_model(base, factors), scale, self._build_dict(factors))
        self._unbuilt = (base, scale)
        return None

    def _build_groups(self, model) -> list:
        """:attr:`BUILD_GROUPS` with the segments ``model`` has (a group may end up empty)."""
        return [(kind, tuple(sg for sg in segs if sg in model.segment_names)) for kind, segs in self.BUILD_GROUPS]

    @staticmethod
    def _build_dict(factors) -> dict:
        """{group: factor} as :attr:`build` holds it: {"girth": {segment: f}, "length": {...}}."""
        build = {"girth": {}, "length": {}}
        for (kind, segs), f in factors.items():
            for sg in segs:
                build[kind][sg] = round(float(f), 4)
        return build

    def _build_model(self, base, factors):
        from .model.ik import reshape_model

        lengths = {sg: f for (kind, segs), f in factors.items() if kind == "length" for sg in segs}
        girth = {sg: f for (kind, segs), f in factors.items() if kind == "girth" for sg in segs}
        return reshape_model(base, lengths=lengths, girth=girth)

    def _build_score(self, inside, factors, used) -> float:
        """Mean silhouette IoU over the cameras ``used`` (C,) bool of the model at the device
        pose with the image silhouettes (``img_mask``; ``inside`` (C, H, W) bool the same on
        the host), less the build prior. A whole model's IoU comes from the device's overlap
        counts; a partial model's needs the band around its silhouette, made on the host."""
        self._pose_and_render()
        if not self.partial:
            ious = self._agreement(self._overlap_counts())[0][used]
        else:  # the parts the model lacks are no evidence against its build
            R = self.nb.face_id.numpy() >= 0
            r = int(round(self.config.build_band_px))
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            ious = []
            for c in np.flatnonzero(used):
                img = inside[c] & (cv2.dilate(R[c].astype(np.uint8), kernel) > 0)
                union = np.count_nonzero(R[c] | img)
                ious.append(np.count_nonzero(R[c] & img) / union if union else 0.0)
        prior = self.config.build_prior * sum(((f - 1.0) / 0.1) ** 2 for f in factors.values())
        return float(np.mean(ious)) - prior if len(ious) else -prior

    def fit_build(self, masks, M, theta, segmented: bool = False):
        """Fit the subject's build to one frame's silhouettes ``masks`` (C, H, W), starting
        from the pose (``M``, ``theta``); returns the pose to track from. ``segmented``: the
        masks come from the level set (a partial model then keeps its torso's length).

        The factors of :attr:`BUILD_GROUPS` (girth about and length along each segment's
        bone axis, :func:`mocap.model.ik.reshape_model`, of the current, possibly scaled,
        model) are changed one at a time, and the torso's length against the legs', by a line
        search (steps :attr:`BUILD_STEPS`); each
        trial re-fits the pose by ``build_iterations`` ICP iterations and is scored by the
        mean silhouette IoU (for a partial model the image silhouette counts only within
        ``build_band_px`` of the model's) less ``build_prior`` per group for each 10 % off 1.
        The pose must be re-fitted: at the pose fitted with the template's build the
        template is a local optimum of its own (a heavier trunk is explained by the pose:
        torso girth x1.1 lowered that pose's IoU 0.913 -> 0.908, raised the true pose's
        0.876 -> 0.890). A trial is taken when it beats the best so far by
        :attr:`BUILD_MIN_GAIN_MASKS`, on ``segmented`` silhouettes by ``build_min_gain``.
        The tracker switches to the reshaped model (:attr:`build`) only when a trial beat
        the current build re-fitted the same way."""
        cfg = self.config
        masks = self._frame_masks(masks)
        inside = masks > 0
        # factors apply to the model before any build fit; a second fit goes on from the first
        current, current_build = self.model, dict(self.build)
        base, scale = self._unbuilt if self._unbuilt is not None else (self.model, self.body_scale)
        groups = [g for g in self._build_groups(base) if g[1]]
        if self.partial and segmented:
            # the torso's length slides an upper-body model's cut along the legs it lacks; a
            # level set started from that model's silhouette leaves a stub of the legs below
            # the cut, which a longer torso fills (noisy jumping jacks of the template's build:
            # x1.18, 36 mm mean joint error; without this group 4.2 mm). Given whole masks the
            # group stays: it also corrects a uniform scale fitted to the limbs' bones
            # (slimmer subject with shorter arms: 4.9 mm with it, 15.5 mm without)
            groups = [g for g in groups if g != ("length", ("torso",))]
        if not groups:
            return M, theta
        lo, hi = cfg.build_range
        n_it = max(1, int(cfg.build_iterations))
        gain = float(cfg.build_min_gain) if segmented else self.BUILD_MIN_GAIN_MASKS
        # uploads the masks and sets the camera weights; a camera whose silhouette the check
        # finds implausible (corrupted) is not fitted to
        M0, th0, info = self.track_frame(M, theta, masks=masks)
        used = np.asarray(info["cameras_used"], bool)
        contours = self._contour_levels(masks, n_it)
        # a trial build moves the joints by centimetres: each refit starts at the full outlier
        # floor and lowers it as a frame does (with the schedule's tail, at the final floor
        # throughout, the refits could not follow: the heavy subject's torso came out x1.045
        # against x1.09 and its hips 22 mm high, 11.9 mm mean joint error against 8.8)
        refit_floors = cfg.solver.floors([None] * n_it)

        def refit(factors, M, th):
            self.set_model(self._build_model(base, factors), scale)
            self._upload_pose(M, th)
            # the refits keep the frame's root prior (set_model keeps it; until 2026-12-20 it
            # zeroed it and pulled every refit towards the world origin: a lower_body start
            # 8.6 -> 205 mm, an upper_torso trunk grown x1.045 on a template subject) but damp
            # the joint angles towards the rest pose, as they always did: a limb hidden in the
            # start's silhouettes comes out of them (20 frames of a slim subject, given masks:
            # 3.5 mm, against 8.7 mm with the start's angles as the prior, a wrist 38 mm off)
            self.theta_prior.zero_()
            self._icp(masks, n_it, contours, refit_floors)
            M2, th2 = self._download_pose()
            return self._build_score(inside, factors, used), M2, th2

        factors = {g: float(current_build.get(g[0], {}).get(g[1][0], 1.0)) for g in groups}
        best = refit(factors, M0, th0)
        # one group at a time, and the torso against the legs: a subject with shorter legs
        # and a longer torso is as tall as the template, and coordinate steps alone stall
        # in that valley (legs x0.95, torso x1.04 were found as x1.00 and x0.97)
        directions = [{g: 1.0} for g in groups]
        torso, legs = ("length", ("torso",)), next((g for g in groups if g[0] == "length" and "l_thigh" in g[1]), None)
        if torso in factors and legs is not None:
            directions.append({torso: 1.0, legs: -1.0})
        improved = False
        for step in self.BUILD_STEPS:
            for d in directions:
                for sign in (1.0, -1.0):
                    moved = False
                    for _ in range(4):
                        trial = {**factors, **{g: float(np.clip(round(factors[g] + sign * c * step, 4), lo, hi))
                                               for g, c in d.items()}}
                        if trial == factors:
                            break
                        sc, M2, th2 = refit(trial, best[1], best[2])
                        if sc <= best[0] + gain * min(1.0, step / self.BUILD_GAIN_STEP):
                            break
                        factors, best, moved = trial, (sc, M2, th2), True
                    if moved:
                        improved = True
                        break
        if not improved:
            self.set_model(current, scale, current_build)
            return M0, th0
        if all(f == 1.0 for f in factors.values()):
            self.set_model(base, scale)
            self._unbuilt = None
            return best[1], best[2]
        self.set_model(self._build_model(base, factors), scale, self._build_dict(factors))
        self._unbuilt = (base, scale)
        return best[1], best[2]

    def _refine_scale(self, masks, best, step: float = 0.02):
        """Refine the fitted body scale by first-frame fits one ``step`` either side of it
        (given masks: their agreement judges); returns the best (score, M, theta)."""
        from .model.ik import scale_model

        s_best, model_best = self.body_scale, self.model
        for s in (s_best - step, s_best + step):
            self.set_model(scale_model(self.template, s), s)
            M, th, info = self.track_frame(best[1], best[2], masks=masks)
            score = float(np.mean(info["iou"]))
            if score > best[0]:
                best, s_best, model_best = (score, M, th), s, self.model
        self.set_model(model_best, s_best)
        return best

    def initial_pose(self, sequence, init, frame0):
        """First-frame pose from ``init`` (see :meth:`track`). From joint centres with the
        config's ``fit_scale``, the subject's body scale is fitted too and the tracker
        switches to the scaled model (:meth:`set_model`)."""
        from .model.ik import fit_joint_centres

        model = self.model
        if init is None:
            gt = getattr(sequence, "ground_truth_joints", None)
            if not gt:
                return self.auto_initial_pose(sequence, frame0)
            # ground truth is aligned to the sequence's (selected) frames
            init = {k: np.asarray(v)[frame0] for k, v in gt.items()}
        if isinstance(init, dict):
            names = [n for n in model.centre_names if n in init]
            if len(names) < 4:
                raise TrackerError(f"initial joint centres name only {names}; at least 4 of "
                                   f"{model.centre_names} are needed")
            targets = np.stack([np.asarray(init[n], np.float64) for n in names])[None]
            if not np.all(np.isfinite(targets)):
                raise TrackerError("the initial joint centres contain NaN")
            if self.config.fit_scale:
                # scaled from the template, whatever an earlier sequence made of the model
                ik = fit_joint_centres(self.template, names, targets, scale=True)
                if abs(ik.scale - 1.0) > self.config.scale_tolerance:
                    self.set_model(ik.model, ik.scale)
                elif self.model is not self.template:
                    self.set_model(self.template)
                self._unbuilt = None
            ik = self._limb_lengths_from_joints(dict(zip(names, targets[0]))) if self.config.fit_build else None
            if ik is None:  # the model changed (or was not fitted yet)
                ik = fit_joint_centres(self.model, names, targets)
            return ik.M[0], ik.theta[0]
        M, theta = init
        self._upload_pose(M, theta)  # validates
        return np.asarray(M, np.float64), np.asarray(theta, np.float64)
