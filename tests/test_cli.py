"""The mocap command end to end on a tiny sequence, its bad-input exits, and the OpenSim writers."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import mocap
from mocap.cli import EXIT_BAD_INPUT, app
from mocap.io.opensim import read_mot, read_trc, write_mot, write_trc

runner = CliRunner()
BVH = mocap.__file__.replace("__init__.py", "data/cmu_14_14_jumping_jacks.bvh")


@pytest.fixture(scope="module")
def tiny_seq(tmp_path_factory):
    seq = tmp_path_factory.mktemp("cli") / "seq"
    r = runner.invoke(app, ["synth", BVH, "--out", str(seq), "--frames", "3", "--width", "328",
                            "--height", "245", "--quiet"])
    assert r.exit_code == 0, r.output
    return seq


def test_synth_track_eval_render(tiny_seq, tmp_path):
    out = tmp_path / "out"
    r = runner.invoke(app, ["track", str(tiny_seq), "--out", str(out), "--use-masks", "--init-from-truth",
                            "--model", "full_body", "--iterations", "12", "--quiet"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 3 and summary["frames_failed"] == []
    assert (out / "mocap.log").is_file()
    r = runner.invoke(app, ["eval", str(out), "--truth", str(tiny_seq), "--json", str(tmp_path / "e.json")])
    assert r.exit_code == 0, r.output
    assert "overall" in r.output
    e = json.loads((tmp_path / "e.json").read_text())
    assert e["overall_mm"]["mean"] < 25.0
    r = runner.invoke(app, ["render", str(out), "--seq", str(tiny_seq), "--frames", "2"])
    assert r.exit_code == 0, r.output
    assert (out / "overlay.png").is_file() and (out / "angles.png").is_file()
    import cv2

    cap = cv2.VideoCapture(str(out / "overlay_cam_01.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3  # one overlay video frame per tracked frame
    cap.release()
    # the BVH written by track reads back with our reader
    from mocap.io.bvh import read_bvh

    assert read_bvh(out / "motion.bvh").motion.shape[0] == 3


def test_synth_subject_of_another_build(tiny_seq, tmp_path):
    """--girth and --limb-length reshape the rendered subject; a bad --scale exits with a message."""
    import cv2

    seq = tmp_path / "wide"
    r = runner.invoke(app, ["synth", BVH, "--out", str(seq), "--frames", "1", "--width", "328", "--height", "245",
                            "--girth", "1.2", "--limb-length", "1.05", "--quiet"])
    assert r.exit_code == 0, r.output

    def stoutness(d):  # silhouette area over its height squared (the rig's focal fits the subject;
        # measured 0.165 against 0.147)
        m = cv2.imread(str(d / "masks" / "cam_01" / "000000.png"), 0) > 0
        rows = np.flatnonzero(m.any(axis=1))
        return m.sum() / float(rows[-1] - rows[0] + 1) ** 2

    assert stoutness(seq) > 1.08 * stoutness(tiny_seq), (stoutness(seq), stoutness(tiny_seq))
    wrist = lambda d: mocap.open_sequence(d).ground_truth_joints["l_wrist"][0]  # noqa: E731
    assert np.linalg.norm(wrist(seq) - wrist(tiny_seq)) > 0.01  # longer arms move the wrists
    r = runner.invoke(app, ["synth", BVH, "--out", str(tmp_path / "bad"), "--frames", "1", "--scale", "-1", "--quiet"])
    assert r.exit_code == EXIT_BAD_INPUT and "--scale" in r.output


def test_batch_tracks_sequences_of_one_rig(tiny_seq, tmp_path):
    root = tmp_path / "batch"
    r = runner.invoke(app, ["batch", str(tiny_seq), str(tiny_seq), "--out-root", str(root), "--use-masks",
                            "--init-from-truth", "--slots", "2", "--iterations", "12", "--quiet"])
    assert r.exit_code == 0, r.output
    for name in ("seq", "seq-2"):
        summary = json.loads((root / name / "summary.json").read_text())
        assert summary["frames"] == 3 and summary["frames_failed"] == []
    a, b = (mocap.TrackResult.load(root / n) for n in ("seq", "seq-2"))
    np.testing.assert_allclose(a.centres, b.centres, atol=1e-6)  # the same sequence twice tracks the same
    r = runner.invoke(app, ["batch", str(tiny_seq), str(tmp_path / "nope"), "--out-root", str(root)])
    assert r.exit_code == EXIT_BAD_INPUT and "nope" in r.output


def test_track_bad_inputs_exit_with_a_message(tiny_seq, tmp_path):
    r = runner.invoke(app, ["track", str(tmp_path), "--out", str(tmp_path / "o")])
    assert r.exit_code == EXIT_BAD_INPUT and "calibration" in r.output.lower()
    r = runner.invoke(app, ["track", str(tiny_seq), "--out", str(tmp_path / "o"), "--frames", "10:20",
                            "--use-masks", "--init-from-truth"])
    assert r.exit_code == EXIT_BAD_INPUT and "frame" in r.output.lower()
    bad = tmp_path / "pose.npz"
    theta = np.zeros(mocap.load_model("upper_torso").n_joints)
    theta[2] = np.nan
    np.savez(bad, M=np.eye(4), theta=theta)
    r = runner.invoke(app, ["track", str(tiny_seq), "--out", str(tmp_path / "o"), "--use-masks",
                            "--init-pose", str(bad)])
    assert r.exit_code == EXIT_BAD_INPUT and "nan" in r.output.lower()


def test_trc_and_mot_round_trip(tmp_path, rng):
    markers = {"pelvis": rng.normal(size=(5, 3)), "l_wrist": rng.normal(size=(5, 3))}
    markers["l_wrist"][2] = np.nan  # not seen in frame 2: an empty field
    for up in ("Y", "Z"):
        write_trc(tmp_path / "m.trc", markers, 60.0, frames=np.arange(10, 15), up=up)
        back, frames, fps = read_trc(tmp_path / "m.trc", up=up)
        assert fps == 60.0 and frames.tolist() == list(range(10, 15))
        for k in markers:
            np.testing.assert_allclose(back[k], markers[k], atol=1e-6)
    # Y up for OpenSim: world z becomes the second column
    write_trc(tmp_path / "m.trc", markers, 60.0)
    raw, _, _ = read_trc(tmp_path / "m.trc", up="Z")
    np.testing.assert_allclose(raw["pelvis"][:, 1], markers["pelvis"][:, 2], atol=1e-6)
    cols = {"l_elbow_flexion": rng.uniform(0, 150, 7), "root_tx": rng.normal(size=7)}
    write_mot(tmp_path / "a.mot", cols, 30.0)
    back, t, deg = read_mot(tmp_path / "a.mot")
    assert deg and np.allclose(t, np.arange(7) / 30.0)
    for k in cols:
        np.testing.assert_allclose(back[k], cols[k], atol=1e-6)


def test_motion_json_round_trip(tmp_path, rng):
    from mocap.io.motion_json import MotionJSONError, read_motion_json, write_motion_json

    joints = {"pelvis": rng.normal(size=(4, 3)), "head": rng.normal(size=(4, 3))}
    joints["head"][1] = np.nan
    angles = {"l_elbow_flexion": rng.uniform(0, 150, 4)}
    write_motion_json(tmp_path / "m.json", joints, 50.0, frames=[3, 4, 5, 6], angles=angles)
    j, a, frames, fps = read_motion_json(tmp_path / "m.json")
    assert fps == 50.0 and frames.tolist() == [3, 4, 5, 6]
    np.testing.assert_array_equal(j["head"], joints["head"])
    np.testing.assert_array_equal(a["l_elbow_flexion"], angles["l_elbow_flexion"])
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(MotionJSONError, match="format"):
        read_motion_json(tmp_path / "bad.json")


def test_track_with_segmentation_saves_silhouettes_for_render(tiny_seq, tmp_path):
    out = tmp_path / "seg"
    r = runner.invoke(app, ["track", str(tiny_seq), "--out", str(out), "--init-from-truth", "--frames", "0:2",
                            "--model", "full_body", "--iterations", "8", "--quiet"])
    assert r.exit_code == 0, r.output
    sil = sorted((out / "silhouettes").glob("*/*.png"))
    assert len(sil) == 2 * 4  # 2 frames x 4 cameras
    import cv2

    seg = cv2.imread(str(out / "silhouettes" / "cam_01" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    true = cv2.imread(str(tiny_seq / "masks" / "cam_01" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    inter, union = np.sum((seg > 0) & (true > 0)), np.sum((seg > 0) | (true > 0))
    assert inter / union > 0.85  # the segmentation found the person
    r = runner.invoke(app, ["render", str(out), "--seq", str(tiny_seq), "--frames", "1", "--no-video"])
    assert r.exit_code == 0, r.output
