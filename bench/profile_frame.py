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


def phases(tracker, seq, frames: int) -> dict:
    """{step: (ms a frame, calls a frame)} of ``track_frame``'s direct calls, and its total."""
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
                if name == "track_frame" or (state["inside"] and state["depth"] == 1):
                    acc[name] += time.perf_counter() - t0
                    cnt[name] += 1
        return call

    frame_fn = tracker.track_frame

    def track_frame(*a, **k):
        state["inside"] = True
        try:
            return frame_fn(*a, **k)
        finally:
            state["inside"] = False

    for name in STEPS:
        setattr(tracker, name, timed(name, getattr(tracker, name)))
    tracker.track_frame = timed("track_frame", track_frame)
    try:
        tracker.track(seq, frames=[0])  # module loads, graph captures, the first frame's fits
        acc.clear(), cnt.clear()
        tracker.track(seq, frames=list(range(frames)))
    finally:
        for name in STEPS + ["track_frame"]:
            tracker.__dict__.pop(name, None)
    n = max(cnt["track_frame"], 1)
    return {k: (1000 * v / n, cnt[k] / n) for k, v in sorted(acc.items(), key=lambda kv: -kv[1])}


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
    wp.synchronize()
    agg = collections.defaultdict(lambda: [0.0, 0])
    for r in wp.timing_end():
        agg[r.name][0] += r.elapsed
        agg[r.name][1] += 1
    rows = sorted(((name, t / 4, n / 4, 1000 * t / n) for name, (t, n) in agg.items()), key=lambda r: -r[1])
    return sum(r[1] for r in rows), rows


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
    ap.add_argument("kind", choices=["masks", "seg"], help="given masks, or segmentation from the images")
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

    seq = bench_sequence(args.kind == "masks", args.frames)
    model = mocap.load_model(args.model)
    tr = Tracker(model, seq.cameras, config=TrackerConfig(), device=args.device)
    print(f"{args.model}, {args.kind}, {wp.get_device(args.device).name} ({args.device}), Warp {wp.config.version}")
    print(f"{'track_frame step':28s} {'ms a frame':>11s} {'calls':>7s}")
    for name, (ms, calls) in phases(tr, seq, args.frames).items():
        print(f"{name:28s} {ms:11.2f} {calls:7.2f}")
    if args.kernels and not wp.get_device(args.device).is_cuda:
        total, rows = cpu_kernels(Tracker(model, seq.cameras, config=TrackerConfig(), device=args.device), seq,
                                  args.frames)
        print(f"\nkernel thread time {total:.2f} ms a frame (frames 1-{args.frames - 1}, plain launches)")
        for name, ms, n, us in rows[:30]:
            print(f"  {name[:44]:44s} {ms:8.3f} ms a frame {n:7.1f} a frame {us:8.1f} us each")
    elif args.kernels:
        eager = Tracker(model, seq.cameras, config=TrackerConfig(cuda_graph=False, fit_build=False), device=args.device)
        total, rows = kernels(eager, seq)
        print(f"\ndevice activities {total:.2f} ms a frame (eager launches, frames 1-4)")
        for name, ms, n, us in rows[:30]:
            print(f"  {name[:44]:44s} {ms:8.3f} ms a frame {n:7.1f} a frame {us:8.1f} us each")


if __name__ == "__main__":
    main()
