"""Synthetic sequences: folder contents, ground truth consistent with the images, variants,
determinism."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mocap.calibration import load_calibration
from mocap.model import load_model, pose
from mocap.render import NodeBuffer
from mocap.evaluate import anatomical_angles, read_angles_csv, read_joints_csv
from mocap.sequence import SequenceError, open_sequence
from mocap.synth import SynthError, synthesize

BVH = Path(__file__).resolve().parents[1] / "mocap" / "data" / "cmu_14_14_jumping_jacks.bvh"
SIZE = (160, 120)
N_FRAMES = 5


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "seq"
    res = synthesize(out, bvh=BVH, model="full_body", resolution="paper", frames=N_FRAMES, size=SIZE,
                     background="noise", noise=2.0, flicker=0.05, corrupt_fraction=0.1, seed=7)
    return out, res


def _read(path, flags=cv2.IMREAD_UNCHANGED):
    img = cv2.imread(str(path), flags)
    assert img is not None, path
    return img


def test_folder_layout(seq):
    out, res = seq
    meta = json.loads((out / "meta.json").read_text())
    assert meta["n_frames"] == N_FRAMES and meta["fps"] == 30.0 and meta["seed"] == 7
    assert meta["cameras"] == ["cam_01", "cam_02", "cam_03", "cam_04"]
    # round(0.1 * 5 frames * 4 cameras) = 2 corrupted images, listed
    assert len(meta["corrupted"]) == 2 and meta["corrupted"] == res.corrupted
    for cam in meta["cameras"]:
        for sub in ("images", "masks"):
            files = sorted((out / sub / cam).glob("*.png"))
            assert [f.name for f in files] == [f"{t:06d}.png" for t in range(N_FRAMES)]
        assert _read(out / "images" / cam / "000000.png").shape == (SIZE[1], SIZE[0], 3)
        assert set(np.unique(_read(out / "masks" / cam / "000000.png"))) <= {0, 255}


def test_masks_equal_fresh_rasterisation(seq):
    out, _ = seq
    gt = np.load(out / "ground_truth" / "pose.npz")
    model = load_model(str(gt["model"]), resolution=str(gt["resolution"]), skinning=str(gt["skinning"]))
    cams = load_calibration(out / "calibration.toml")
    nb = NodeBuffer(cams)
    posed = pose(model, gt["M"], gt["theta"])
    for t in range(N_FRAMES):
        fresh = nb.rasterize(posed.vertices[t].astype(np.float32), model.faces).mask()
        for c, cam in enumerate(cams):
            written = _read(out / "masks" / cam.name / f"{t:06d}.png") == 255
            assert np.array_equal(written, fresh[c]), (t, cam.name)
        assert fresh.mean() > 0.02  # the subject is in view


def test_joint_centres_project_into_masks(seq):
    out, _ = seq
    cams = load_calibration(out / "calibration.toml")
    with open(out / "ground_truth" / "joints.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["joint"] for r in rows} >= {"pelvis", "l_elbow", "r_knee", "head"}
    assert len(rows) == N_FRAMES * len({r["joint"] for r in rows})
    for r in rows:
        X = np.array([float(r["x"]), float(r["y"]), float(r["z"])])
        for cam in cams:
            u, v = cam.project(X)
            mask = _read(out / "masks" / cam.name / f"{int(r['frame']):06d}.png")
            assert mask[int(round(v)), int(round(u))] == 255, (r["frame"], r["joint"], cam.name)


def test_angles_match_joint_centres(seq):
    out, _ = seq
    gt = np.load(out / "ground_truth" / "pose.npz")
    names = [str(n) for n in gt["centre_names"]]
    expected = anatomical_angles({n: gt["centres"][:, j] for j, n in enumerate(names)})
    angles, frames = read_angles_csv(out / "ground_truth" / "angles.csv")
    assert list(frames) == list(range(N_FRAMES))
    assert {"l_elbow_flexion", "r_knee_flexion", "l_shoulder_elevation"} <= set(angles)
    for key, values in expected.items():
        # 4 decimals in the file
        np.testing.assert_allclose(angles[key], values, atol=1e-4)
    joints, _ = read_joints_csv(out / "ground_truth" / "joints.csv")
    for j, n in enumerate(names):
        np.testing.assert_allclose(joints[n], gt["centres"][:, j], atol=1e-6)  # 6 decimals


def test_reads_back_as_sequence(seq):
    out, res = seq
    cams = load_calibration(out / "calibration.toml")
    for a, b in zip(cams, res.cameras):
        assert a.name == b.name and a.size == b.size
        np.testing.assert_allclose(a.K, b.K, rtol=1e-12)
        np.testing.assert_allclose(a.R, b.R, atol=1e-12)
        np.testing.assert_allclose(a.t, b.t, atol=1e-12)
    with open_sequence(out, use_masks=True) as s:
        assert len(s) == N_FRAMES and s.fps == 30.0
        assert s.camera_names == [c.name for c in cams]
        images, masks = s.frame(2), s.masks(2)
        assert images.shape == (4, SIZE[1], SIZE[0], 3)
        for c, cam in enumerate(cams):
            rgb = _read(out / "images" / cam.name / "000002.png")[..., ::-1]
            assert np.array_equal(images[c], rgb)
            assert np.array_equal(masks[c], _read(out / "masks" / cam.name / "000002.png"))
        assert set(s.ground_truth_joints) >= {"pelvis", "l_wrist"}


def test_corrupted_images_differ_masks_do_not(seq, tmp_path):
    out, res = seq
    clean = synthesize(tmp_path / "clean", bvh=BVH, model="full_body", resolution="paper",
                       frames=N_FRAMES, size=SIZE, background="noise", noise=2.0, flicker=0.05,
                       corrupt_fraction=0.0, seed=7)
    assert clean.corrupted == []
    bad = {(d["frame"], d["camera"]) for d in res.corrupted}
    for t in range(N_FRAMES):
        for cam in ("cam_01", "cam_02", "cam_03", "cam_04"):
            name = f"{t:06d}.png"
            same_img = np.array_equal(_read(out / "images" / cam / name),
                                      _read(clean.path / "images" / cam / name))
            # same seed: identical unless corrupted
            assert same_img == ((t, cam) not in bad)
            assert np.array_equal(_read(out / "masks" / cam / name), _read(clean.path / "masks" / cam / name))


def _arm_motion(model, T=3):
    M = np.tile(np.eye(4), (T, 1, 1))
    theta = np.zeros((T, model.n_joints))
    theta[:, model.joint_names.index("l_elbow_flex")] = np.linspace(0.0, 1.2, T)
    return M, theta


def test_variants_and_seed(tmp_path):
    model = load_model("upper_torso", resolution="paper")
    motion = _arm_motion(model)
    kw = dict(motion=motion, model=model, n_cameras=2, size=(96, 72), seed=3)
    plain = synthesize(tmp_path / "a", **kw)
    again = synthesize(tmp_path / "b", **kw)
    noisy = synthesize(tmp_path / "c", noise=8.0, blur=1.0, **kw)
    other = synthesize(tmp_path / "d", **{**kw, "seed": 4}, noise=8.0, blur=1.0)
    img = lambda r, t=1: _read(r.path / "images" / "cam_01" / f"{t:06d}.png").astype(float)
    mask = _read(plain.path / "masks" / "cam_01" / "000001.png") == 0
    assert np.array_equal(img(plain), img(again))  # deterministic from the seed
    assert img(plain)[mask].std(axis=0).max() < 1e-9  # plain background
    assert img(noisy)[mask].std(axis=0).min() > 2.0  # noise shows on the background
    assert not np.array_equal(img(noisy), img(other))  # another seed, other noise
    # the elbow moves: the model's silhouette changes between frames
    assert not np.array_equal(_read(plain.path / "masks" / "cam_01" / "000000.png"),
                              _read(plain.path / "masks" / "cam_01" / "000002.png"))


def test_bad_options_raise(tmp_path):
    model = load_model("upper_torso", resolution="paper")
    motion = _arm_motion(model)
    with pytest.raises(SynthError, match="BVH file"):
        synthesize(tmp_path / "x", bvh=tmp_path / "missing.bvh", model=model)
    with pytest.raises(SynthError, match="corrupt_fraction"):
        synthesize(tmp_path / "x", motion=motion, model=model, corrupt_fraction=2.0)
    with pytest.raises(SynthError, match="background"):
        synthesize(tmp_path / "x", motion=motion, model=model, background="nothing-here")
    with pytest.raises(SynthError, match="motion must be"):
        synthesize(tmp_path / "x", motion=(motion[0], motion[1][:, :3]), model=model)


def test_empty_frames_show_the_background(tmp_path):
    model = load_model("upper_torso", resolution="paper")
    motion = _arm_motion(model)
    res = synthesize(tmp_path / "e", motion=motion, model=model, n_cameras=2, size=(96, 72), seed=3,
                     background="noise", noise=4.0, empty_frames=2)
    seq = open_sequence(res.path, use_masks=True)
    empty = seq.background_images()
    assert empty.shape == (2, 2, 72, 96, 3) and empty.dtype == np.uint8
    frame, person = seq.frame(1).astype(float), seq.masks(1) > 0
    diff = np.abs(empty[0].astype(float) - frame).max(axis=-1)
    # the same background where the person is not (pixel noise 4 only), not where they are
    assert np.median(diff[~person]) < 12 and np.median(diff[person]) > 20
    assert not np.array_equal(empty[0], empty[1])  # their own noise draws
    assert open_sequence(tmp_path / "e").background_images(max_images=1).shape[0] == 1
    # a camera without empty-scene images is named
    import shutil
    shutil.rmtree(res.path / "background" / "cam_02")
    with pytest.raises(SequenceError, match="cam_02"):
        open_sequence(res.path).background_images()
