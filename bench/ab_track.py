"""A/B of one tracking case between two trees of the code.

Run it once per tree, alternating (old, new, old, new) on the same warm machine, with
``PYTHONPATH`` pointing at that tree's installed package; each run appends one JSON line
to ``OUT/trab.jsonl``: the median and mean ``track_frame`` time (the first frame left out),
the ICP iterations of every frame, the errors against the ground truth, and the process's
CPU time over the run (``cpu_s``: every thread, the first frame's build fit included;
steadier than the wall clock where the machine is shared). The sequence is the bundled jumping jacks rendered once into a temporary folder (given masks: the noise
background; ``seg``: the noisy images, as in ``bench_tracker.py``).

    PYTHONPATH=/tmp/site_old python bench/ab_track.py old results/ 16 upper_torso masks
    PYTHONPATH=/tmp/site     python bench/ab_track.py new results/ 16 upper_torso masks

``--profile`` also writes a cProfile of the timed run (cumulative and own time).
``batch``: a ``BatchTracker`` of ``--slots`` windows of the given-mask sequence (each from its
own first frame, ``frames // 2`` frames each, as ``bench_tracker.py``); the row's times are
per batch step (one frame of every slot).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_sequence(use_masks: bool, frames: int):
    """The bundled jumping jacks, rendered once into a temporary folder: given masks on the
    noise background, or (``use_masks`` False) the noisy images (pixel noise 8)."""
    import mocap

    seq_dir = Path(tempfile.gettempdir()) / f"mocap-ab-{'masks' if use_masks else 'seg'}{frames}"
    if not (seq_dir / "meta.json").is_file():
        bvh = Path(mocap.__file__).parent / "data" / "cmu_14_14_jumping_jacks.bvh"
        noise = {} if use_masks else {"noise": 8.0}
        mocap.synthesize(seq_dir, bvh=bvh, frames=frames, background="noise", seed=0 if use_masks else 1, **noise)
    return mocap.open_sequence(seq_dir, use_masks=use_masks)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("label", help="name of the tree in the output (old, new, ...)")
    ap.add_argument("out", type=Path, help="folder for trab.jsonl, the poses and profiles")
    ap.add_argument("frames", type=int)
    ap.add_argument("model", help="bundled model name (upper_torso, full_body)")
    ap.add_argument("kind", choices=["masks", "seg", "batch"],
                    help="given masks, segmentation from the images, or a batch of given-mask windows")
    ap.add_argument("--slots", type=int, default=16, help="sequences of the batch kind")
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args(argv)

    import mocap
    from mocap.tracker import Tracker, TrackerConfig

    seq = bench_sequence(args.kind != "seg", args.frames)
    model = mocap.load_model(args.model)
    if args.kind == "batch":
        return _batch(args, seq, model)
    tr = Tracker(model, seq.cameras, config=TrackerConfig(), device=args.device)
    t0 = time.perf_counter()
    tr.track(seq, frames=[0])  # module loads, graph captures
    warm = time.perf_counter() - t0
    prof = cProfile.Profile() if args.profile else None
    t0, c0 = time.perf_counter(), time.process_time()
    if prof:
        prof.enable()
    res = tr.track(seq, frames=list(range(args.frames)))
    if prof:
        prof.disable()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    args.out.mkdir(parents=True, exist_ok=True)
    tag = f"{args.label}_{args.model}_{args.kind}"
    if prof:
        text = []
        for key in ("cumulative", "tottime"):
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats(key).print_stats(60 if key == "cumulative" else 40)
            text.append(s.getvalue())
        (args.out / f"prof_{tag}.txt").write_text("\n\n".join(text))
    secs = np.asarray(res.diagnostics["seconds"], float)
    np.save(args.out / f"poses_{tag}.npy", np.asarray(res.theta))
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_accuracy import errors

    e = errors(res, seq)
    row = {"label": args.label, "model": args.model, "kind": args.kind, "frames": args.frames, "device": args.device,
           "warm_s": round(warm, 2), "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
           "median_ms": round(float(np.median(secs[1:]) * 1000), 2), "mean_ms": round(float(np.mean(secs[1:]) * 1000), 2),
           "iterations": np.asarray(res.diagnostics["iterations"]).tolist(), "secs": np.round(secs, 4).tolist(),
           "mean_joint_mm": e["mean_joint_mm"], "max_joint_mm": e["max_joint_mm"],
           "elbow": {k: v["rms"] for k, v in e["angles_deg"].items() if "elbow" in k}}
    print(json.dumps(row))
    with open(args.out / "trab.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")


def _batch(args, seq, model):
    from mocap.batch import BatchTracker
    from mocap.tracker import TrackerConfig

    B, n = args.slots, max(2, args.frames // 2)
    windows = [list(range(i % (args.frames - n + 1), i % (args.frames - n + 1) + n)) for i in range(B)]
    bt = BatchTracker(model, seq.cameras, slots=B, config=TrackerConfig(), device=args.device)
    t0 = time.perf_counter()
    bt.track([seq] * B, frames=[w[:1] for w in windows])  # module loads, graph captures
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = bt.track([seq] * B, frames=windows)
    wall = time.perf_counter() - t0
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_accuracy import errors

    errs = [errors(r, seq) for r in res]
    row = {"label": args.label, "model": args.model, "kind": "batch", "slots": B, "frames_each": n,
           "device": args.device, "warm_s": round(warm, 2), "wall_s": round(wall, 3),
           "step_ms": round(wall * 1000 / n, 2), "camera_frames_per_s": round(B * n * len(seq.cameras) / wall, 1),
           "mean_joint_mm": float(np.mean([e["mean_joint_mm"] for e in errs])),
           "max_joint_mm": float(np.max([e["max_joint_mm"] for e in errs]))}
    print(json.dumps(row))
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "trab.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
