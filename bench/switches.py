"""The tracker's switchable speed-ups timed against their old settings in one process.

Some of the fast path's changes are attributes that can be set back on a built tracker, so
one warm machine times both settings without a second tree (and without compiling a second
set of kernel modules):

- ``ChainSolver.row_parts``: CUDA's constraint rows a thread per joint column (old: 1);
- ``ChainSolver.tile``: the tiled solve's tile size (old: 64);
- ``NodeBuffer.attributes``: the tracker's node buffer resolving face ids and the mask only
  (old: True, every per-pixel attribute);
- ``NodeBuffer.CUDA_BOUNDS``: the box-only raster and rim passes on CUDA (on since
  bench/NOTES.md section 51, where the boxes are found by a block reduction; old: off).

Parts (``--parts``, comma-separated):

- ``e2e``: 16 tracked frames (CUDA graphs) per setting, new / old / new / new with the box
  passes: the median frame, the ICP iterations and the errors against the truth;
- ``kernels``: each setting's kernels' device time a frame (``profile_frame.kernels``, eager
  launches), the 18 largest;
- ``reader``: ``profile_frame.phases`` with the read-ahead thread and with every read made
  inline on the tracking thread (is the agreements' host cost the reader's hand-offs of the
  interpreter lock?), and one agreement (``_silhouette_iou``) timed alone;
- ``batch``: a ``BatchTracker`` of 16 slots, 8-frame windows: the median step;
- ``cull``: ``TrackerConfig.cull_back_faces`` off / on / off / on (the raster pass drawing
  both sides, or skipping the back faces that cannot be seen; on by default): 16 tracked
  frames each, a batch of 16 slots each way, and on CUDA the raster
  passes' device time a frame.

    python bench/switches.py --device cuda:0
    python bench/switches.py --parts e2e,kernels --frames 16
    python bench/switches.py --parts cull --device cuda:0

Prints its rows; the NOTES cite them.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import sys
import time
from pathlib import Path

import numpy as np


class _InlinePool:
    """A ThreadPoolExecutor stand-in that runs each task at once on the caller's thread."""

    def __init__(self, *args, **kwargs):
        pass

    def submit(self, fn, *args, **kwargs):
        fut = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001  (handed to the caller, as a pool does)
            fut.set_exception(exc)
        return fut

    def shutdown(self, **kwargs):
        pass


def _settings(tracker, old: bool):
    """``old``: set the switchable attributes back to their settings before the change."""
    if old:
        tracker.solver.row_parts = 1
        if tracker.solver.tile is not None:
            tracker.solver.tile = 64
        tracker.nb.attributes = True
    return tracker


def _build(model, seq, device, *, old=False, bounds=None, **config):
    """A tracker with the new settings, or with ``old`` the old ones; ``bounds`` sets
    ``NodeBuffer.CUDA_BOUNDS`` for it (default: off with ``old``, else the class's)."""
    from mocap.render import NodeBuffer
    from mocap.tracker import Tracker, TrackerConfig

    default = NodeBuffer.CUDA_BOUNDS
    NodeBuffer.CUDA_BOUNDS = (not old and default) if bounds is None else bool(bounds)
    try:
        return _settings(Tracker(model, seq.cameras, config=TrackerConfig(**config), device=device), old)
    finally:
        NodeBuffer.CUDA_BOUNDS = default


def _tracked_row(label, tr, seq, frames):
    """Track ``frames`` frames after a first warm-up track and print the median and mean
    frame, the ICP iterations and the errors against the truth, after ``label``."""
    from bench_accuracy import errors

    tr.track(seq, frames=[0])  # module loads, graph captures
    res = tr.track(seq, frames=list(range(frames)))
    ms = np.asarray(res.diagnostics["seconds"][1:]) * 1e3
    e = errors(res, seq)
    elbow = [round(v["rms"], 3) for k, v in e["angles_deg"].items() if "elbow" in k]
    print(f"{label} median {np.median(ms):7.2f} ms  mean {np.mean(ms):7.2f} ms  iterations "
          f"{int(np.sum(res.diagnostics['iterations']))}  joints {e['mean_joint_mm']:.3f} mm  elbow {elbow}",
          flush=True)


def e2e(model, seq, device, frames):
    for tag, kw in (("new", {}), ("old", {"old": True}), ("new", {}), ("new, no box passes", {"bounds": False})):
        _tracked_row(f"e2e {tag:18s}", _build(model, seq, device, **kw), seq, frames)


