"""Level-set segmentation (section 4.1): IoU and time per camera-frame, next to peers.

Images: 4 cameras of 656 x 490. Until ``mocap.synth`` sequences are used, the scenes are made
here: a person-like silhouette (head, torso, two-segment arms and legs drawn as capsules)
with clothing colours and a texture, moving at 30 fps (each frame: a 2-5 px shift of the body
and a few degrees at every limb joint), over

- ``texture``: textured noise in wall-like colours (two palette colours blended by noise,
  times a fine luminance texture),
- ``photo``: a crop of the first frame of the pose2sim lab videos (one video per camera),

each clean and ``+noise`` (Gaussian pixel noise, sigma 12 grey levels), and, when
``mocap.synth`` is there, its sequences (the MakeHuman body under a CMU motion) over its
``noise`` background and over the photo, with pixel noise 8 (``synth_frames`` frames). Initialisations:
``previous`` (the true mask of the previous frame, the tracking case) and ``dilated`` (the
true mask dilated by 10 px).

Peers on the same images and initialisations, in the same run (one camera at a time, host):
``skimage.segmentation.chan_vese`` (grey, init_level_set = signed distance of the init mask),
``skimage.segmentation.morphological_chan_vese`` (grey, init mask), OpenCV ``cv2.grabCut``
(colour, GC_INIT_WITH_MASK: init mask as probable foreground, the rest probable background).
Warp runs all 4 cameras in one call; its time is divided by 4. Peers are slow, so they run on
``--peer-frames`` frames of each scene (the first ones; Warp CPU on those of the last scene); the Warp rows give IoU over all
frames and, in ``iou_peer_frames``, over the same frames as the peers.

Run: ``python bench/bench_segment.py`` (writes ``bench/results/segment.json``) or through
``bench/run.py``.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import cv2
import numpy as np

W_IMG, H_IMG, CAMERAS = 656, 490, 4
# the lab videos (DESIGN: ../shared/data beside the checkout); POSE2SIM_VIDEOS overrides
VIDEOS = Path(os.environ.get("POSE2SIM_VIDEOS", Path(__file__).resolve().parents[2] / "shared" / "data" / "pose2sim-demo" / "videos"))

# ---------------------------------------------------------------------------------------------
# synthetic scenes
# ---------------------------------------------------------------------------------------------
SHIRT = np.array([200.0, 70.0, 55.0])
TROUSERS = np.array([60.0, 120.0, 70.0])
SKIN = np.array([225.0, 180.0, 150.0])


def _limb(start, angle_deg, length):
    a = math.radians(angle_deg)
    return start + length * np.array([math.sin(a), math.cos(a)])


def draw_person(shape, pose):
    """Label image (H, W) uint8: 0 background, 1 shirt, 2 trousers, 3 skin.

    ``pose``: dict with ``centre`` (x, y) of the pelvis in pixels, ``scale`` (person height
    in pixels), and limb angles in degrees from straight down (``ls, le, rs, re`` shoulders
    and elbows, ``lh, lk, rh, rk`` hips and knees)."""
    h, w = shape
    lab = np.zeros((h, w), np.uint8)
    s = pose["scale"]
    pelvis = np.array(pose["centre"], float)
    neck = pelvis + np.array([0.0, -0.36 * s])
    th = lambda f: max(2, int(round(f * s)))  # noqa: E731
    pt = lambda p: (int(round(p[0])), int(round(p[1])))  # noqa: E731
    # legs: trousers, feet skin-coloured
    for side, hip_a, knee_a in ((-1, pose["lh"], pose["lk"]), (1, pose["rh"], pose["rk"])):
        hip = pelvis + np.array([side * 0.06 * s, 0.0])
        knee = _limb(hip, side * hip_a, 0.25 * s)
        ankle = _limb(knee, side * (hip_a - knee_a), 0.24 * s)
        cv2.line(lab, pt(hip), pt(knee), 2, th(0.085))
        cv2.line(lab, pt(knee), pt(ankle), 2, th(0.07))
        cv2.circle(lab, pt(ankle), th(0.03), 3, -1)
    # torso
    torso = np.array([pelvis + [-0.1 * s, 0.02 * s], pelvis + [0.1 * s, 0.02 * s],
                      neck + [0.12 * s, 0.03 * s], neck + [-0.12 * s, 0.03 * s]])
    cv2.fillConvexPoly(lab, torso.round().astype(np.int32), 1)
    # arms: shirt sleeves to the elbow, skin forearms
    for side, sh_a, el_a in ((-1, pose["ls"], pose["le"]), (1, pose["rs"], pose["re"])):
        shoulder = neck + np.array([side * 0.13 * s, 0.04 * s])
        elbow = _limb(shoulder, side * sh_a, 0.17 * s)
        wrist = _limb(elbow, side * (sh_a + el_a), 0.16 * s)
        cv2.line(lab, pt(shoulder), pt(elbow), 1, th(0.06))
        cv2.line(lab, pt(elbow), pt(wrist), 3, th(0.045))
        cv2.circle(lab, pt(wrist), th(0.03), 3, -1)
    # neck and head
    cv2.line(lab, pt(neck), pt(neck + [0, -0.05 * s]), 3, th(0.05))
    cv2.ellipse(lab, pt(neck + [0, -0.12 * s]), (th(0.055), th(0.07)), 0, 0, 360, 3, -1)
    return lab


def _smooth_noise(rng, shape, sigma):
    n = rng.normal(0, 1, shape).astype(np.float32)
    k = int(2 * round(3 * sigma) + 1)
    out = cv2.GaussianBlur(n, (k, k), sigma)
    return out / (out.std() + 1e-6)


BG_PALETTE = np.array([[80.0, 95.0, 130.0], [170.0, 170.0, 165.0], [150.0, 135.0, 110.0], [40.0, 50.0, 90.0],
                       [110.0, 110.0, 105.0]])


def texture_background(rng, h, w):
    """Textured noise: a blend of two wall-like palette colours by a 12 px noise field, times a
    luminance texture at 2 and 6 px scales (contrast +-25%). Its hues differ from the
    clothing's, but the texture is strong and fine."""
    i, j = rng.choice(len(BG_PALETTE), 2, replace=False)
    t = 1.0 / (1.0 + np.exp(-1.5 * _smooth_noise(rng, (h, w), 12.0)))
    base = BG_PALETTE[i] * t[..., None] + BG_PALETTE[j] * (1.0 - t[..., None])
    lum = 1.0 + 0.15 * _smooth_noise(rng, (h, w), 2.0) + 0.1 * _smooth_noise(rng, (h, w), 6.0)
    return np.clip(base * lum[..., None], 0, 255).astype(np.float32)


