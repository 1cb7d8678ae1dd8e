"""Segment the first frame of the four pose2sim lab videos and save ``docs/segmentation_real.png``.

Hand-free initialisation (no model, no clicks): the person is what differs from the median of
the video's 100 frames. Per camera, ``|frame 0 - median|`` (max over RGB) > 30 grey levels,
closed with a 15 px disk to join the limbs, the connected components of at least 15% of the
largest one's area with their holes filled, dilated by 8 px. The difference misses the parts of the body that stay still over the
clip (they are in the median too) and catches shadows, so it is a rough mask; the level set
then moves it to the colour boundary, with the shape term pulling toward it.

Usage: ``python tools/segment_real.py [--videos DIR] [--width 360] [--device cpu] [--out PNG]``
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VIDEOS = ROOT.parent / "shared" / "data" / "pose2sim-demo" / "videos"


def read_video(path: Path, width: int) -> np.ndarray:
    """All frames of a video as RGB uint8 (F, H, W, 3), resized to ``width`` (aspect kept)."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        h = int(round(frame.shape[0] * width / frame.shape[1]))
        frames.append(cv2.resize(frame, (width, h), interpolation=cv2.INTER_AREA)[..., ::-1])
    cap.release()
    if not frames:
        raise FileNotFoundError(f"no frames could be read from {path}")
    return np.stack(frames)


def median_difference_mask(frames: np.ndarray, threshold: int = 40) -> np.ndarray:
    """Rough person mask of frame 0 (bool (H, W)) from the difference to the median frame."""
    med = np.median(frames, axis=0).astype(np.int16)
    diff = np.abs(frames[0].astype(np.int16) - med).max(axis=-1) > threshold
    disk = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))  # noqa: E731
    m = cv2.morphologyEx(diff.astype(np.uint8), cv2.MORPH_OPEN, disk(1))
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, disk(15))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m)
    if n < 2:
        raise RuntimeError("no moving region found against the median frame")
    areas = stats[1:, cv2.CC_STAT_AREA]
    # the person may fall apart into a few blobs (legs still over the clip): keep the big ones
    keep = 1 + np.flatnonzero(areas >= 0.15 * areas.max())
    m = np.isin(labels, keep).astype(np.uint8)
    # fill holes: flood the background from the border, the rest is the person
    flood = m.copy()
    cv2.floodFill(flood, np.zeros((m.shape[0] + 2, m.shape[1] + 2), np.uint8), (0, 0), 1)
    m = m | (1 - flood)
    return cv2.dilate(m, disk(3)) > 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--videos", type=Path, default=DEFAULT_VIDEOS)
    ap.add_argument("--width", type=int, default=360, help="working width in pixels (portrait frames)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "segmentation_real.png")
    args = ap.parse_args(argv)

    import warp as wp

    from mocap.segment import SegmentConfig, Segmenter

    wp.config.quiet = True
    images, inits = [], []
    for cam in range(1, 5):
        frames = read_video(args.videos / f"cam0{cam}.mp4", args.width)
        images.append(frames[0])
        inits.append(median_difference_mask(frames))
    # the cameras differ by a few rows (1080 vs 1088 wide sources): crop to the smallest
    h = min(im.shape[0] for im in images)
    images = np.stack([im[:h] for im in images])
    inits = np.stack([m[:h] for m in inits])
    seg = Segmenter(SegmentConfig(shape_lambda=0.1), device=args.device)
    t0 = time.perf_counter()
    res = seg.segment(images, inits, extended_output=True)
    dt = time.perf_counter() - t0
    print(f"{len(images)} cameras of {images.shape[2]}x{images.shape[1]}: {res.iterations} iterations, "
          f"{dt * 1e3:.0f} ms on {args.device}; energy {res.energy[0].sum():.4g} -> {res.energy[-1].sum():.4g}")

    panels = []
    for c in range(len(images)):
        vis = images[c][..., ::-1].copy()
        fg = res.masks[c] > 0
        vis[fg] = (0.55 * vis[fg] + 0.45 * np.array([60, 200, 60])).astype(np.uint8)
        for mask, colour in ((inits[c], (0, 220, 255)), (fg, (40, 40, 255))):
            contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(vis, contours, -1, colour, 2)
        cv2.putText(vis, f"cam0{c + 1}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
        panels.append(vis)
    sheet = np.concatenate(panels, axis=1)
    legend = np.full((28, sheet.shape[1], 3), 255, np.uint8)
    cv2.putText(legend, "yellow: median-difference init   red: level-set contour   green: segmented",
                (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), np.concatenate([sheet, legend], axis=0))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
