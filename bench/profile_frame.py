"""Where a tracked frame's time goes: its phases on the host, and its kernels on the device.

Tracks frames of the bundled jumping jacks (rendered once into a temporary folder as
``ab_track.py`` does: given masks on the noise background, or the noisy images with ``seg``)
and prints

- the wall time of ``Tracker.track_frame``'s steps (its direct calls of the Tracker's methods:
  the segmentation, the ICP rounds, the silhouette agreements, the uploads, ...), in ms a
  frame with calls a frame, over ``--frames`` frames after a first one;
- with ``--kernels``, on CUDA each kernel's and copy's device time a frame, from Warp's CUDA
  activity timer over 4 frames launched eagerly (``cuda_graph=False``: the graph replays the
  same kernels); on the CPU each kernel's thread time a frame (every ``wp.launch`` timed,
  the launch cache off).

    python bench/profile_frame.py masks --device cuda:0 --kernels
    python bench/profile_frame.py seg --model full_body

Writes nothing; the NOTES cite its printed tables (bench/NOTES.md sections 29-30).
"""

from __future__ import annotations

import argparse
import collections
import sys
import time
from pathlib import Path

STEPS = ["_segment", "_silhouette_iou", "_icp", "_download_pose", "_sampling_step", "_upload_pose", "_upload_masks",
         "_plausible_cameras", "_learn_background", "_remember", "_device_images", "_set_prediction"]


BATCH_STEPS = ["_reads", "_upload_poses", "_set_prediction", "_segment", "_pose_and_render", "_rendered_agreement",
               "_upload", "_first_levels", "_icp", "_download_poses", "_learn_background"]


def phases(tracker, seq, frames: int, *, steps=STEPS, frame_fn="track_frame", warm=None, timed_run=None) -> dict:
    """{step: (ms a frame, calls a frame)} of ``track_frame``'s direct calls, and its total
    (``frame_fn``, ``steps``, ``warm`` and ``timed_run``: the same for another frame method,
    such as the batch's ``_frame``)."""
    acc, cnt = collections.defaultdict(float), collections.defaultdict(int)
    state = {"depth": 0, "inside": False}

    def timed(name, fn):
        def call(*a, **k):
            state["depth"] += 1
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                state["depth"] -= 1
                if name == frame_name or (state["inside"] and state["depth"] == 1):
                    acc[name] += time.perf_counter() - t0
                    cnt[name] += 1
        return call

    frame_name = frame_fn
    plain_frame = getattr(tracker, frame_name)

    def frame(*a, **k):
        state["inside"] = True
        try:
            return plain_frame(*a, **k)
        finally:
            state["inside"] = False

    for name in steps:
        setattr(tracker, name, timed(name, getattr(tracker, name)))
    setattr(tracker, frame_name, timed(frame_name, frame))
    try:
        if warm is None:
            tracker.track(seq, frames=[0])  # module loads, graph captures, the first frame's fits
        else:
            warm()
        acc.clear(), cnt.clear()
        if timed_run is None:
            tracker.track(seq, frames=list(range(frames)))
        else:
            timed_run()
    finally:
        for name in list(steps) + [frame_name]:
            tracker.__dict__.pop(name, None)
    n = max(cnt[frame_name], 1)
    return {k: (1000 * v / n, cnt[k] / n) for k, v in sorted(acc.items(), key=lambda kv: -kv[1])}


def _activities(per: int) -> tuple[float, list]:
    """Ends the CUDA activity timing begun by the caller (after a synchronize): the device
    time over ``per`` frames (or steps) and rows (name, ms a frame, launches a frame, us
    each), largest first."""
    import warp as wp

    wp.synchronize()
    agg = collections.defaultdict(lambda: [0.0, 0])
    for r in wp.timing_end():
        agg[r.name][0] += r.elapsed
        agg[r.name][1] += 1
    rows = sorted(((name, t / per, n / per, 1000 * t / n) for name, (t, n) in agg.items()), key=lambda r: -r[1])
    return sum(r[1] for r in rows), rows


def kernels(tracker, seq) -> tuple[float, list]:
    """Device time a frame of every CUDA activity over frames 1-4 (eager launches)."""
    import warp as wp

    M, th = tracker.initial_pose(seq, None, 0)
    M, th, _ = tracker.track_frame(M, th, masks=seq.masks(0)) if seq.has_masks else \
        tracker.track_frame(M, th, images=seq.frame(0))
    wp.synchronize()
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    for f in range(1, 5):
        data = {"masks": seq.masks(f)} if seq.has_masks else {"images": seq.frame(f)}
        M, th, _ = tracker.track_frame(M, th, **data)
    return _activities(4)