def photo_background(cam, h, w):
    """A crop of the first frame of the pose2sim video of camera ``cam`` (RGB, float32): the
    lower part of the portrait frame (treadmill, mats, clutter), resized to w x h."""
    cap = cv2.VideoCapture(str(VIDEOS / f"cam0{cam % 4 + 1}.mp4"))
    ok, frame = cap.read()
    cap.release()
    if not ok:
        raise FileNotFoundError(f"cannot read {VIDEOS}/cam0{cam % 4 + 1}.mp4 for the photo background")
    fh, fw = frame.shape[:2]
    ch = int(fw * h / w)
    crop = frame[fh - ch:, :]
    return cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)[..., ::-1].astype(np.float32)


def render_person(rng, lab, texture):
    """Colour of the person's pixels: clothing colours times a texture, stripes on the shirt."""
    h, w = lab.shape
    colours = np.stack([np.zeros(3), SHIRT, TROUSERS, SKIN])
    img = colours[lab]
    rows = np.arange(h)[:, None]
    stripes = np.where((rows // 9) % 2 == 0, 1.0, 0.8)
    img[lab == 1] *= stripes.repeat(w, axis=1)[lab == 1, None]
    img *= (1.0 + 0.12 * texture)[..., None]
    return img


def make_scene(background: str, noisy: bool, frames: int, seed: int = 0, n_empty: int = 3):
    """(images (F, C, H, W, 3) uint8 RGB, masks (F, C, H, W) bool, empty (n_empty, C, H, W, 3)
    uint8: images of the empty scene with their own noise) of one synthetic scene."""
    rng = np.random.default_rng(seed)
    images = np.empty((frames, CAMERAS, H_IMG, W_IMG, 3), np.uint8)
    masks = np.empty((frames, CAMERAS, H_IMG, W_IMG), bool)
    empty = np.empty((n_empty, CAMERAS, H_IMG, W_IMG, 3), np.uint8)
    for cam in range(CAMERAS):
        bg = texture_background(rng, H_IMG, W_IMG) if background == "texture" else photo_background(cam, H_IMG, W_IMG)
        erng = np.random.default_rng((seed, 1, cam))  # own draws: the scene stays as before
        for k in range(n_empty):
            e = bg + erng.normal(0, 12.0, bg.shape) if noisy else bg
            empty[k, cam] = np.clip(e, 0, 255).astype(np.uint8)
        tex = _smooth_noise(rng, (H_IMG, W_IMG), 3.0)
        pose = dict(centre=(rng.uniform(0.4, 0.6) * W_IMG, rng.uniform(0.5, 0.56) * H_IMG),
                    scale=rng.uniform(0.67, 0.78) * H_IMG, ls=20, le=15, rs=25, re=10, lh=5, lk=5, rh=8, rk=10)
        for k in ("ls", "le", "rs", "re", "lh", "lk", "rh", "rk"):
            pose[k] = pose[k] + rng.uniform(-10, 30)
        for f in range(frames):
            lab = draw_person((H_IMG, W_IMG), pose)
            fg = lab > 0
            img = np.where(fg[..., None], render_person(rng, lab, tex), bg)
            if noisy:
                img = img + rng.normal(0, 12.0, img.shape)
            images[f, cam] = np.clip(img, 0, 255).astype(np.uint8)
            masks[f, cam] = fg
            # 30 fps motion: body shift 2-5 px, a few degrees at every joint
            step = rng.uniform(2, 5)
            a = rng.uniform(0, 2 * math.pi)
            pose["centre"] = (pose["centre"][0] + step * math.cos(a), pose["centre"][1] + step * math.sin(a))
            for k in ("ls", "le", "rs", "re", "lh", "lk", "rh", "rk"):
                pose[k] += rng.uniform(-5, 5)
    return images, masks, empty


def dilate(masks, radius=10):
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return np.stack([cv2.dilate(m.astype(np.uint8), disk) > 0 for m in masks])


def iou(a, b):
    a, b = a.astype(bool), b.astype(bool)
    return float((a & b).sum() / max((a | b).sum(), 1))


# ---------------------------------------------------------------------------------------------
# peers (one camera image at a time)
# ---------------------------------------------------------------------------------------------
def _grey(img):
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float64) / 255.0


def peer_chan_vese(img, init):
    from scipy import ndimage
    from skimage.segmentation import chan_vese

    sdf = np.where(init, ndimage.distance_transform_edt(init), -ndimage.distance_transform_edt(~init))
    return chan_vese(_grey(img), mu=0.25, max_num_iter=100, init_level_set=sdf / 10.0) > 0


def peer_morph_chan_vese(img, init):
    from skimage.segmentation import morphological_chan_vese

    return morphological_chan_vese(_grey(img), num_iter=50, init_level_set=init.astype(np.int8), smoothing=1) > 0


def peer_grabcut(img, init):
    mask = np.where(init, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(np.ascontiguousarray(img[..., ::-1]), mask, None, bgd, fgd, 3, cv2.GC_INIT_WITH_MASK)
    return (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)


PEERS = {
    "skimage.chan_vese": peer_chan_vese,
    "skimage.morphological_chan_vese": peer_morph_chan_vese,
    "cv2.grabCut": peer_grabcut,
}

# ---------------------------------------------------------------------------------------------
# the benchmark
# ---------------------------------------------------------------------------------------------
SCENES = [("texture", False), ("texture", True), ("photo", False), ("photo", True)]


def _cases(frames):
    """Yield (scene name, frame, images (C,H,W,3), truth (C,H,W), {init name: (C,H,W)},
    empty-scene images (N,C,H,W,3))."""
    for i, (bg, noisy) in enumerate(SCENES):
        images, masks, empty = make_scene(bg, noisy, frames + 1, seed=100 + i)
        name = bg + ("+noise" if noisy else "")
        for f in range(1, frames + 1):
            yield name, f - 1, images[f], masks[f], {"previous": masks[f - 1], "dilated": dilate(masks[f])}, empty


def synth_cases(frames: int, workdir: Path, device: str = "cpu"):
    """Cases from ``mocap.synth`` sequences (the MakeHuman body under a real CMU motion, 4
    cameras, 656 x 490, pixel noise 8): its ``noise`` background and a photo background (a
    crop of the lab video of camera 2). Yields what :func:`_cases` yields."""
    import mocap
    from mocap.synth import synthesize

    bvh = Path(mocap.__file__).parent / "data" / "cmu_14_14_jumping_jacks.bvh"  # the clip bundled for the demo
    photo = workdir / "photo_bg.png"
    cv2.imwrite(str(photo), photo_background(1, H_IMG, W_IMG)[..., ::-1].astype(np.uint8))
    for name, bg in (("synth noise+noise", "noise"), ("synth photo+noise", str(photo))):
        d = workdir / name.replace(" ", "_").replace("+", "_")
        synthesize(d, bvh=bvh, frames=frames + 1, seed=3, background=bg, noise=8.0, size=(W_IMG, H_IMG),
                   empty_frames=3, device=device)
        empty = mocap.open_sequence(d).background_images()
        cams = sorted(p.name for p in (d / "images").iterdir())
        imgs = np.stack([[cv2.imread(str(d / "images" / c / f"{i:06d}.png"))[..., ::-1] for c in cams]
                         for i in range(frames + 1)])
        masks = np.stack([[cv2.imread(str(d / "masks" / c / f"{i:06d}.png"), 0) > 0 for c in cams]
                          for i in range(frames + 1)])
        for f in range(1, frames + 1):
            yield name, f - 1, np.ascontiguousarray(imgs[f]), masks[f], {"previous": masks[f - 1],
                                                                         "dilated": dilate(masks[f])}, empty


def run(devices, frames: int = 8, peer_frames: int = 1, config=None, synth_frames: int = 5):
    import warp as wp

    from mocap.segment import SegmentConfig, Segmenter

    wp.config.quiet = True
    cfg = config or SegmentConfig()
    rows = []
    per = {}  # (impl, device, scene, init) -> list of (iou, ms per camera-frame, peer frame?)
    segs = {d: Segmenter(cfg, device=d) for d in devices}
    cpu_scene = SCENES[-1][0] + ("+noise" if SCENES[-1][1] else "")
    import itertools
    import tempfile

    tmp = tempfile.TemporaryDirectory()
    cases = _cases(frames)
    try:
        import mocap.synth  # noqa: F401  (written by another part of the project; optional here)

        if synth_frames > 0:
            cases = itertools.chain(cases, synth_cases(synth_frames, Path(tmp.name), device=devices[-1]))
    except ImportError:
        pass
    from mocap.background import BackgroundModel

    for scene, f, images, truth, inits, empty in cases:
        # the per-pixel background model of the static cameras, from 3 empty-scene images
        bgms = {}
        for d in devices:
            bgms[d] = BackgroundModel(CAMERAS, H_IMG, W_IMG, device=d)
            for e in empty:
                bgms[d].add_empty(e)
        for init_name, init in inits.items():
            for d in devices:
                if wp.get_device(d).is_cpu and (f >= peer_frames or scene != cpu_scene):
                    continue  # Warp CPU is slow on 4 x 656 x 490 (timed on one scene); its IoU equals cuda's
                seg = segs[d]
                for impl, background in (("warp", None), ("warp+empty-scene background", bgms[d])):
                    seg.segment(images, init, background=background)  # warm-up (kernel load, state allocation)
                    wp.synchronize_device(d)
                    t0 = time.perf_counter()
                    res = seg.segment(images, init, background=background)
                    wp.synchronize_device(d)
                    ms = (time.perf_counter() - t0) * 1e3 / CAMERAS
                    for c in range(CAMERAS):
                        per.setdefault((impl, d, scene, init_name), []).append(
                            (iou(res.masks[c], truth[c]), ms, f < peer_frames, res.iterations))
            if f < peer_frames:
                for impl, fn in PEERS.items():
                    for c in range(CAMERAS):
                        t0 = time.perf_counter()
                        m = fn(images[c], init[c])
                        ms = (time.perf_counter() - t0) * 1e3
                        per.setdefault((impl, "host", scene, init_name), []).append((iou(m, truth[c]), ms, True, 0))
    for (impl, d, scene, init_name), vals in per.items():
        ious = np.array([v[0] for v in vals])
        ms = np.array([v[1] for v in vals])
        peer = np.array([v[0] for v in vals if v[2]])
        row = dict(
            case=f"segment {scene} init={init_name}",
            impl=impl,
            device=d,
            size=dict(cameras=CAMERAS, width=W_IMG, height=H_IMG, camera_frames=len(vals)),
            median_ms=float(np.median(ms)),
            min_ms=float(ms.min()),
            repeats=len(vals),
            iou_mean=float(ious.mean()),
            iou_min=float(ious.min()),
            iou_peer_frames=float(peer.mean()) if len(peer) else None,
            note="ms per camera-frame; Warp segments 4 cameras per call",
        )
        if impl.startswith("warp"):
            row["iterations_median"] = float(np.median([v[3] for v in vals]))
            row["reference_ms"] = 50.0
            row["reference_note"] = "paper: 200 ms image processing for 4 cameras (2005), i.e. 50 ms per camera-frame"
        rows.append(row)
    tmp.cleanup()
    rows += _fixed_iteration_rows(devices, cfg)
    rows += _kernel_rows(devices, cfg)
    return rows


def _kernel_rows(devices, cfg, rotate_mb: float = 400.0):
    """Bandwidth of the level-set step next to the device's copy bandwidth, in the same run.

    - ``device copy``: ``wp.copy`` of a 256 MiB array (read + write counted);
    - ``level-set step``: one ``evolve_step`` over 4 x 656 x 490, with and without the
      narrow band. Bytes counted per pixel: inside the band 4 (Phi, its stencil neighbours
      come from cache) + 4 (the data force) + 4 (write) = 12; outside 4 + 4 = 8. On CUDA the
      inputs rotate over enough copies to exceed ``rotate_mb`` MB, so the L2 cache cannot
      hold them between launches;
    - ``level-set data force``: one ``force_map`` (made once per re-estimation of the
      densities, then read by every step), over the pixels within the band or inside. Bytes
      counted: 4 (Phi) per pixel, and at a mapped pixel 4 (bin) + 4 (prior) + 4 (write),
      and 12 (colour) with the local statistics;
    - ``signed distance``: one re-initialisation by jump flooding and (CPU) by the host EDT.

    On CUDA the bandwidths come from the device's own time of the kernels and copies
    (``device_time``; ``time_basis`` "device"), as the issue asks (device events after a
    warm-up): a launch's wall time holds ~20-30 us of host launch and synchronisation, as long
    as the step itself at this size. The wall-time keys stay in the rows beside them.
    """
    import sys

    import warp as wp

    from mocap.kernels import levelset as K
    from mocap.segment import SegmentConfig, Segmenter

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from run import device_time, time_call

    def timed(fn, d, repeats):
        """time_call's wall-time keys, and on CUDA the device's own time (``device_time``);
        with the milliseconds the bandwidths are computed from and which of the two they are."""
        t = time_call(fn, device=d, repeats=repeats)
        dev_t = device_time(fn, d, repeats=repeats)
        if dev_t is None:
            return {**t, "time_basis": "wall"}, t["median_ms"]
        return {**t, **dev_t, "time_basis": "device"}, dev_t["device_median_ms"]

    # the photo scene needs the lab videos; the texture scene stands in without them
    scene = "photo" if (VIDEOS / "cam01.mp4").is_file() else "texture"
    images, masks, _ = make_scene(scene, True, 2, seed=7)
    C, H, W = CAMERAS, H_IMG, W_IMG
    rows = []
    for d in devices:
        cuda = wp.get_device(d).is_cuda
        n_copy = 64 * 2**20  # float32 elements: 256 MiB
        a = wp.zeros(n_copy, dtype=wp.float32, device=d)
        b = wp.zeros(n_copy, dtype=wp.float32, device=d)
        t, ms = timed(lambda: wp.copy(b, a), d, 20 if cuda else 3)
        copy_gbs = 2 * 4 * n_copy / (ms * 1e-3) / 1e9
        rows.append(dict(case="device copy 256 MiB", impl="wp.copy", device=d, size=dict(bytes=4 * n_copy),
                         gb_per_s=copy_gbs, **t))
        del a, b
        state = Segmenter(cfg, device=d).bind(C, H, W)
        state.set_images(wp.array(images[1], dtype=wp.uint8, device=d))
        state.init_from_mask(wp.array(masks[0].astype(np.uint8), dtype=wp.uint8, device=d))
        state.update_histograms()
        phi = state.phi.numpy()
        band = cfg.band
        inside = float(np.mean(np.abs(phi) <= band)) if band > 0 else 1.0
        local_on = state.local.weight > 0.0
        # the force map's inputs: phi, bin, prior, force (float32/int32) and with the local
        # statistics the colour (vec3); the step's: phi, force, out
        per_set = (16 + (12 if local_on else 0) + 4) * C * H * W
        n_sets = max(1, int(math.ceil(rotate_mb * 1e6 / per_set))) if cuda else 1
        run_len = 1 if cuda else 32
        dim = (C, H, (W + run_len - 1) // run_len)
        level = -band if band > 0 else -3.0e38
        sets = []
        for _ in range(n_sets):
            local = K.LocalStats()
            local.colour = wp.clone(state.colour)
            local.mean, local.inv, local.norm = state.local.mean, state.local.inv, state.local.norm
            local.block, local.weight = state.local.block, state.local.weight
            local.log_bin, local.background = state.local.log_bin, state.local.background
            sets.append((wp.clone(state.phi), wp.clone(state.bin_index), wp.clone(state.prior_phi),
                         wp.zeros_like(state.phi), wp.zeros_like(state.phi), local))
        k = [0]

        def force_map():
            p, bi, pr, force, _, local = sets[k[0] % n_sets]
            k[0] += 1
            wp.launch(K.force_map, dim=dim,
                      inputs=[bi, state.log_p, pr, state.bg, 0, local, cfg.clip, cfg.shape_lambda, p, level,
                              int(cfg.hole_radius), run_len, 0, 0], outputs=[force], device=d)

        t, ms = timed(force_map, d, 50 if cuda else 10)
        mapped = float(np.mean(phi >= level))  # (the runs' windows map a few pixels more)
        nbytes = C * H * W * (4 + mapped * (12 + (12 if local_on else 0)))
        gbs = nbytes / (ms * 1e-3) / 1e9
        rows.append(dict(case="level-set data force (once per re-estimation)", impl="warp force_map", device=d,
                         size=dict(cameras=C, width=W, height=H, mapped_fraction=mapped, rotating_sets=n_sets,
                                   scene=scene),
                         bytes=nbytes, gb_per_s=gbs, fraction_of_copy=gbs / copy_gbs, **t))
        for label, bnd, frac in (("full image", 0.0, 1.0), (f"narrow band {band:.0f} px", band, inside)):
            k[0] = 0

            def step(bnd=bnd):
                p, _, _, force, out, _ = sets[k[0] % n_sets]
                k[0] += 1
                wp.launch(K.evolve_step, dim=dim, inputs=[p, force, cfg.dt, cfg.nu, cfg.eps, bnd, run_len],
                          outputs=[out], device=d)

            t, ms = timed(step, d, 50 if cuda else 10)
            nbytes = C * H * W * (12 * frac + 8 * (1 - frac))
            gbs = nbytes / (ms * 1e-3) / 1e9
            rows.append(dict(case=f"level-set step ({label})", impl="warp evolve_step", device=d,
                             size=dict(cameras=C, width=W, height=H, band_fraction=frac, rotating_sets=n_sets,
                                       scene=scene),
                             bytes=nbytes, gb_per_s=gbs, fraction_of_copy=gbs / copy_gbs, **t))
        del sets
        for method in ("jfa", "edt") if not cuda else ("jfa",):
            st = Segmenter(SegmentConfig(distance=method), device=d).bind(C, H, W)
            st.init_from_mask(wp.array(masks[0].astype(np.uint8), dtype=wp.uint8, device=d))
            t = time_call(st.reinitialise, device=d, repeats=20 if cuda else 5)
            rows.append(dict(case="signed distance (re-initialisation)", impl=f"warp {method}" if method == "jfa"
                             else "jfa seeds + scipy EDT", device=d, size=dict(cameras=C, width=W, height=H), **t))
    return rows


def _fixed_iteration_rows(devices, cfg, iterations=(20, 50)):
    """The tracker's path: a bound state, ``init_from_mask`` + ``run(n)`` with no host reads;
    on CUDA captured once as a graph and replayed."""
    import warp as wp

    from mocap.segment import Segmenter

    sys_path_dir = Path(__file__).resolve().parent
    import sys

    if str(sys_path_dir) not in sys.path:
        sys.path.insert(0, str(sys_path_dir))
    from run import time_call

    images, masks, _ = make_scene("photo", True, 2, seed=7)
    rows = []
    for d in devices:
        state = Segmenter(cfg, device=d).bind(CAMERAS, H_IMG, W_IMG)
        img = wp.array(images[1], dtype=wp.uint8, device=d)
        init = wp.array(masks[0].astype(np.uint8), dtype=wp.uint8, device=d)
        for n in iterations:
            def frame():
                state.set_images(img)
                state.init_from_mask(init)
                state.run(n)

            mode = "eager"
            fn = frame
            if wp.get_device(d).is_cuda:
                frame()
                with wp.ScopedCapture(device=d) as capture:
                    frame()
                graph = capture.graph
                fn = lambda g=graph: wp.capture_launch(g)  # noqa: E731
                mode = "cuda graph"
            t = time_call(fn, device=d, warmup=2, repeats=20 if wp.get_device(d).is_cuda else 3, max_seconds=20.0)
            ious = [iou(state.mask.numpy()[c], masks[1][c]) for c in range(CAMERAS)]
            rows.append(dict(case=f"segment 4 cameras, fixed {n} iterations ({mode})", impl="warp SegmentState",
                             device=d, size=dict(cameras=CAMERAS, width=W_IMG, height=H_IMG, iterations=n),
                             iou_mean=float(np.mean(ious)), reference_ms=200.0,
                             reference_note="paper: 200 ms image processing for 4 cameras (2005)", **t))
    return rows


def print_iou_table(rows):
    """IoU next to time, one line per (case, impl, device)."""
    print(f"{'case':44s} {'impl':32s} {'device':7s} {'IoU mean':>8s} {'IoU min':>8s} {'IoU peer fr':>11s} {'ms/cam-frame':>12s}")
    for r in rows:
        if "iou_min" not in r:
            continue
        peer = r.get("iou_peer_frames")
        print(f"{r['case']:44s} {r['impl']:32s} {r['device']:7s} {r['iou_mean']:8.4f} {r['iou_min']:8.4f} "
              f"{(peer if peer is not None else float('nan')):11.4f} {r['median_ms']:12.2f}")


if __name__ == "__main__":
    import argparse
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from run import standalone

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--peer-frames", type=int, default=1)
    args, rest = ap.parse_known_args()
    sys.argv = [sys.argv[0]] + rest
    rows = standalone("segment", lambda devices: run(devices, frames=args.frames, peer_frames=args.peer_frames))
    print_iou_table(rows)