def kernels(model, seq, device):
    from profile_frame import kernels as kernel_times

    for tag, kw in (("new", {}), ("old", {"old": True}), ("new, no box passes", {"bounds": False})):
        tr = _build(model, seq, device, cuda_graph=False, fit_build=False, **kw)
        total, rows = kernel_times(tr, seq)
        print(f"kernels {tag}: {total:.2f} ms a frame of device time")
        for name, ms, n, us in rows[:18]:
            print(f"  {name.split()[-1][:40]:40s} {ms:7.3f} ms a frame {n:6.1f} a frame {us:7.1f} us each", flush=True)


def reader(model, seq, device, frames):
    import mocap.tracker as mt
    from profile_frame import phases

    tr = _build(model, seq, device)
    tr.track(seq, frames=[0])
    real = mt.ThreadPoolExecutor
    try:
        for tag, pool in (("read-ahead thread", real), ("reads inline", _InlinePool)):
            mt.ThreadPoolExecutor = pool
            ph = phases(tr, seq, frames)
            print(f"phases, {tag}: " + "  ".join(f"{k} {v[0]:.2f} ms/{v[1]:.1f}" for k, v in list(ph.items())[:8]),
                  flush=True)
    finally:
        mt.ThreadPoolExecutor = real
    masks = np.asarray(seq.masks(3))
    for _ in range(5):
        tr._silhouette_iou(masks)
    t0 = time.perf_counter()
    for _ in range(50):
        tr._silhouette_iou(masks)
    print(f"one agreement alone (render, upload, counts): {1e3 * (time.perf_counter() - t0) / 50:.3f} ms", flush=True)


def batch(model, seq, device, frames, slots=16, label="", **config):
    from mocap.batch import BatchTracker
    from mocap.tracker import TrackerConfig

    window = max(2, min(8, frames // 2))
    windows = [list(range(i % (frames - window + 1), i % (frames - window + 1) + window)) for i in range(slots)]
    bt = BatchTracker(model, seq.cameras, slots=slots, config=TrackerConfig(**config), device=device)
    bt.track([seq] * slots, frames=[w[:1] for w in windows])
    res = bt.track([seq] * slots, frames=windows)
    step = np.median(np.concatenate([np.asarray(r.diagnostics["seconds"][1:]) for r in res])) * slots * 1e3
    print(f"batch x{slots}{label}: median step {step:.1f} ms, {slots * len(seq.cameras) * 1e3 / step:.0f} "
          f"camera-frames/s", flush=True)


def cull(model, seq, device, frames):
    import warp as wp

    from profile_frame import kernels as kernel_times

    for on in (False, True, False, True):
        tag = "front faces" if on else "both sides"
        _tracked_row(f"cull {tag:12s}", _build(model, seq, device, cull_back_faces=on), seq, frames)
    for on in (False, True):
        batch(model, seq, device, frames, label=f", {'front faces' if on else 'both sides'}", cull_back_faces=on)
    if not wp.get_device(device).is_cuda:
        return
    for on in (False, True):
        tr = _build(model, seq, device, cuda_graph=False, fit_build=False, cull_back_faces=on)
        total, rows = kernel_times(tr, seq)
        print(f"cull kernels, {'front faces' if on else 'both sides'}: {total:.2f} ms a frame of device time")
        for name, ms, n, us in rows:
            if any(k in name for k in ("raster_faces", "finish_bounds", "project_vertices_bounds", "resolve")):
                print(f"  {name.split()[-1][:40]:40s} {ms:7.3f} ms a frame {n:6.1f} a frame {us:7.1f} us each",
                      flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--model", default="upper_torso")
    ap.add_argument("--parts", default="e2e,kernels,reader,batch")
    args = ap.parse_args(argv)

    import warp as wp

    import mocap

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ab_track import bench_sequence

    seq = bench_sequence(True, args.frames)
    model = mocap.load_model(args.model)
    print(f"{args.model}, given masks, {wp.get_device(args.device).name} ({args.device}), Warp {wp.config.version}")
    parts = set(args.parts.split(","))
    cuda = wp.get_device(args.device).is_cuda
    if "e2e" in parts:
        e2e(model, seq, args.device, args.frames)
    if "kernels" in parts and cuda:
        kernels(model, seq, args.device)
    if "reader" in parts:
        reader(model, seq, args.device, args.frames)
    if "batch" in parts:
        batch(model, seq, args.device, args.frames)
    if "cull" in parts:
        cull(model, seq, args.device, args.frames)


if __name__ == "__main__":
    main()
