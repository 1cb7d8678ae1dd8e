"""Draw docs/retarget.png: one retargeted BVH frame, model segments coloured, BVH centres as dots.

    python tools/draw_retarget.py [--bvh mocap/data/cmu_14_14_jumping_jacks.bvh] [--out docs/retarget.png]

The frame shown is the one with the highest wrists (arms up in the jumping jacks). Dots are
the BVH's own joint centres scaled to the model (the retargeting targets); crosses are the
fitted model's centres.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mocap.model import draw_models, load_model, pose
from mocap.model.draw import _VIEWS
from mocap.model.retarget import retarget_bvh

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bvh", type=Path, default=ROOT / "mocap" / "data" / "cmu_14_14_jumping_jacks.bvh")
    ap.add_argument("--model", default="full_body")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "retarget.png")
    args = ap.parse_args()
    model = load_model(args.model)
    r = retarget_bvh(model, args.bvh, fps=30.0)
    wrists = [r.names.index(n) for n in ("l_wrist", "r_wrist") if n in r.names]
    f = int(np.argmax(r.centres[:, wrists, 2].min(axis=1))) if wrists else 0
    verts = pose(model, r.M[f], r.theta[f]).vertices
    views = ("front", "side")
    title = (f"{args.bvh.stem}, frame {int(r.source.frames[f])}\non {model.name},"
             f" centres {r.mean_distance_mm[f]:.1f} mm apart")
    fig = draw_models([(model, verts)], views=views, titles=[title])
    for ax, view in zip(fig.axes, views):
        sx, sy, _ = _VIEWS[view]
        tgt, fit = r.target_centres[f], r.centres[f]
        ax.scatter(tgt @ sx, tgt @ sy, s=14, c="black", zorder=5, label="BVH centres (scaled)")
        ax.scatter(fit @ sx, fit @ sy, s=22, c="white", marker="x", linewidths=1.0, zorder=6, label="model centres")
    fig.axes[0].legend(loc="lower left", fontsize=6, framealpha=0.8)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out} (frame {f}, {r.mean_distance_mm[f]:.1f} mm)")


if __name__ == "__main__":
    main()