def batch_windows(slots: int, frames: int) -> list:
    """``ab_track.py``'s batch windows: ``frames // 2`` frames each, from staggered starts."""
    n = max(2, frames // 2)
    return [list(range(i % (frames - n + 1), i % (frames - n + 1) + n)) for i in range(slots)]


def batch_kernels(bt, seq, windows) -> tuple[float, list]:
    """Device time a batch step of every CUDA activity over two steps (eager launches)."""
    import warp as wp

    bt.track([seq] * bt.slots, frames=[w[:1] for w in windows])
    wp.synchronize()
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    bt.track([seq] * bt.slots, frames=[w[1:3] for w in windows])
    return _activities(2)


def cpu_kernels(tracker, seq, frames: int) -> tuple[float, list]:
    """Thread time a frame of every ``wp.launch`` on the CPU over frames 1..``frames``-1 (each
    launch timed on the thread that made it: two camera groups' launches overlap in wall
    time, so the total can exceed the frame). Needs ``MOCAP_LAUNCH_CACHE=0`` (``main`` sets
    it), or the cached replays pass by ``wp.launch``."""
    import threading

    import warp as wp

    agg = collections.defaultdict(lambda: [0.0, 0])
    lock = threading.Lock()
    plain = wp.launch

    def timed_launch(kernel, *a, **k):
        t0 = time.perf_counter()
        try:
            return plain(kernel, *a, **k)
        finally:
            dt = time.perf_counter() - t0
            with lock:
                row = agg[getattr(kernel, "key", str(kernel))]
                row[0] += dt
                row[1] += 1

    tracker.track(seq, frames=[0])
    wp.launch = timed_launch
    try:
        tracker.track(seq, frames=list(range(1, frames)))
    finally:
        wp.launch = plain
    n = max(frames - 1, 1)
    rows = sorted(((name, 1000 * t / n, c / n, 1e6 * t / c) for name, (t, c) in agg.items()), key=lambda r: -r[1])
    return sum(r[1] for r in rows), rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kind", choices=["masks", "seg", "batch"],
                    help="given masks, segmentation from the images, or a batch of given-mask windows")
    ap.add_argument("--slots", type=int, default=16, help="sequences of the batch kind")
    ap.add_argument("--top", type=int, default=30, help="kernels listed")
    ap.add_argument("--model", default="upper_torso")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--kernels", action="store_true",
                    help="also each kernel's time a frame: device time on CUDA, thread time on the CPU")
    args = ap.parse_args(argv)
    if args.kernels and args.device.startswith("cpu"):
        import os

        os.environ["MOCAP_LAUNCH_CACHE"] = "0"  # before mocap's import: every launch through wp.launch

    import warp as wp

    import mocap
    from mocap.tracker import Tracker, TrackerConfig

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ab_track import bench_sequence

    seq = bench_sequence(args.kind != "seg", args.frames)
    model = mocap.load_model(args.model)
    if args.kind == "batch":
        return _batch(args, seq, model)
    tr = Tracker(model, seq.cameras, config=TrackerConfig(), device=args.device)
    print(f"{args.model}, {args.kind}, {wp.get_device(args.device).name} ({args.device}), Warp {wp.config.version}")
    print(f"{'track_frame step':28s} {'ms a frame':>11s} {'calls':>7s}")
    for name, (ms, calls) in phases(tr, seq, args.frames).items():
        print(f"{name:28s} {ms:11.2f} {calls:7.2f}")
    if args.kernels and not wp.get_device(args.device).is_cuda:
        total, rows = cpu_kernels(Tracker(model, seq.cameras, config=TrackerConfig(), device=args.device), seq,
                                  args.frames)
        print(f"\nkernel thread time {total:.2f} ms a frame (frames 1-{args.frames - 1}, plain launches)")
        for name, ms, n, us in rows[:args.top]:
            print(f"  {name[:44]:44s} {ms:8.3f} ms a frame {n:7.1f} a frame {us:8.1f} us each")
    elif args.kernels:
        eager = Tracker(model, seq.cameras, config=TrackerConfig(cuda_graph=False, fit_build=False), device=args.device)
        total, rows = kernels(eager, seq)
        print(f"\ndevice activities {total:.2f} ms a frame (eager launches, frames 1-4)")
        for name, ms, n, us in rows[:args.top]:
            print(f"  {name[:44]:44s} {ms:8.3f} ms a frame {n:7.1f} a frame {us:8.1f} us each")


def _batch(args, seq, model):
    """The batch kind: ``BatchTracker._frame``'s steps a batch step, then its kernels."""
    import warp as wp

    from mocap.batch import BatchTracker
    from mocap.tracker import TrackerConfig

    windows = batch_windows(args.slots, args.frames)
    bt = BatchTracker(model, seq.cameras, slots=args.slots, config=TrackerConfig(), device=args.device)
    print(f"{args.model}, batch of {args.slots} x {len(windows[0])} frames, {wp.get_device(args.device).name} "
          f"({args.device}), Warp {wp.config.version}")
    print(f"{'_frame step':28s} {'ms a step':>11s} {'calls':>7s}")
    steps = phases(bt, seq, args.frames, steps=BATCH_STEPS, frame_fn="_frame",
                   warm=lambda: bt.track([seq] * bt.slots, frames=[w[:1] for w in windows]),
                   timed_run=lambda: bt.track([seq] * bt.slots, frames=windows))
    for name, (ms, calls) in steps.items():
        print(f"{name:28s} {ms:11.2f} {calls:7.2f}")
    if args.kernels and wp.get_device(args.device).is_cuda:
        eager = BatchTracker(model, seq.cameras, slots=args.slots, config=TrackerConfig(cuda_graph=False),
                             device=args.device)
        total, rows = batch_kernels(eager, seq, windows)
        print(f"\ndevice activities {total:.2f} ms a step (eager launches, steps 2-3)")
        for name, ms, n, us in rows[:args.top]:
            print(f"  {name[:44]:44s} {ms:8.3f} ms a step {n:7.1f} a step {us:8.1f} us each")


if __name__ == "__main__":
    main()
