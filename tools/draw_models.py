"""Draw docs/models.png: the built-in models at rest, segments coloured.

    python tools/draw_models.py [--out docs/models.png] [--resolution paper]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mocap.model import draw_models, load_model


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "models.png")
    ap.add_argument("--resolution", default="paper", choices=["paper", "full"])
    args = ap.parse_args()
    models = [load_model(n, resolution=args.resolution) for n in ("upper_torso", "lower_body", "full_body")]
    titles = [f"{m.name} ({m.n_dofs} DOF, {m.n_vertices} nodes)" for m in models]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    draw_models(models, views=("front", "side"), titles=titles, path=args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
