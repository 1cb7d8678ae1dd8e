"""End-to-end tracking: frames per second, per-stage times and accuracy (issue: tracker).

Cases (4 cameras, 656x490, 30 fps, the bundled CMU jumping-jacks clip rendered with the
full-resolution blended MakeHuman body):
- given masks, ``upper_torso`` and ``full_body`` — fps, ms per frame, mean joint error and
  elbow-flexion RMS against the ground truth;
- segmentation from the images (noisy variant) — the same;
- stages of one ICP iteration (pose + rasterise + rim, correspondences + rows + solve) and
  the per-frame host work (contour tracing and Fourier low-pass);
- low-pass matters: success rate over random starts perturbed by 15 deg per joint, with
  the low-pass schedule and without it.
Set MOCAP_BENCH_FRAMES / MOCAP_BENCH_STARTS to change the sizes.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from run import time_call

FRAMES = int(os.environ.get("MOCAP_BENCH_FRAMES", "16"))
STARTS = int(os.environ.get("MOCAP_BENCH_STARTS", "50"))
_CACHE = Path(tempfile.gettempdir()) / "mocap-bench-seq"


def _sequences():
    import mocap

    bvh = Path(mocap.__file__).parent / "data" / "cmu_14_14_jumping_jacks.bvh"
    clean, noisy = _CACHE / f"clean{FRAMES}", _CACHE / f"noisy{FRAMES}"
    if not (clean / "meta.json").is_file():
        mocap.synthesize(clean, bvh=bvh, frames=FRAMES, background="noise", seed=0)
    if not (noisy / "meta.json").is_file():
        mocap.synthesize(noisy, bvh=bvh, frames=FRAMES, background="noise", noise=8.0, seed=1)
    return clean, noisy


def _accuracy(res, seq):
    from bench_accuracy import errors

    e = errors(res, seq)
    return {"mean_joint_mm": e["mean_joint_mm"], "max_joint_mm": e["max_joint_mm"],
            "elbow_rms_deg": {k: v["rms"] for k, v in e["angles_deg"].items() if "elbow" in k},
            "lost_frames": e["lost_frames"]}


def _track_case(devices, seq_dir, model_name, use_masks, rows, label, n_frames):
    import mocap
    from mocap.tracker import Tracker, TrackerConfig

    for dev in devices:
        frames = list(range(min(n_frames, FRAMES)))
        seq = mocap.open_sequence(seq_dir, use_masks=use_masks)
        model = mocap.load_model(model_name)
        tr = Tracker(model, seq.cameras, config=TrackerConfig(), device=dev)
        tr.track(seq, frames=frames[:1])  # warm-up: module loads, graph capture
        t0 = time.perf_counter()
        res = tr.track(seq, frames=frames)
        dt = time.perf_counter() - t0
        secs = np.asarray(res.diagnostics["seconds"], float)
        rows.append({
            "case": f"track {label}", "impl": f"mocap {model_name}", "device": dev,
            "size": {"cameras": len(seq.cameras), "width": 656, "height": 490, "frames": len(frames),
                     "iterations": tr.config.iterations, "dofs": model.n_dofs},
            "median_ms": float(np.median(secs) * 1000), "min_ms": float(secs.min() * 1000),
            # fps: wall clock of Tracker.track (the start, the first frame's build fit and the
            # background sampling included); fps_frames: frames over their track_frame time
            "repeats": len(frames), "fps": len(frames) / dt, "fps_frames": len(frames) / float(secs.sum()),
            "camera_frames_per_s": len(frames) * len(seq.cameras) / dt, **_accuracy(res, seq),
            "reference_ms": 500.0, "note": "paper: 2 frames/s, 21 DOF, 4 cameras (2005)",
        })


def _batch_case(devices, seq_dir, model_name, rows, slots=16):
    """Batched tracking of ``slots`` sequences of one rig (windows of the clean sequence,
    each from its own first frame) in one launch per stage. The CPU runs a token case
    (2 slots, 2 frames): its threads run one after another, so batching gains nothing there."""
    import mocap
    from mocap.batch import BatchTracker
    from mocap.tracker import TrackerConfig

    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model(model_name)
    for dev in devices:
        import warp as wp

        B = slots if wp.get_device(dev).is_cuda else 2
        n = max(2, FRAMES // 2) if wp.get_device(dev).is_cuda else 2
        windows = [list(range(i % (FRAMES - n + 1), i % (FRAMES - n + 1) + n)) for i in range(B)]
        bt = BatchTracker(model, seq.cameras, slots=B, config=TrackerConfig(), device=dev)
        bt.track([seq] * B, frames=[w[:1] for w in windows])  # warm-up: module loads, graph capture
        t0 = time.perf_counter()
        res = bt.track([seq] * B, frames=windows)
        dt = time.perf_counter() - t0
        acc = [_accuracy(r, seq) for r in res]
        total = B * n
        rows.append({
            "case": f"track batched x{B}, given masks", "impl": f"mocap {model_name} BatchTracker", "device": dev,
            "size": {"sequences": B, "cameras": len(seq.cameras), "width": 656, "height": 490, "frames_each": n,
                     "iterations": bt.config.iterations, "dofs": model.n_dofs},
            "median_ms": dt * 1000 / n, "min_ms": dt * 1000 / n, "repeats": 1,
            "note": "ms per batch step (one frame of every sequence)",
            "fps": total / dt, "camera_frames_per_s": total * len(seq.cameras) / dt,
            "mean_joint_mm": float(np.mean([a["mean_joint_mm"] for a in acc])),
            "max_joint_mm": float(np.max([a["max_joint_mm"] for a in acc])),
            "lost_frames": int(sum(a["lost_frames"] for a in acc)),
        })
        rows.append({"case": f"stage: one ICP iteration of {B} sequences (graph replay on CUDA)", "impl": "warp",
                     "device": dev, "size": {"sequences": B, "cameras": len(seq.cameras), "dofs": model.n_dofs},
                     **time_call(bt.iterate, device=dev)})


def _variant_rows(tr, masks, size, dev):
    """The frame's device kernels against what they replaced, on one tracked frame
    (bench/NOTES.md section 8): the partial model's contour clipping (kernels against the
    NumPy reference with the face-id read-back it needs), the damped solve (tiled Cholesky
    against one thread per problem) and the pair search (chunked against one thread per
    pair). Every variant of a stage runs on the same buffers."""
    import warp as wp

    from mocap.tracker import clip_contours_reference

    rows = []
    sched, levels, lv = tr._contour_levels(tr._frame_masks(masks), tr.config.iterations)
    pts0, cnt0 = (a[:, 0] for a in lv.arrays())
    src_p = wp.array(pts0[:, None], dtype=wp.vec2, device=dev)
    src_c = wp.array(cnt0[:, None], dtype=wp.int32, device=dev)
    work_p, work_c = wp.empty_like(src_p), wp.empty_like(src_c)
    keep = wp.empty(work_p.shape, dtype=wp.int32, device=dev)
    lsize = {**size, "levels": len(levels)}

    def clip_device():
        wp.copy(work_p, src_p)
        wp.copy(work_c, src_c)
        tr._clip_levels(work_p, work_c, keep)

    def clip_numpy():
        out = tr._pose_and_render()
        V, fid = out.vertices.numpy()[0], tr.nb.face_id.numpy()
        M = tr._download_pose()[0]
        clip_contours_reference(tr.cameras, pts0.copy(), cnt0.copy(), M, tr.cut, tr.config, V, fid,
                                np.asarray(tr.model.faces))

    if tr.cut is not None:
        rows.append({"case": "stage: partial-model contour clipping (render + clip, all levels)",
                     "impl": "warp kernels", "device": dev, "size": lsize, **time_call(clip_device, device=dev)})
        rows.append({"case": "stage: partial-model contour clipping (render + clip, all levels)",
                     "impl": "numpy reference + read-back", "device": dev, "size": lsize,
                     **time_call(clip_numpy, device=dev, repeats=10)})
    sv = tr.solver
    tiled, chunk = sv.tiled, sv.match_chunk

    def solve(mode):
        sv.tiled = mode
        sv.solve(tr.theta, tr.theta_prior, tr.M_R, tr.M_t, tr.M_R_prior, tr.M_t_prior, tr.pivot_rest)

    def pairs(ch):
        sv.match_chunk = ch
        sv.hist.zero_()
        sv.match(tr.dcams, tr.img_count, tr.rim.batched["points"], tr.rim.batched["count"], tr.rim.batched["uv"],
                 tr.M_R, tr.M_t)

    for impl, mode in (("one thread per problem (solve_damped)", False),
                       ("tiled Cholesky (assemble_damped + solve_tiled)", True)):
        rows.append({"case": "stage: damped normal-equation solve", "impl": impl, "device": dev, "size": size,
                     **time_call(lambda m=mode: solve(m), device=dev)})
    tr._pose_and_render()
    for impl, ch in (("one thread per pair, pruned by chunk bounds (match_bounds + match_pairs)", 0),
                     ("chunks of 128 partners (match_partial + match_finish)", 128)):
        rows.append({"case": "stage: contour pairs (both directions)", "impl": impl, "device": dev, "size": size,
                     **time_call(lambda c=ch: pairs(c), device=dev)})
    sv.tiled, sv.match_chunk = tiled, chunk
    return rows


def _stage_rows(devices, seq_dir, rows):
    import mocap
    from mocap.lowpass import ContourLevels, contour_levels
    from mocap.tracker import Tracker, TrackerConfig

    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model("upper_torso")
    masks = seq.masks(0)
    size = {"cameras": 4, "width": 656, "height": 490, "dofs": model.n_dofs}
    for dev in devices:
        tr = Tracker(model, seq.cameras, config=TrackerConfig(), device=dev)
        M, th = tr.initial_pose(seq, None, 0)
        tr.track_frame(M, th, masks=masks)
        out = tr.poser.pose_device(tr.M_R, tr.M_t, tr.theta)
        rim = tr.rim
        stages = {
            "pose + rasterise + rim": tr._pose_and_render,
            "pairs + rows + normal equations + solve + update": lambda: tr.solver.step(
                tr.dcams, tr.img_count, rim.batched["points"], rim.batched["uv"], rim.batched["count"], tr.nb.batched["face_id"],
                tr.nb.batched["bary"], tr.cam_weight, out.R_post, out.t_post, out.solver_axes, out.points,
                tr.pivot_rest, tr.theta, tr.theta_prior, tr.M_R, tr.M_t, out.vertices,
                tr.M_R_prior, tr.M_t_prior),
            "one ICP iteration (graph replay on CUDA)": tr.iterate,
        }
        for name, fn in stages.items():
            rows.append({"case": f"stage: {name}", "impl": "warp", "device": dev, "size": size,
                         **time_call(fn, device=dev)})
        rows += _variant_rows(tr, masks, size, dev)
        # the levels as the tracker makes them on this device (ContourLevels.write: the
        # boundaries traced on the host, the transforms by kernels) against the host's FFTs
        sched = list(dict.fromkeys(TrackerConfig().schedule()))
        g = tr.schedule_graph()
        frame = tr._frame_masks(masks)[None]
        rows.append({"case": "stage: contour tracing + Fourier low-pass (per frame, all levels)",
                     "impl": "cv2 tracing + warp kernels (ContourLevels.write)", "device": dev,
                     "size": {**size, "levels": len(sched)},
                     **time_call(lambda: ContourLevels(frame, 600, sched).write(g.pts, g.count, g._scratch),
                                 device=dev)})
    rows.append({"case": "stage: contour tracing + Fourier low-pass (per frame, all levels)",
                 "impl": "numpy+cv2", "device": "host", "size": {**size, "levels": len(sched)},
                 **time_call(lambda: [contour_levels(m, 600, sched) for m in masks])})


def _lowpass_rows(devices, seq_dir, rows, model_name="upper_torso"):
    import mocap
    from mocap.model import pose
    from mocap.tracker import Tracker, TrackerConfig

    dev = devices[-1]  # the fastest device present
    seq = mocap.open_sequence(seq_dir, use_masks=True)
    model = mocap.load_model(model_name)
    masks = seq.masks(0)
    truth = {n: v[0] for n, v in seq.ground_truth_joints.items()}
    names = [n for n in model.centre_names if n in truth]
    lim = model.joint_limits
    for lowpass in (True, False):
        tr = Tracker(model, seq.cameras, config=TrackerConfig(lowpass=lowpass, sampling=False), device=dev)
        M0, th0 = tr.initial_pose(seq, None, 0)
        rng = np.random.default_rng(123)
        errs = []
        t0 = time.perf_counter()
        for _ in range(STARTS):
            th = np.clip(th0 + np.radians(15.0) * rng.choice([-1.0, 1.0], model.n_joints), lim[:, 0], lim[:, 1])
            M, theta, _ = tr.track_frame(M0, th, masks=masks)
            c = pose(model, M, theta).centres
            errs.append(np.mean([np.linalg.norm(c[model.centre_names.index(n)] - truth[n]) for n in names]))
        dt = (time.perf_counter() - t0) / STARTS
        errs = np.array(errs) * 1000
        rows.append({"case": f"low-pass: random starts, 15 deg per joint ({model_name})", "impl": "with schedule" if lowpass else "no low-pass",
                     "device": dev, "size": {"starts": STARTS, "iterations": tr.config.iterations},
                     "median_ms": dt * 1000, "min_ms": dt * 1000, "repeats": STARTS,
                     "success_rate_30mm": float(np.mean(errs < 30)), "median_error_mm": float(np.median(errs))})


def run(devices):
    clean, noisy = _sequences()
    rows = []
    _stage_rows(devices, clean, rows)
    _track_case(devices, clean, "upper_torso", True, rows, "given masks", FRAMES)
    _track_case(devices, clean, "full_body", True, rows, "given masks", FRAMES)
    _batch_case(devices, clean, "upper_torso", rows)
    # segmentation is slow on the CPU backend: fewer frames there
    for dev in devices:
        _track_case([dev], noisy, "full_body", False, rows, "segmentation (noisy)", FRAMES if dev != "cpu" else 3)
    _lowpass_rows(devices, clean, rows)
    return rows


if __name__ == "__main__":
    from run import standalone

    standalone("tracker", run)
