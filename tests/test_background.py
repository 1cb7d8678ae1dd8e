"""The per-pixel background model (mocap.background) and its use in the level set."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

import cv2
import warp as wp

from mocap.background import BackgroundError, BackgroundModel
from mocap.segment import SegmentConfig, SegmentError, Segmenter


# -- NumPy reference of the model's kernels --------------------------------------------------
def ref_update(mean, count, img, free, sigma, min_count, max_count, min_sigma):
    """(mean, count, sigma) after one update with frame ``img`` (C, H, W, ch) float."""
    known = free & (count >= min_count)
    r = np.minimum(np.abs(img - mean).mean(axis=-1), 4.0 * sigma[:, None, None])
    sigma = sigma.copy()
    for c in range(len(sigma)):
        if known[c].sum() >= 500:
            sigma[c] = max(min_sigma, r[c][known[c]].mean() * math.sqrt(math.pi / 2))
    n = np.minimum(count + free, max_count)
    rate = np.where(free, 1.0 / np.maximum(n, 1), 0.0)[..., None]
    return mean + rate * (img - mean), np.where(free, n, count), sigma


def ref_terms(mean, count, img, sigma, min_count, weight, bins):
    ch = img.shape[-1]
    var = sigma[:, None, None] ** 2 * (1.0 + 1.0 / np.maximum(count, 1))
    d2 = ((img - mean) ** 2).sum(axis=-1)
    lg = math.log(weight) + ch * math.log(256.0 / bins) - 0.5 * ch * np.log(2 * math.pi * var) - 0.5 * d2 / var
    learnt = count >= min_count
    return np.stack([np.where(learnt, lg, -1.0e4), np.where(learnt, math.log(1 - weight), 0.0)], axis=-1)


@pytest.mark.parametrize("channels", [3, 1])
def test_kernels_match_numpy(device, rng, channels):
    C, H, W = 2, 40, 52
    truth, image = _camouflage_scene(rng, C, H, W)
    frames = [image() for _ in range(5)]
    if channels == 1:
        frames = [f.mean(axis=-1).astype(np.uint8) for f in frames]
    model = BackgroundModel(C, H, W, channels, margin_px=3, min_count=2, max_count=3, device=device)
    mean = np.zeros((C, H, W, channels))
    count = np.zeros((C, H, W), np.int64)
    sigma = np.full(C, 8.0)
    r = 3
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    for i, f in enumerate(frames):
        person = None if i == 0 else np.roll(truth, 3 * i, axis=2)
        model.update(f, person)
        free = np.ones((C, H, W), bool) if person is None else np.stack([cv2.dilate(p.astype(np.uint8), k) == 0 for p in person])
        mean, count, sigma = ref_update(mean, count, f.reshape(C, H, W, channels).astype(np.float64), free, sigma,
                                        2, 3, model.min_sigma)
        np.testing.assert_allclose(model.mean.numpy(), mean, rtol=1e-5, atol=1e-3)
        np.testing.assert_array_equal(model.count.numpy(), count)
        np.testing.assert_allclose(model.sigma, sigma, rtol=1e-4)
    assert np.any(sigma != 8.0)  # the noise was estimated on the way
    terms = model.terms(frames[-1], 16).numpy()
    ref = ref_terms(mean, count, frames[-1].reshape(C, H, W, channels).astype(np.float64), sigma, 2, model.weight, 16)
    np.testing.assert_allclose(terms, ref, rtol=1e-4, atol=1e-3)


def _camouflage_scene(rng, C=2, H=80, W=100, noise=6.0):
    """A background of two colours in patches, a person (two ellipses) wearing one of them:
    the colour histograms of the regions overlap, the background behind each pixel does not
    change. Returns (empty background (C, H, W, 3) float, truth (C, H, W) bool, image fn)."""
    yy, xx = np.mgrid[:H, :W]
    truth = np.zeros((C, H, W), bool)
    for c in range(C):
        truth[c] |= ((yy - 0.5 * H) / (0.3 * H)) ** 2 + ((xx - 0.45 * W) / (0.12 * W)) ** 2 < 1
        truth[c] |= ((yy - 0.4 * H) / (0.08 * H)) ** 2 + ((xx - 0.6 * W) / (0.2 * W)) ** 2 < 1
    a, b = np.array([40.0, 60.0, 170.0]), np.array([200.0, 190.0, 60.0])
    patches = ndimage.uniform_filter(rng.random((C, H, W)), size=(1, 9, 9)) > 0.5
    bg = np.where(patches[..., None], a, b) + rng.normal(0, 12, (C, H, W, 3))
    person = a + rng.normal(0, 10, (C, H, W, 3))

    def image(with_person=True):
        img = np.where(truth[..., None], person, bg) if with_person else bg
        return np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)

    return truth, image


def _iou(a, b):
    a, b = a.astype(bool), b.astype(bool)
    return (a & b).sum() / max((a | b).sum(), 1)


def test_learnt_background_separates_a_camouflaged_person(rng):
    truth, image = _camouflage_scene(rng)
    C, H, W = truth.shape
    init = ndimage.binary_dilation(truth, structure=np.ones((1, 7, 7), bool))
    seg = Segmenter(SegmentConfig(iterations=120, bins=16), device="cpu")
    img = image()
    plain = seg.segment(img, init).masks
    model = BackgroundModel(C, H, W)
    assert not model.empty_scene.any()
    model.add_empty(image(with_person=False))
    # images of the empty scene: the level set's local densities mix the model in too
    assert model.empty_scene.all()
    assert model.terms(img, 16) is None  # one observation: nothing learnt yet (min_count 3)
    for _ in range(2):
        model.add_empty(image(with_person=False))
    assert model.learnt.all()
    # the camera noise (6 grey levels per channel) is found from the residuals
    model.add_empty(image(with_person=False))
    assert np.all(np.abs(model.sigma - 6.0) < 1.5), model.sigma
    learnt = seg.segment(img, init, background=model).masks
    # the same kind of observations through update(): not known to be of the empty scene, so
    # near the contour, where the local densities decide, the model is left out
    frames_model = BackgroundModel(C, H, W)
    for _ in range(4):
        frames_model.update(image(with_person=False), None)
    assert not frames_model.empty_scene.any()
    unmixed = seg.segment(img, init, background=frames_model).masks
    for c in range(C):
        assert _iou(learnt[c], truth[c]) > 0.95, (_iou(learnt[c], truth[c]), _iou(plain[c], truth[c]))
        assert _iou(learnt[c], truth[c]) > _iou(plain[c], truth[c]) + 0.03
        assert _iou(learnt[c], truth[c]) > _iou(unmixed[c], truth[c])
    # (eight seeds: 0.984-0.994 against 0.913-0.981 per camera, the camera mean 0.026-0.05 apart)
    assert (np.mean([_iou(learnt[c], truth[c]) for c in range(C)])
            > np.mean([_iou(unmixed[c], truth[c]) for c in range(C)]) + 0.01)


def test_the_person_is_never_learnt(rng):
    truth, image = _camouflage_scene(rng)
    C, H, W = truth.shape
    model = BackgroundModel(C, H, W, margin_px=4)
    for _ in range(5):
        model.update(image(), truth)
    assert not model.empty_scene.any()  # learnt from frames with the person in view only
    # within the 4 px margin of the person: never learnt; beyond it: always
    dist = np.stack([ndimage.distance_transform_edt(~t) for t in truth])
    assert not model.learnt[dist <= 3.5].any()
    assert model.learnt[dist > 5.0].all()
    terms = model.terms(image(), 32).numpy().copy()  # the model reuses its buffer
    assert terms.shape == (C, H, W, 2) and terms.dtype == np.float32 and np.all(np.isfinite(terms))
    # not learnt: the histogram alone (log-weight -1e4, share log 1 = 0)
    off = ~model.learnt
    assert off.sum() > truth.sum() and np.all(terms[off, 0] == -1.0e4) and np.all(terms[off, 1] == 0.0)
    assert np.allclose(terms[model.learnt, 1], math.log(1.0 - model.weight))
    # a pixel that looks like its background is far more likely under the model than one
    # that does not
    far = image().astype(np.float32)
    far = 255.0 - far
    worse = model.terms(far.astype(np.uint8), 32).numpy()
    ok = model.learnt
    assert np.median(terms[ok, 0] - worse[ok, 0]) > 20.0


def test_foreground_finds_the_person_but_not_a_shadow(rng):
    truth, image = _camouflage_scene(rng)
    C, H, W = truth.shape
    model = BackgroundModel(C, H, W)
    empty = [image(with_person=False) for _ in range(4)]
    for e in empty:
        model.add_empty(e)
    img = image()
    # a shadow: the background darkened to 70 % beside the person, same hue
    shadow = np.zeros((C, H, W), bool)
    shadow[:, 60:75, 5:30] = True
    dark = img.copy()
    dark[shadow] = np.clip(np.asarray(empty[-1], np.float32)[shadow] * 0.7, 0, 255).astype(np.uint8)
    fg = model.foreground(dark)
    assert fg.shape == (C, H, W) and fg.dtype == bool
    # the person wears one of the background's two colours: where the background behind
    # is the other one, the person is foreground; where it is the same, nothing tells
    other = np.linalg.norm(model.mean.numpy() - [200.0, 190.0, 60.0], axis=-1) < 60.0
    inner = ndimage.binary_erosion(truth, structure=np.ones((1, 3, 3), bool))
    assert fg[inner & other].mean() > 0.95
    assert fg[~truth & ~shadow].mean() < 0.01
    assert fg[shadow].mean() < 0.1
    # nothing learnt: nothing is known to be foreground
    fresh = BackgroundModel(C, H, W)
    assert not fresh.foreground(img).any()
    with pytest.raises(BackgroundError, match="shape"):
        model.foreground(img[:, :-1])


@pytest.mark.parametrize("channels", [3, 1])
def test_foreground_kernel_equals_numpy_reference(rng, channels):
    C, H, W = 3, 60, 70
    base = rng.uniform(0, 255, (C, H, W, 3))
    model = BackgroundModel(C, H, W, channels)
    grey = (lambda a: a[..., 0]) if channels == 1 else (lambda a: a)
    for _ in range(3):
        model.add_empty(grey(np.clip(base + rng.normal(0, 4, base.shape), 0, 255).astype(np.uint8)))
    img = np.clip(base + rng.normal(0, 4, base.shape), 0, 255)
    img[:, 10:30, 20:40] = rng.uniform(0, 255, (C, 20, 20, 3))  # a person
    img[:, 35:50, 5:30] *= rng.uniform(0.3, 1.0, (C, 15, 25, 1))  # shadows of every depth
    img = grey(img.astype(np.uint8))
    model.count.assign(np.where(rng.random((C, H, W)) < 0.2, 0, 3).astype(np.int32))  # some not learnt
    fg = model.foreground(img)
    ref = model.foreground_reference(img)
    assert fg.dtype == bool and fg.shape == (C, H, W)
    assert 0.05 < ref.mean() < 0.5
    # float32 sums in another order: a pixel on a threshold may flip
    assert (fg != ref).mean() <= 1e-3
    with pytest.raises(BackgroundError, match="shape"):
        model.foreground_reference(img[:, :-1])


def test_model_silhouette_grows_into_connected_foreground():
    from mocap.tracker import TrackerError, grow_into_foreground

    H, W = 120, 160
    yy, xx = np.mgrid[:H, :W]
    body = ((yy - 60) / 40.0) ** 2 + ((xx - 60) / 15.0) ** 2 < 1  # the model's silhouette
    arm = (np.abs(yy - 40) < 4) & (xx >= 70) & (xx < 110)  # a raised arm the model missed
    far = (np.abs(yy - 100) < 6) & (np.abs(xx - 140) < 6)  # a bystander, away from the model
    fg = np.stack([arm | far | body, far])
    fg[0, 10, 10] = True  # speckle
    init = np.stack([body, body]).astype(np.uint8) * 255
    out = grow_into_foreground(init, fg, radius=60)
    assert out.dtype == np.uint8 and set(np.unique(out)) <= {0, 255}
    inner_arm = ndimage.binary_erosion(arm, structure=np.ones((3, 3), bool))
    assert np.all(out[0][inner_arm | body] == 255) and out[0][arm].mean() > 0.95 * 255
    assert not out[0][far].any() and out[0, 10, 10] == 0
    np.testing.assert_array_equal(out[1], init[1])  # nothing connected: the model alone
    # a radius shorter than the arm keeps only its part near the model
    short = grow_into_foreground(init, fg, radius=15)
    assert short[0][inner_arm & (xx < 80)].all() and not short[0][arm & (xx > 95)].any()
    np.testing.assert_array_equal(grow_into_foreground(init, fg, radius=0), init)
    with pytest.raises(TrackerError, match="shape"):
        grow_into_foreground(init, fg[:, :-1], radius=10)
    # a camera without the model keeps nothing of its foreground; the others are as alone
    three = grow_into_foreground(np.concatenate([init, init[:1] * 0]), np.concatenate([fg, fg[:1]]), radius=60)
    np.testing.assert_array_equal(three[:2], out)
    assert not three[2].any()


def test_grey_images_and_bad_inputs(rng):
    truth, image = _camouflage_scene(rng)
    C, H, W = truth.shape
    grey = image().mean(axis=-1).astype(np.uint8)
    model = BackgroundModel(C, H, W, channels=1)
    for _ in range(3):
        model.add_empty(image(with_person=False).mean(axis=-1).astype(np.uint8))
    res = Segmenter(SegmentConfig(iterations=30, bins=64), device="cpu").segment(grey, truth, background=model)
    assert np.all(np.isfinite(res.phi))
    with pytest.raises(BackgroundError, match="shape"):
        model.update(image())  # colour images for a grey model
    with pytest.raises(BackgroundError, match="person masks"):
        BackgroundModel(C, H, W).update(image(), truth[:, :10])
    with pytest.raises(BackgroundError, match="weight"):
        BackgroundModel(C, H, W, weight=1.0)
    with pytest.raises(SegmentError, match="background model"):
        Segmenter(device="cpu").segment(image(), truth, background=BackgroundModel(C, H, W + 1))


def test_camera_groups_on_host_threads_equal_one_launch(rng, monkeypatch):
    """On the CPU device the per-pixel kernels run a group of cameras per host thread (views
    sliced along the camera axis): the same model, terms and foreground bit for bit."""
    C, H, W = 3, 40, 52
    truth, image = _camouflage_scene(rng, C, H, W)
    frames = [image() for _ in range(5)]
    frames[-1][:, 10:20, 10:20] = (250, 20, 240)  # something clearly not the background
    out = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("MOCAP_THREADS", threads)
        model = BackgroundModel(C, H, W, 3, margin_px=3, min_count=2, max_count=3, device="cpu")
        assert len(model._groups) == int(threads)
        for i, f in enumerate(frames[:-1]):
            model.update(f, None if i == 0 else np.roll(truth, 3 * i, axis=2))
        out[threads] = (model.mean.numpy().copy(), model.count.numpy().copy(), model.sigma.copy(),
                        model.terms(frames[-1], 16).numpy().copy(), model.foreground(frames[-1]))
    for a, b in zip(out["1"], out["3"]):
        assert np.array_equal(a, b)
    assert out["3"][4].any()
