"""One kernel of this tree against the same kernel of another tree's source, on the same inputs.

Whole frames on this 2-core CPU drift by up to 1.5x within minutes, so a change worth a few
percent of a frame cannot be seen in alternated end-to-end runs. This tracks frames of the
bundled jumping jacks (``ab_track.bench_sequence``), keeps the arguments of the last
``--keep`` launches of ``KERNEL`` (a ``kernels/`` module's kernel, e.g.
``constraints.chain_rows``), then launches this tree's kernel and the other tree's (the
module file given, loaded under another name: its own Warp module) on copies of those
arguments, alternating, and prints the median time a launch of each and whether their
outputs agree (bit for bit, or their largest difference).

    python bench/kernel_ab.py constraints.chain_rows /tmp/old/kernels/constraints.py
    python bench/kernel_ab.py raster.raster_faces /tmp/old/kernels/raster.py --kind masks
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

import numpy as np


def _load_other(path: Path, name: str):
    """The other tree's kernel module, as a module of its own name (a Warp module of its own)."""
    import mocap.kernels  # noqa: F401  (the package its relative imports need)

    spec = importlib.util.spec_from_file_location(f"mocap.kernels._other_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return getattr(mod, name)


def _copy(a):
    import warp as wp

    return wp.clone(a) if isinstance(a, wp.array) else a


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("kernel", help="module.kernel of kernels/, e.g. constraints.chain_rows")
    ap.add_argument("other", type=Path, help="the other tree's kernels/MODULE.py")
    ap.add_argument("--kind", choices=["masks", "seg"], default="seg")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--keep", type=int, default=8, help="launches whose arguments are kept")
    ap.add_argument("--repeats", type=int, default=20, help="alternations over the kept launches")
    args = ap.parse_args(argv)
    os.environ["MOCAP_LAUNCH_CACHE"] = "0"  # every launch through wp.launch, where it is caught

    import warp as wp

    import mocap
    from mocap.tracker import Tracker, TrackerConfig

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ab_track import bench_sequence

    mod_name, kname = args.kernel.split(".")
    mine = getattr(importlib.import_module(f"mocap.kernels.{mod_name}"), kname)
    other = _load_other(args.other, kname)
    seq = bench_sequence(args.kind == "masks", max(args.frames, 2))
    tr = Tracker(mocap.load_model("upper_torso"), seq.cameras, config=TrackerConfig(), device="cpu")
    kept = []
    plain = wp.launch

    def catch(kernel, dim=None, inputs=(), outputs=(), **k):
        if kernel is mine:
            n_out = len(outputs)
            kept.append((dim, [_copy(a) for a in inputs], [_copy(a) for a in outputs], n_out))
            del kept[:-args.keep]
        return plain(kernel, dim=dim, inputs=inputs, outputs=outputs, **k)

    wp.launch = catch
    try:
        tr.track(seq, frames=list(range(args.frames)))
    finally:
        wp.launch = plain
    if not kept:
        raise SystemExit(f"no launch of {args.kernel} in {args.frames} frames")
    times = {"this": [], "other": []}
    agree = []
    for rep in range(args.repeats):
        for dim, ins, outs, _ in kept:
            res = {}
            order = ("this", "other") if rep % 2 == 0 else ("other", "this")
            for who in order:
                fresh = [_copy(a) for a in outs]  # the outputs as the launch found them
                k = mine if who == "this" else other
                t0 = time.perf_counter()
                wp.launch(k, dim=dim, inputs=ins, outputs=fresh, device="cpu")
                times[who].append(time.perf_counter() - t0)
                res[who] = [a.numpy() for a in fresh if isinstance(a, wp.array)]
            if rep == 0:
                diff = max((float(np.max(np.abs(x.astype(np.float64) - y))) if x.size else 0.0)
                           for x, y in zip(res["this"], res["other"]))
                agree.append(diff)
    for who in ("other", "this"):
        t = np.asarray(times[who]) * 1e6
        print(f"{args.kernel} {who:5s}  median {np.median(t):9.1f} us  p10 {np.percentile(t, 10):9.1f}  "
              f"p90 {np.percentile(t, 90):9.1f}  ({t.size} launches)")
    print(f"outputs: largest difference over the {len(kept)} kept launches {max(agree):.3g}"
          + (" (bit-equal)" if max(agree) == 0.0 else ""))


if __name__ == "__main__":
    main()
