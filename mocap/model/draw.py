"""Pictures of body models: flat-shaded orthographic views with segments coloured.

``draw_models([model, (model, posed_vertices), ...])`` returns a matplotlib Figure (Agg,
no display needed) with one column per entry and one row per view, so the same function
draws rest models and retargeted frames side by side.
"""

from __future__ import annotations

import numpy as np

__all__ = ["draw_models", "segment_colour"]

# same colour for the same body part in every model
_PALETTE_ORDER = [
    "pelvis", "torso", "head", "l_clavicle", "r_clavicle", "l_upperarm", "r_upperarm",
    "l_forearm", "r_forearm", "l_hand", "r_hand", "l_thigh", "r_thigh", "l_shank", "r_shank",
    "l_foot", "r_foot",
]

# view name -> (screen-x axis, screen-y axis, towards-viewer axis) in world coordinates
_VIEWS = {
    "front": (np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0])),
    "side": (np.array([0, -1.0, 0]), np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])),
    "back": (np.array([-1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, 1.0, 0])),
    "top": (np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), np.array([0, 0, 1.0])),
}


def segment_colour(name: str):
    """RGB of a segment name (tab20 by a fixed body-part order; unknown names hashed)."""
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    if name in _PALETTE_ORDER:
        k = _PALETTE_ORDER.index(name)
    else:
        k = sum(ord(c) for c in name) % 20
    return np.asarray(cmap(k % 20)[:3])


def _draw_one(ax, model, verts, view):
    from matplotlib.collections import PolyCollection

    sx, sy, towards = _VIEWS[view]
    F = model.faces
    tri = verts[F]  # (F, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    facing = n @ towards
    light = towards + 0.5 * sx + 0.7 * sy
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(np.abs(n @ light), 0, 1)
    seg = model.vertex_segment[F]
    # the face's segment: the majority of its three vertices (the first on a three-way tie)
    face_seg = np.where(seg[:, 1] == seg[:, 2], seg[:, 1], seg[:, 0])
    base = np.array([segment_colour(s) for s in model.segment_names])[face_seg]
    colours = base * shade[:, None]
    colours[model.face_open] = colours[model.face_open] * 0.5  # cut rim darker
    depth = tri.mean(1) @ towards
    keep = facing > -0.05  # back faces are hidden behind the front ones anyway
    order = np.argsort(depth[keep])
    poly = np.stack([tri @ sx, tri @ sy], axis=-1)[keep][order]
    ax.add_collection(PolyCollection(poly, facecolors=colours[keep][order], edgecolors="none", antialiased=False))
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def draw_models(entries, *, views=("front", "side"), titles=None, path=None, height=4.0, dpi=110):
    """Draw ``entries`` (each a BodyModel at rest, or ``(model, vertices (V, 3))`` for a
    posed one) in ``views`` ("front", "side", "back", "top"). One column per entry and
    view pair. Saves to ``path`` when given; returns the Figure."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    items = []
    for e in entries:
        model, verts = (e if isinstance(e, tuple) else (e, e.rest_vertices))
        items.append((model, np.asarray(verts, np.float64)))
    titles = titles or [m.name for m, _ in items]
    # one scale for all panels so the models compare in size
    spans = []
    for _, verts in items:
        for view in views:
            sx, sy, _ = _VIEWS[view]
            xy = np.stack([verts @ sx, verts @ sy], axis=1)
            spans.append((xy.min(0), xy.max(0)))
    width = max(hi[0] - lo[0] for lo, hi in spans) * 1.08
    ylo = min(lo[1] for lo, _ in spans) - 0.03
    yhi = max(hi[1] for _, hi in spans) + 0.03
    ncol = len(items) * len(views)
    aspect = width / (yhi - ylo)
    fig, axes = plt.subplots(1, ncol, figsize=(aspect * height * ncol, height + 0.4), squeeze=False)
    for i, (model, verts) in enumerate(items):
        for k, view in enumerate(views):
            ax = axes[0, i * len(views) + k]
            _draw_one(ax, model, verts, view)
            lo, hi = spans[i * len(views) + k]
            cx = 0.5 * (lo[0] + hi[0])
            ax.set_xlim(cx - 0.5 * width, cx + 0.5 * width)
            ax.set_ylim(ylo, yhi)
            ax.set_title(f"{titles[i]}\n{view}" if k == 0 else f"\n{view}", fontsize=8)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=dpi)
    return fig
