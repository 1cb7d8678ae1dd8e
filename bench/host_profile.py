"""Where a tracked frame's host time goes: cProfile over ``track_frame`` calls only (after a
warm-up frame; no start-up such as the background learnt from the frames), the entries
sorted by own time, with each one's callers for the largest.

    python bench/host_profile.py seg --device cuda:0 --frames 12
    python bench/host_profile.py masks --device cpu

On CUDA a launch returns before its kernel runs, so the own times are host work (Python,
NumPy, OpenCV, copies, and the waits of the read-backs in ``numpy``/``synchronize``)."""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kind", choices=["masks", "seg"])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--model", default="upper_torso")
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--callers", type=int, default=8, help="callers listed for this many of the largest")
    args = ap.parse_args(argv)

    import warp as wp

    import mocap
    from mocap.tracker import Tracker, TrackerConfig

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ab_track import bench_sequence

    seq = bench_sequence(args.kind == "masks", args.frames + 1)
    tr = Tracker(mocap.load_model(args.model), seq.cameras, config=TrackerConfig(), device=args.device)
    tr.track(seq, frames=[0])  # module loads, graph captures, the first frame's fits
    M, th = tr.initial_pose(seq, None, 0)

    def data(f):
        return {"masks": seq.masks(f)} if args.kind == "masks" else {"images": seq.frame(f)}

    M, th, _ = tr.track_frame(M, th, **data(0))
    frames = [data(f) for f in range(1, args.frames + 1)]  # read before the timed frames
    wp.synchronize()
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for d in frames:
        M, th, _ = tr.track_frame(M, th, **d)
    wp.synchronize()
    prof.disable()
    ms = (time.perf_counter() - t0) * 1e3 / len(frames)
    print(f"{args.model}, {args.kind}, {wp.get_device(args.device).name} ({args.device}), Warp {wp.config.version}: "
          f"{ms:.2f} ms a frame under the profiler, {len(frames)} frames")
    s = io.StringIO()
    st = pstats.Stats(prof, stream=s)
    st.sort_stats("tottime").print_stats(args.top)
    if args.callers:
        st.print_callers(args.callers)
    print(s.getvalue())


if __name__ == "__main__":
    main()
