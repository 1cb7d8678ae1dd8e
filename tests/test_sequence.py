"""Sequence folders (mocap.sequence): tiny synthetic folders for every error case, videos,
size fix-ups, ground-truth alignment, and one frame of the real Pose2Sim demo."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from _paths import SHARED_DATA

from mocap.calibration import save_calibration
from mocap.camera import Camera
from mocap.evaluate import write_joints_csv
from mocap.sequence import SequenceError, open_sequence

DEMO = SHARED_DATA / "pose2sim-demo"
W, H = 64, 48


def _cams(names=("cam_1", "cam_2"), size=(W, H)):
    return [Camera.look_at(n, [3.0 * np.cos(i), 3.0 * np.sin(i), 1.5], [0, 0, 1.0], focal=60.0, size=size)
            for i, n in enumerate(names)]


def _frame_bgr(cam: int, k: int, w=W, h=H) -> np.ndarray:
    """A frame whose pixels encode camera and frame; blue channel (BGR index 0) = 200."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 200
    img[..., 1] = 10 * cam + k
    img[: h // 2, : w // 2, 2] = 255
    return img


def _make(root: Path, *, names=("cam_1", "cam_2"), frames=3, masks=False, sizes=None, calib=True):
    root.mkdir(parents=True, exist_ok=True)
    if calib:
        save_calibration(root / "calibration.toml", _cams(names))
    for c, n in enumerate(names):
        d = root / "images" / n
        d.mkdir(parents=True)
        w, h = (sizes or {}).get(n, (W, H))
        for k in range(frames):
            cv2.imwrite(str(d / f"{k:06d}.png"), _frame_bgr(c, k, w, h))
        if masks:
            md = root / "masks" / n
            md.mkdir(parents=True)
            for k in range(frames):
                m = np.zeros((h, w), np.uint8)
                m[10:20, 5 + k: 30] = 255
                cv2.imwrite(str(md / f"{k:06d}.png"), m)
    return root


def test_open_and_read(tmp_path):
    seq = open_sequence(_make(tmp_path / "s"))
    assert seq.camera_names == ["cam_1", "cam_2"]
    assert seq.n_frames == len(seq) == 3
    assert seq.fps == 30.0 and seq.fps_source == "default"
    img = seq.frame(2)
    assert img.shape == (2, H, W, 3) and img.dtype == np.uint8
    # RGB order: the BGR blue channel comes back last
    assert np.all(img[..., 2] == 200)
    assert img[1, 0, 0, 1] == 10 + 2
    assert seq.masks(0) is None and seq.ground_truth_joints is None
    assert len(list(seq)) == 3
    np.testing.assert_array_equal(seq.frame(-1), img)


def test_masks(tmp_path):
    root = _make(tmp_path / "s", masks=True)
    seq = open_sequence(root, use_masks=True)
    m = seq.masks(1)
    assert m.shape == (2, H, W) and m.dtype == np.uint8
    assert set(np.unique(m)) == {0, 255}
    assert m[0, 15, 6] == 255 and m[0, 15, 5] == 0
    assert open_sequence(root).masks(1) is None


def test_masks_missing(tmp_path):
    with pytest.raises(SequenceError, match="use_masks"):
        open_sequence(_make(tmp_path / "s"), use_masks=True)


def test_missing_calibration(tmp_path):
    with pytest.raises(SequenceError, match="no calibration"):
        open_sequence(_make(tmp_path / "s", calib=False))


def test_calibrated_camera_without_images(tmp_path):
    root = _make(tmp_path / "s")
    save_calibration(root / "calibration.toml", _cams(("cam_1", "cam_2", "cam_3")))
    with pytest.raises(SequenceError, match=r"\['cam_3'\].*cameras=") as info:
        open_sequence(root)
    assert "no images" in str(info.value)
    assert open_sequence(root, cameras=["cam_1", "cam_2"]).camera_names == ["cam_1", "cam_2"]


def test_image_folder_without_calibration(tmp_path):
    root = _make(tmp_path / "s", names=("cam_1", "cam_2", "cam_9"))
    save_calibration(root / "calibration.toml", _cams(("cam_1", "cam_2")))
    with pytest.raises(SequenceError, match=r"\['cam_9'\] but no such camera in the calibration"):
        open_sequence(root)
    assert open_sequence(root, cameras=["cam_2"]).camera_names == ["cam_2"]
    with pytest.raises(SequenceError, match="not in the calibration"):
        open_sequence(root, cameras=["cam_9"])


def test_frame_counts_differ(tmp_path):
    root = _make(tmp_path / "s")
    (root / "images" / "cam_2" / "000002.png").unlink()
    with pytest.raises(SequenceError, match=r"different frame counts \{'cam_1': 3, 'cam_2': 2\}"):
        open_sequence(root)


def test_unreadable_images(tmp_path):
    root = _make(tmp_path / "s")
    (root / "images" / "cam_1" / "000001.png").write_bytes(b"not a png at all")
    seq = open_sequence(root)
    with pytest.raises(SequenceError, match="000001.png cannot be read"):
        seq.frame(1)
    # a truncated first frame is found when opening
    first = root / "images" / "cam_2" / "000000.png"
    first.write_bytes(first.read_bytes()[:40])
    with pytest.raises(SequenceError, match="000000.png cannot be read"):
        open_sequence(root)


def test_frame_range(tmp_path):
    root = _make(tmp_path / "s", frames=4)
    joints = {"l_elbow": np.arange(12, dtype=float).reshape(4, 3)}
    write_joints_csv(root / "ground_truth" / "joints.csv", joints)
    seq = open_sequence(root, frames=range(1, 3))
    np.testing.assert_array_equal(seq.frame_numbers, [1, 2])
    assert seq.frame(0)[0, 0, 0, 1] == 1  # folder frame 1
    np.testing.assert_allclose(seq.ground_truth_joints["l_elbow"], joints["l_elbow"][1:3])
    assert open_sequence(root, frames=slice(2, None)).n_frames == 2
    for bad in (range(2, 6), slice(0, 9), range(-1, 2)):
        with pytest.raises(SequenceError, match="outside"):
            open_sequence(root, frames=bad)
    with pytest.raises(SequenceError, match="selects no frame"):
        open_sequence(root, frames=range(2, 2))
    with pytest.raises(SequenceError, match="outside"):
        seq.frame(2)


def test_scene_samples_span_the_whole_recording(tmp_path):
    """The static scene is learnt from frames spread over the whole recording, not the
    selection alone (in a short selection a subject who stays put would be learnt)."""
    from mocap.tracker import scene_samples

    root = _make(tmp_path / "s", frames=10)
    seq = open_sequence(root, frames=range(6, 9))
    assert seq.n_recorded == 10 and seq.n_frames == 3
    assert seq.recorded_frame(2)[0, 0, 0, 1] == 2  # folder frame 2, outside the selection
    got = sorted(int(img[0, 0, 0, 1]) for img in scene_samples(seq, 5))
    assert got == [0, 2, 4, 6, 9], got
    assert len(scene_samples(seq, 25)) == 10  # every frame at most once
    whole = open_sequence(root)
    assert sorted(int(img[0, 0, 0, 1]) for img in scene_samples(whole, 4)) == [0, 3, 6, 9]
    for bad in (-1, 10):
        with pytest.raises(SequenceError, match="outside the recording"):
            seq.recorded_frame(bad)


def test_small_size_mismatch_pads_and_crops(tmp_path):
    root = _make(tmp_path / "s", masks=True, sizes={"cam_1": (W - 8, H), "cam_2": (W + 4, H - 2)})
    with pytest.warns(UserWarning) as rec:
        seq = open_sequence(root, use_masks=True)
    text = " ".join(str(r.message) for r in rec)
    assert "padded 8 columns of black at the right" in text
    assert "cropped 4 columns at the right" in text and "padded 2 rows of black at the bottom" in text
    img, m = seq.frame(0), seq.masks(0)
    assert img.shape == (2, H, W, 3) and m.shape == (2, H, W)
    assert np.all(img[0, :, W - 8:] == 0) and np.all(img[0, :, : W - 8, 2] == 200)
    assert np.all(img[1, H - 2:] == 0)


def test_gross_size_mismatch_raises(tmp_path):
    root = _make(tmp_path / "s", sizes={"cam_2": (W // 2, H // 2)})
    with pytest.raises(SequenceError, match="32x24 but the calibration says 64x48"):
        open_sequence(root)


def test_different_calibrated_sizes_raise(tmp_path):
    root = _make(tmp_path / "s", sizes={"cam_2": (W + 40, H)})
    cams = _cams()
    cams[1] = cams[1].with_size((W + 40, H))
    save_calibration(root / "calibration.toml", cams)
    with pytest.raises(SequenceError, match="different calibrated image sizes"):
        open_sequence(root)


def test_meta_fps_and_bad_meta(tmp_path):
    root = _make(tmp_path / "s")
    (root / "meta.json").write_text(json.dumps({"fps": 25, "notes": "x"}))
    seq = open_sequence(root)
    assert seq.fps == 25.0 and seq.fps_source == "meta.json" and seq.meta["notes"] == "x"
    (root / "meta.json").write_text("{fps: 25")
    with pytest.raises(SequenceError, match="meta.json"):
        open_sequence(root)


def _write_video(path: Path, frames: int, cam: int):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W, H))
    if not vw.isOpened():
        pytest.skip("OpenCV build cannot write MJPG video")
    for k in range(frames):
        vw.write(_frame_bgr(cam, k))
    vw.release()


def test_videos(tmp_path):
    root = tmp_path / "v"
    (root / "videos").mkdir(parents=True)
    save_calibration(root / "calibration.toml", _cams(("cam_01", "cam_02")))
    for c, stem in enumerate(("cam01", "cam_02")):  # cam01 matches cam_01 after normalising
        _write_video(root / "videos" / f"{stem}.avi", 5, c)
    seq = open_sequence(root)
    assert seq.n_frames == 5 and seq.fps == 25.0 and seq.fps_source == "video"
    imgs = [seq.frame(k) for k in (0, 1, 4, 2)]  # sequential and seeking
    assert imgs[0].shape == (2, H, W, 3)
    # MJPG is lossy: the encoded frame index survives to within a few grey levels
    assert abs(int(imgs[2][1, 30, 40, 1]) - 14) <= 3 and abs(int(imgs[3][0, 30, 40, 1]) - 2) <= 3
    assert abs(int(imgs[0][0, 30, 40, 2]) - 200) <= 6  # RGB: blue last
    seq.close()


def test_truncated_video(tmp_path):
    root = tmp_path / "v"
    (root / "videos").mkdir(parents=True)
    save_calibration(root / "calibration.toml", _cams(("cam_1",)))
    path = root / "videos" / "cam_1.avi"
    _write_video(path, 30, 0)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with pytest.raises(SequenceError, match="cam_1"):
        seq = open_sequence(root)
        for _ in seq:
            pass


def test_unreadable_video(tmp_path):
    root = tmp_path / "v"
    (root / "videos").mkdir(parents=True)
    save_calibration(root / "calibration.toml", _cams(("cam_1",)))
    (root / "videos" / "cam_1.mp4").write_bytes(b"\x00" * 1000)
    with pytest.raises(SequenceError, match="cam_1"):
        open_sequence(root)


@pytest.mark.skipif(not DEMO.is_dir(), reason="Pose2Sim demo data not present")
def test_pose2sim_demo_first_frame(tmp_path):
    root = tmp_path / "demo"
    (root / "videos").mkdir(parents=True)
    (root / "calibration.toml").symlink_to(DEMO / "calibration" / "Calib_qualisys.toml")
    for i in range(1, 5):
        (root / "videos" / f"cam0{i}.mp4").symlink_to(DEMO / "videos" / f"cam0{i}.mp4")
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        seq = open_sequence(root, frames=range(0, 1))
    # cam01 and cam02 are encoded 1080 wide, the calibration says 1088
    padded = [str(r.message) for r in rec if "padded 8 columns" in str(r.message)]
    assert len(padded) == 2 and "cam_01" in padded[0]
    assert seq.camera_names == ["cam_01", "cam_02", "cam_03", "cam_04"]
    assert seq.fps == 60.0
    img = seq.frame(0)
    assert img.shape == (4, 1920, 1088, 3)
    assert np.all(img[0, :, 1080:] == 0)
    assert 40 < img.mean() < 220  # a real, lit lab scene
    seq.close()
