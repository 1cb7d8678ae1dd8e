"""Pictures that show whether tracking worked: overlays of the tracked model on the images,
and anatomical angles over time (matplotlib, Agg backend, headless)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["overlay_images", "overlay_contact_sheet", "plot_angles"]

_MODEL_COLOUR = (255, 60, 40)  # RGB outline of the tracked model
_MASK_COLOUR = (40, 220, 60)  # RGB outline of the image silhouette


def _outline(img, mask, colour, thickness=2):
    cnts, _ = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, cnts, -1, colour, thickness)


def _saved_silhouettes(folder, names, frame, size):
    out = []
    for name in names:
        p = Path(folder) / name / f"{frame:06d}.png"
        m = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) if p.is_file() else None
        if m is None:
            return None
        out.append(cv2.resize(m, size, interpolation=cv2.INTER_NEAREST))
    return np.stack(out)


def overlay_images(seq, result, model, frame_index: int, *, masks=None, silhouette_dir=None,
                   device="cpu") -> np.ndarray:
    """(C, H, W, 3) uint8 RGB: the images of one tracked frame with the model's silhouette
    outline (red) and the image silhouette used (green): ``masks``, else the sequence's
    masks, else the segmented silhouettes saved in ``silhouette_dir`` by ``mocap track``."""
    from .model import pose
    from .render import NodeBuffer

    f = int(result.frames[frame_index])  # the folder's frame number
    k = seq.selected_index(f) if hasattr(seq, "selected_index") else f
    imgs = np.array(seq.frame(k), copy=True)
    nb = NodeBuffer(seq.cameras, device=device)
    posed = pose(model, result.M[frame_index], result.theta[frame_index])
    nb.rasterize(posed.vertices.astype(np.float32), model.faces)
    sil = nb.face_id.numpy() >= 0
    if masks is None and getattr(seq, "has_masks", False):
        masks = seq.masks(k)
    if masks is None and silhouette_dir is not None:
        masks = _saved_silhouettes(silhouette_dir, seq.camera_names, f, (imgs.shape[2], imgs.shape[1]))
    for c in range(imgs.shape[0]):
        if masks is not None:
            _outline(imgs[c], masks[c], _MASK_COLOUR, 2)
        _outline(imgs[c], sil[c], _MODEL_COLOUR, 2)
    return imgs


def overlay_contact_sheet(seq, result, model, path, *, n_frames: int = 6, width: int = 1600,
                          silhouette_dir=None, device="cpu") -> Path:
    """A grid (cameras x frames) of overlays at evenly spaced tracked frames, saved as PNG."""
    n = len(result.frames)
    picks = np.unique(np.linspace(0, n - 1, min(n_frames, n)).round().astype(int))
    tiles = [overlay_images(seq, result, model, int(i), silhouette_dir=silhouette_dir, device=device)
             for i in picks]
    C = tiles[0].shape[0]
    H, W = tiles[0].shape[1:3]
    s = min(1.0, width / (W * len(picks)))
    th, tw = max(1, int(H * s)), max(1, int(W * s))
    sheet = np.full((C * th, len(picks) * tw, 3), 255, np.uint8)
    for j, t in enumerate(tiles):
        for c in range(C):
            sheet[c * th:(c + 1) * th, j * tw:(j + 1) * tw] = cv2.resize(t[c], (tw, th), interpolation=cv2.INTER_AREA)
            cv2.putText(sheet, f"{seq.camera_names[c]} f{int(result.frames[picks[j]])}", (j * tw + 6, c * th + 18),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return path


def plot_angles(result, path, *, truth_joints=None, fps=None) -> Path:
    """Anatomical angles (DESIGN section 6) of the tracked joint centres over time, with the
    truth's when given (``{name: (N, 3)}`` row n the folder's frame n, e.g. the
    ``ground_truth_joints`` of the whole sequence; the tracked ``result.frames`` pick the rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .evaluate import anatomical_angles

    fps = fps or result.fps or 30.0
    t = np.asarray(result.frames, float) / fps
    ours = anatomical_angles(result.joints())
    ref = anatomical_angles({k: np.asarray(v)[np.asarray(result.frames)] for k, v in truth_joints.items()}) if truth_joints else {}
    names = list(ours)
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 1.9 * max(1, len(names))), sharex=True, squeeze=False)
    for ax, name in zip(axes[:, 0], names):
        ax.plot(t, ours[name], color="tab:red", label="tracked")
        if name in ref:
            ax.plot(t, ref[name], color="k", lw=1, ls="--", label="truth")
        ax.set_ylabel(name.replace("_", " ") + " (deg)", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
