"""Synthetic multi-view sequences with ground truth (DESIGN section 5).

``synthesize`` poses a body model along a motion (a BVH file retargeted onto the model, or
given (M, theta) arrays), renders it with ``NodeBuffer`` into N cameras on a ring, and writes a
sequence folder that ``mocap track`` reads:

```
OUT/
  calibration.toml           # the rig (mocap.calibration.save_calibration)
  images/<cam>/000000.png    # RGB: Lambert-shaded model over the background, variants applied
  masks/<cam>/000000.png     # 0 / 255: the model's rasterised silhouette (clean ground truth)
  ground_truth/joints.csv    # frame,joint,x,y,z — the model's named centres, metres, world
  ground_truth/angles.csv    # frame,<angles> — mocap.evaluate.anatomical_angles of the centres
  ground_truth/pose.npz      # M (T, 4, 4), theta (T, J), centres (T, N, 3), model, names
  meta.json                  # fps, n_frames, model, bvh, seed, variants, corrupted frames
```

Decisions:
- Rig: camera k at azimuth ``pi/4 + 2 pi k / N`` around the motion's mean pelvis position
  (the subject faces -Y, so no camera looks exactly at the front or back), at distance
  ``radius`` and height ``heights[k % len(heights)]``, looking at the subject's mid height.
  Without ``focal`` the focal length is the largest that keeps every posed vertex of the
  sequence inside every image with a 5 % margin.
- Shading: per-pixel normals interpolated from vertex normals, two world-fixed directional
  lights plus ambient, albedo by segment. ``colours="clothes"`` (default) paints skin on head,
  forearms and hands, a shirt on torso and upper arms, trousers and shoes; ``"segments"`` one
  hue per segment; ``"skin"`` one skin tone everywhere. Pixels are sampled at their centres,
  without anti-aliasing, so the images' model pixels are exactly the masks' foreground.
- Variants (applied in this order to the images, never to the masks): brightness ``flicker``
  (a gain 1 + flicker * U(-1, 1) per image), Gaussian ``blur`` (sigma, pixels), Gaussian pixel
  ``noise`` (sigma, grey levels of 255), and corrupted images as in the paper's Fig. 33 (row
  bands shifted sideways, garbage blocks) in a ``corrupt_fraction`` of the (frame, camera)
  images, listed in ``meta.json``. ``corrupt_masks=True`` corrupts those masks the same way,
  for testing trackers that use given masks.
- Determinism: every random draw comes from ``numpy.random.default_rng((seed, purpose,
  frame, camera))``, so a sequence is reproduced exactly by its seed whatever the order of work.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .camera import Camera
from .evaluate import anatomical_angles, write_angles_csv, write_joints_csv
from .render import NodeBuffer

__all__ = ["SynthError", "SynthResult", "synthesize", "ring_cameras", "render_images", "SEGMENT_COLOURS"]


class SynthError(ValueError):
    """Options for a synthetic sequence are inconsistent or a resource is missing."""


@dataclass
class SynthResult:
    """What ``synthesize`` wrote.

    Fields:
        path: the sequence folder.
        cameras: list[Camera], the rig as written to calibration.toml.
        n_frames: frames written.
        corrupted: list of {"frame", "camera", "kinds"} dicts of corrupted images.
    """

    path: Path
    cameras: list
    n_frames: int
    corrupted: list


# RGB albedo in [0, 1]
_SKIN = (0.86, 0.66, 0.54)
_SHIRT = (0.20, 0.38, 0.62)
_TROUSERS = (0.24, 0.24, 0.28)
_SHOES = (0.35, 0.22, 0.14)
#: segment name -> albedo for colours="clothes"; unknown segments get the shirt colour
SEGMENT_COLOURS = {
    "head": _SKIN, "l_forearm": _SKIN, "r_forearm": _SKIN, "l_hand": _SKIN, "r_hand": _SKIN,
    "torso": _SHIRT, "l_clavicle": _SHIRT, "r_clavicle": _SHIRT, "l_upperarm": _SHIRT,
    "r_upperarm": _SHIRT, "pelvis": _TROUSERS, "l_thigh": _TROUSERS, "r_thigh": _TROUSERS,
    "l_shank": _TROUSERS, "r_shank": _TROUSERS, "l_foot": _SHOES, "r_foot": _SHOES,
}
# world directions towards the lights, with intensities; plus ambient
_LIGHTS = ((np.array([0.4, -0.7, 0.8]), 0.75), (np.array([-0.6, 0.5, 0.3]), 0.35))
_AMBIENT = 0.25
_PLAIN_BACKGROUND = (0.72, 0.72, 0.69)
# random-stream purposes (the second element of every seed tuple)
_BG, _FLICKER, _NOISE, _CORRUPT_PICK, _CORRUPT = range(5)


def _albedo(model, colours: str) -> np.ndarray:
    """(S, 3) float albedo per segment."""
    names = list(model.segment_names)
    if colours == "clothes":
        return np.array([SEGMENT_COLOURS.get(n, _SHIRT) for n in names], float)
    if colours == "skin":
        return np.tile(np.array(_SKIN, float), (len(names), 1))
    if colours == "segments":
        hues = (np.arange(len(names)) * 0.618034) % 1.0
        hsv = np.stack([hues * 179, np.full_like(hues, 150), np.full_like(hues, 200)], -1)
        rgb = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
        return rgb.astype(float) / 255.0
    raise SynthError(f"colours must be 'clothes', 'segments' or 'skin', got {colours!r}")


def ring_cameras(n_cameras: int, *, centre, radius: float, heights, target_height: float,
                 focal: float, size) -> list[Camera]:
    """N cameras ``cam_01``... on a ring around ``centre`` (x, y) at ``radius`` metres,
    heights cycling through ``heights``, looking at (centre, target_height)."""
    if n_cameras < 1:
        raise SynthError(f"n_cameras must be >= 1, got {n_cameras}")
    if not radius > 0:
        raise SynthError(f"radius must be positive metres, got {radius}")
    hs = np.atleast_1d(np.asarray(heights, float))
    cx, cy = float(centre[0]), float(centre[1])
    cams = []
    for k in range(n_cameras):
        a = np.pi / 4 + 2 * np.pi * k / n_cameras
        eye = [cx + radius * np.cos(a), cy + radius * np.sin(a), hs[k % hs.size]]
        cams.append(Camera.look_at(f"cam_{k + 1:02d}", eye, [cx, cy, target_height],
                                   focal=float(focal), size=tuple(size)))
    return cams


def _fit_focal(cams: list[Camera], points: np.ndarray, margin: float = 0.05) -> float:
    """Largest focal length keeping ``points`` (n, 3) inside every (unit-focal) camera."""
    best = np.inf
    for cam in cams:
        Xc = cam.to_camera(points)
        if np.any(Xc[:, 2] <= 0.1):
            raise SynthError(f"camera {cam.name} is inside or behind the subject; increase radius")
        xn = np.abs(Xc[:, :2] / Xc[:, 2:3]).max(axis=0)
        w, h = cam.size
        best = min(best, (1 - 2 * margin) * (w / 2) / xn[0], (1 - 2 * margin) * (h / 2) / xn[1])
    return float(best)


def _background(kind, size, cam_index: int, seed: int) -> np.ndarray:
    """(H, W, 3) float RGB in [0, 1], static over the sequence."""
    w, h = size
    if kind == "plain":
        return np.broadcast_to(np.array(_PLAIN_BACKGROUND), (h, w, 3)).copy()
    if kind == "noise":
        rng = np.random.default_rng((seed, _BG, 0, cam_index))
        img = np.zeros((h, w, 3))
        # octaves of smoothed noise, mostly brightness with a little colour: clutter at
        # several scales, like a lab wall with equipment, not a rainbow
        def field(shape, sigma):
            f = cv2.GaussianBlur(rng.normal(size=shape), (0, 0), sigma)
            return (f - f.mean()) / max(f.std(), 1e-9)

        for scale, amp in ((1 / 16, 0.14), (1 / 50, 0.08), (1 / 200, 0.04)):
            sigma = max(1.0, scale * w)
            img += amp * (field((h, w), sigma)[..., None] + 0.4 * field((h, w, 3), sigma))
        return np.clip(np.array(_PLAIN_BACKGROUND) - 0.1 + img, 0.0, 1.0)
    path = Path(kind)
    if not path.is_file():
        raise SynthError(f"background must be 'plain', 'noise' or an image file; {kind!r} is none")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SynthError(f"background image {path} could not be read (not an image OpenCV knows)")
    ih, iw = bgr.shape[:2]
    s = max(w / iw, h / ih)
    img = cv2.resize(bgr, (int(np.ceil(iw * s)), int(np.ceil(ih * s))), interpolation=cv2.INTER_AREA)
    # each camera sees another part of the picture
    extra = img.shape[1] - w
    x0 = (cam_index * max(extra, 1) // 4) % (extra + 1) if extra > 0 else 0
    img = img[:h, x0 : x0 + w]
    return img[..., ::-1].astype(float) / 255.0


def _vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # area-weighted
    N = np.zeros_like(V)
    for k in range(3):
        np.add.at(N, F[:, k], fn)
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)


def _camera_variants(img, t: int, c: int, seed: int, flicker: float, blur: float, noise: float) -> np.ndarray:
    """(H, W, 3) uint8 of a rendered (H, W, 3) [0, 1] image of camera ``c`` at frame ``t``
    with the sequence's flicker, blur and pixel noise (seeded by frame and camera)."""
    if flicker > 0:
        g = np.random.default_rng((seed, _FLICKER, t, c)).uniform(-1.0, 1.0)
        img = img * (1.0 + flicker * g)
    img = np.clip(img * 255.0, 0, 255)
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise > 0:
        img = img + np.random.default_rng((seed, _NOISE, t, c)).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_images(buffers, cams, V, F, face_albedo, backgrounds) -> np.ndarray:
    """Shade a rasterised frame: (C, H, W, 3) float RGB in [0, 1].

    ``buffers``: NodeBufferArrays of (C, H, W); ``V`` (V, 3) posed vertices; ``F`` (F, 3);
    ``face_albedo`` (F, 3); ``backgrounds`` (C, H, W, 3)."""
    N = _vertex_normals(V, F)
    out = np.array(backgrounds, dtype=float, copy=True)
    for c, cam in enumerate(cams):
        fid = buffers.face_id[c]
        fg = fid >= 0
        f = fid[fg]
        b = buffers.bary[c][fg].astype(float)
        w = np.concatenate([1.0 - b.sum(-1, keepdims=True), b], axis=-1)
        tri = F[f]
        n = np.einsum("nk,nkd->nd", w, N[tri])
        X = np.einsum("nk,nkd->nd", w, V[tri])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        view = cam.center - X
        n *= np.sign(np.einsum("ij,ij->i", n, view))[:, None]  # two-sided: face the viewer
        shade = np.full(len(n), _AMBIENT)
        for d, intensity in _LIGHTS:
            shade += intensity * np.clip(n @ (d / np.linalg.norm(d)), 0.0, None)
        out[c][fg] = face_albedo[f] * shade[:, None]
    return np.clip(out, 0.0, 1.0)


