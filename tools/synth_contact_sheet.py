"""Contact sheet (cameras x frames) of a synthetic sequence: ``docs/synth_contact_sheet.png``.

    python tools/synth_contact_sheet.py [--bvh FILE] [--out docs/synth_contact_sheet.png]

Synthesises a short sequence (real CMU motion retargeted onto ``full_body``, 4 cameras,
textured background, mild noise, one corrupted image) into a temporary folder, then tiles
``images/<cam>/<frame>.png`` with each image's mask outline drawn in, one row per camera.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def contact_sheet(seq: Path, frames, *, tile_width: int = 250) -> np.ndarray:
    """BGR image: rows = cameras, columns = ``frames`` of the sequence folder ``seq``."""
    meta = json.loads((seq / "meta.json").read_text())
    rows = []
    for cam in meta["cameras"]:
        tiles = []
        for t in frames:
            img = cv2.imread(str(seq / "images" / cam / f"{t:06d}.png"))
            mask = cv2.imread(str(seq / "masks" / cam / f"{t:06d}.png"), cv2.IMREAD_GRAYSCALE)
            contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(img, contours, -1, (0, 230, 255), 1)
            s = tile_width / img.shape[1]
            img = cv2.resize(img, (tile_width, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
            cv2.putText(img, f"{cam} f{t}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                        cv2.LINE_AA)
            tiles.append(cv2.copyMakeBorder(img, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=(30, 30, 30)))
        rows.append(np.concatenate(tiles, axis=1))
    return np.concatenate(rows, axis=0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bvh", default=str(ROOT / "mocap" / "data" / "cmu_14_14_jumping_jacks.bvh"))
    p.add_argument("--out", default=str(ROOT / "docs" / "synth_contact_sheet.png"))
    p.add_argument("--frames", type=int, default=60, help="frames to synthesise")
    p.add_argument("--columns", type=int, default=5, help="frames shown")
    args = p.parse_args(argv)

    from mocap.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        res = synthesize(tmp, bvh=args.bvh, model="full_body", resolution="full", frames=args.frames,
                         background="noise", noise=2.0, corrupt_fraction=1.0 / (4 * args.frames), seed=3)
        shown = np.linspace(0, res.n_frames - 1, args.columns).round().astype(int).tolist()
        for bad in res.corrupted:  # show the corrupted image too
            if bad["frame"] not in shown:
                shown[-1] = bad["frame"]
        sheet = contact_sheet(Path(tmp), sorted(shown))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(args.out, sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]}) frames {sorted(shown)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