def _corrupt(img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, list]:
    """Fig. 33-like grabbing errors on an (H, W, ...) image: row bands shifted sideways and/or
    garbage blocks. Returns the corrupted copy and the kinds applied."""
    h, w = img.shape[:2]
    out = img.copy()
    kinds = []
    pick = rng.integers(0, 3)  # 0: bands, 1: blocks, 2: both
    if pick in (0, 2):
        cuts = np.sort(rng.choice(np.arange(1, h), size=rng.integers(2, 7), replace=False))
        edges = np.concatenate([[0], cuts, [h]])
        n_bands = len(edges) - 1
        shifted = rng.random(n_bands) < 0.6
        shifted[rng.integers(0, n_bands)] = True  # at least one band visibly torn
        for k in np.flatnonzero(shifted):
            r0, r1 = edges[k], edges[k + 1]
            shift = int(rng.integers(max(1, w // 10), max(2, w // 3))) * int(rng.choice([-1, 1]))
            out[r0:r1] = np.roll(out[r0:r1], shift, axis=1)
        kinds.append("row_shift")
    if pick in (1, 2):
        for _ in range(int(rng.integers(2, 7))):
            bh, bw = int(rng.integers(h // 12, h // 3)), int(rng.integers(w // 12, w // 3))
            r0, c0 = int(rng.integers(0, h - bh)), int(rng.integers(0, w - bw))
            block = rng.integers(0, 256, size=(bh, bw) + img.shape[2:]).astype(img.dtype)
            out[r0 : r0 + bh, c0 : c0 + bw] = block
        kinds.append("garbage_blocks")
    return out, kinds


def _select_frames(n_total: int, frames) -> np.ndarray:
    if frames is None:
        idx = np.arange(n_total)
    elif isinstance(frames, (int, np.integer)):
        idx = np.arange(min(int(frames), n_total))
    elif isinstance(frames, slice):
        idx = np.arange(n_total)[frames]
    else:
        idx = np.asarray(frames, dtype=int)
        if idx.ndim != 1 or np.any(idx < 0) or np.any(idx >= n_total):
            raise SynthError(f"frames must be indices in [0, {n_total}), got {frames!r}")
    if idx.size == 0:
        raise SynthError(f"no frames selected from a motion of {n_total} frames (frames={frames!r})")
    return idx


def _motion(model, bvh, motion, fps, frames):
    """(M (T, 4, 4), theta (T, J), source frames (T,)) of the model along the motion: the
    given arrays, or the BVH retargeted onto the model (only the selected frames are fitted;
    source frames are the BVH's)."""
    if motion is not None:
        M, theta = (np.asarray(a, float) for a in motion)
        if M.ndim != 3 or M.shape[1:] != (4, 4) or theta.shape != (M.shape[0], model.n_joints):
            raise SynthError(f"motion must be (M (T, 4, 4), theta (T, {model.n_joints})), got "
                             f"{M.shape} and {theta.shape}")
        idx = _select_frames(M.shape[0], frames)
        return M[idx], theta[idx], idx
    if bvh is None:
        raise SynthError("give a BVH file (bvh=...) or a motion (motion=(M, theta))")
    if not Path(bvh).is_file():
        raise SynthError(f"BVH file {bvh} does not exist")
    from dataclasses import replace

    from .model.retarget import STANDARD_CENTRES, bvh_to_centres, retarget_bvh

    required = tuple(c for c in STANDARD_CENTRES if c in model.centre_names)
    src = bvh_to_centres(bvh, fps=fps, required=required)
    idx = _select_frames(src.positions.shape[0], frames)
    src = replace(src, positions=src.positions[idx], frames=np.asarray(src.frames)[idx])
    ret = retarget_bvh(model, src, fps=fps)
    return np.asarray(ret.M, float), np.asarray(ret.theta, float), np.asarray(src.frames)


def synthesize(
    out_dir,
    *,
    bvh=None,
    motion=None,
    model="full_body",
    resolution: str = "full",
    skinning: str = "blend",
    n_cameras: int = 4,
    radius: float = 4.0,
    heights=(1.3, 2.1),
    size=(656, 490),
    focal: float | None = None,
    dist=None,
    fps: float = 30.0,
    frames=None,
    background="plain",
    colours: str = "clothes",
    noise: float = 0.0,
    blur: float = 0.0,
    flicker: float = 0.0,
    corrupt_fraction: float = 0.0,
    corrupt_masks: bool = False,
    empty_frames: int = 0,
    seed: int = 0,
    device="cpu",
) -> SynthResult:
    """Write a synthetic sequence folder (module docstring) and return what was written.

    Args:
        out_dir: the sequence folder (created; existing files are overwritten).
        bvh: BVH file, retargeted onto the model at ``fps`` (``mocap.model.retarget``).
        motion: instead of ``bvh``, (M (T, 4, 4), theta (T, J)) of the model, radians.
        model: built-in model name or model file (``mocap.load_model``), or a BodyModel.
        resolution, skinning: passed to ``load_model``.
        n_cameras, radius (m), heights (m, cycled), size (width, height px), focal (px;
            None = fit the motion), dist (OpenCV distortion for all cameras): the rig.
        fps: frame rate of the sequence (the BVH is resampled to it).
        frames: None (all), an int (the first n), a slice or indices of the motion's frames.
        background: "plain", "noise" (static textured clutter) or an image file.
        colours: "clothes", "segments" or "skin".
        noise (grey levels), blur (px), flicker (relative gain), corrupt_fraction (0..1),
            corrupt_masks: image variants (module docstring).
        empty_frames: also write this many images of the empty scene per camera to
            ``background/<cam>/`` (same background, flicker, blur and noise, other draws),
            as a lab records before a session (``mocap.background``).
        seed: seeds every random draw.
        device: Warp device for rasterisation.
    """
    from .calibration import save_calibration
    from .model import BodyModel, load_model
    from .model import pose as pose_model

    for name, value in (("noise", noise), ("blur", blur), ("flicker", flicker)):
        if not value >= 0:
            raise SynthError(f"{name} must be >= 0, got {value}")
    if not 0.0 <= corrupt_fraction <= 1.0:
        raise SynthError(f"corrupt_fraction must be in [0, 1], got {corrupt_fraction}")
    if not fps > 0:
        raise SynthError(f"fps must be positive, got {fps}")
    size = tuple(int(s) for s in size)
    body = model if isinstance(model, BodyModel) else load_model(model, resolution=resolution, skinning=skinning)
    M_seq, theta_seq, idx = _motion(body, bvh, motion, fps, frames)
    T = len(idx)

    posed = pose_model(body, M_seq, theta_seq)
    verts = np.asarray(posed.vertices, float).reshape(T, -1, 3)
    centres = np.asarray(posed.centres, float).reshape(T, -1, 3)
    names = list(body.centre_names)

    # rig around the motion, focal fitted to every vertex of the sequence
    pelvis = centres[:, names.index("pelvis")] if "pelvis" in names else verts.mean(axis=1)
    ring_centre = pelvis.mean(axis=0)[:2]
    target_h = 0.5 * (verts[..., 2].min() + verts[..., 2].max())
    sample = verts[:, ::7].reshape(-1, 3)
    if focal is None:
        unit = ring_cameras(n_cameras, centre=ring_centre, radius=radius, heights=heights,
                            target_height=target_h, focal=1.0, size=size)
        focal = _fit_focal(unit, sample)
    cams = ring_cameras(n_cameras, centre=ring_centre, radius=radius, heights=heights,
                        target_height=target_h, focal=focal, size=size)
    if dist is not None:
        cams = [Camera(c.name, c.K, dist, c.R, c.t, c.size) for c in cams]

    out = Path(out_dir)
    for sub in ("images", "masks"):
        for cam in cams:
            (out / sub / cam.name).mkdir(parents=True, exist_ok=True)
    (out / "ground_truth").mkdir(parents=True, exist_ok=True)
    save_calibration(out / "calibration.toml", cams)

    C = len(cams)
    faces = np.asarray(body.faces, np.int32)
    seg_of_face = np.asarray(body.vertex_segment)[faces[:, 0]]
    face_albedo = _albedo(body, colours)[seg_of_face]
    backgrounds = np.stack([_background(background, size, c, seed) for c in range(C)])

    n_bad = int(round(corrupt_fraction * T * C))
    pick = np.random.default_rng((seed, _CORRUPT_PICK)).permutation(T * C)[:n_bad]
    bad = {(int(p) // C, int(p) % C) for p in pick}
    corrupted = []

    nb = NodeBuffer(cams, device=device)
    faces_wp = None
    for t in range(T):
        V32 = verts[t].astype(np.float32)
        if faces_wp is None:
            import warp as wp

            faces_wp = wp.array(faces, dtype=wp.vec3i, device=nb.device)
        bufs = nb.rasterize(V32, faces_wp).to_numpy()
        rgb = render_images(bufs, cams, V32.astype(float), faces, face_albedo, backgrounds)
        masks = np.where(bufs.face_id >= 0, 255, 0).astype(np.uint8)
        for c, cam in enumerate(cams):
            img8 = _camera_variants(rgb[c], t, c, seed, flicker, blur, noise)
            mask8 = masks[c]
            if (t, c) in bad:
                rng = np.random.default_rng((seed, _CORRUPT, t, c))
                img8, kinds = _corrupt(img8, rng)
                if corrupt_masks:
                    mask8, _ = _corrupt(mask8, np.random.default_rng((seed, _CORRUPT, t, c)))
                    mask8 = np.where(mask8 > 127, 255, 0).astype(np.uint8)
                corrupted.append({"frame": t, "camera": cam.name, "kinds": kinds})
            cv2.imwrite(str(out / "images" / cam.name / f"{t:06d}.png"), img8[..., ::-1])
            cv2.imwrite(str(out / "masks" / cam.name / f"{t:06d}.png"), mask8)

    for k in range(int(empty_frames)):
        for c, cam in enumerate(cams):
            d = out / "background" / cam.name
            d.mkdir(parents=True, exist_ok=True)
            # frame numbers past any sequence's give the empty images their own noise draws
            img8 = _camera_variants(backgrounds[c], 1_000_000 + k, c, seed, flicker, blur, noise)
            cv2.imwrite(str(d / f"{k:06d}.png"), img8[..., ::-1])

    joints = {n: centres[:, j] for j, n in enumerate(names)}
    write_joints_csv(out / "ground_truth" / "joints.csv", joints)
    write_angles_csv(out / "ground_truth" / "angles.csv", anatomical_angles(joints))
    np.savez(out / "ground_truth" / "pose.npz", M=M_seq, theta=theta_seq, centres=centres,
             centre_names=np.array(names), joint_names=np.array(list(body.joint_names)),
             model=np.array(body.name), resolution=np.array(body.resolution),
             skinning=np.array(body.skinning), source_frames=idx)
    corrupted.sort(key=lambda d: (d["frame"], d["camera"]))
    meta = {
        "fps": float(fps),
        "n_frames": T,
        "cameras": [c.name for c in cams],
        "size": list(size),
        "model": body.name,
        "resolution": body.resolution,
        "skinning": body.skinning,
        "bvh": None if bvh is None else str(bvh),
        "source_frames": idx.tolist(),
        "seed": int(seed),
        "variants": {"background": str(background), "colours": colours, "noise": float(noise),
                     "blur": float(blur), "flicker": float(flicker),
                     "corrupt_fraction": float(corrupt_fraction), "corrupt_masks": bool(corrupt_masks),
                     "empty_frames": int(empty_frames)},
        "corrupted": corrupted,
        "notes": "synthetic: masks are the model's rasterised silhouettes at pixel centres"
                 + ("" if not corrupt_masks else "; masks of corrupted images are corrupted too"),
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return SynthResult(path=out, cameras=cams, n_frames=T, corrupted=corrupted)
