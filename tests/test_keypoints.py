"""Other systems' 3D keypoints (mocap.io.keypoints): names mapped onto the joint centres,
axis conventions found from a reference or from the cameras, and their use by
``mocap.evaluate`` and ``--init-joints``."""

from __future__ import annotations

import types

import numpy as np
import pytest

from mocap.camera import Camera
from mocap.evaluate import EvaluationError, evaluate, write_joints_csv
from mocap.io.keypoints import (CONVENTIONS, KeypointError, choose_convention, map_keypoint_names,
                                read_keypoints, to_world)
from mocap.io.opensim import write_trc

# the HALPE_26 names as Pose2Sim writes them in its .trc files
POSE2SIM = {"Hip": "pelvis", "RHip": "r_hip", "RKnee": "r_knee", "RAnkle": "r_ankle", "LHip": "l_hip",
            "LKnee": "l_knee", "LAnkle": "l_ankle", "Neck": "neck", "RShoulder": "r_shoulder",
            "RElbow": "r_elbow", "RWrist": "r_wrist", "LShoulder": "l_shoulder", "LElbow": "l_elbow",
            "LWrist": "l_wrist"}


def _walker(F=12, seed=0):
    """Joint centres (world, Z up) of a figure walking along x, 1.7 m tall, at (1, 2)."""
    rng = np.random.default_rng(seed)
    base = {"pelvis": (0, 0, 0.95), "neck": (0, 0, 1.45), "l_shoulder": (0, 0.18, 1.42),
            "r_shoulder": (0, -0.18, 1.42), "l_elbow": (0, 0.2, 1.12), "r_elbow": (0, -0.2, 1.12),
            "l_wrist": (0.1, 0.2, 0.88), "r_wrist": (0.1, -0.2, 0.88), "l_hip": (0, 0.1, 0.92),
            "r_hip": (0, -0.1, 0.92), "l_knee": (0.05, 0.1, 0.5), "r_knee": (0.05, -0.1, 0.5),
            "l_ankle": (0, 0.1, 0.08), "r_ankle": (0, -0.1, 0.08)}
    t = np.arange(F)[:, None]
    move = np.hstack([1.0 + 0.04 * t, 2.0 + 0 * t, 0 * t])
    return {k: np.asarray(v, float)[None] + move + rng.normal(0, 0.002, (F, 3)) for k, v in base.items()}


def _pose2sim_trc(path, joints, frames=None, fps=60.0):
    """Write ``joints`` (world) as Pose2Sim does: HALPE names, its Z-up to Y-up columns."""
    R = CONVENTIONS["pose2sim"]
    inv = {v: k for k, v in POSE2SIM.items()}
    write_trc(path, {inv[k]: v @ R for k, v in joints.items()}, fps, frames=frames, up="Z")
    return path


def test_names_of_other_systems_map_onto_the_centres():
    got = map_keypoint_names(list(POSE2SIM) + ["Head", "Nose", "RBigToe"])
    assert {v: k for k, v in got.items()} == POSE2SIM  # Head (HALPE: the top of the head) is left out
    for names in (["left_elbow", "right_knee"], ["LeftElbow", "RightKnee"], ["ElbowLeft", "KneeRight"],
                  ["l_elbow", "r_knee"], ["L.Elbow", "R Knee"]):
        assert sorted(map_keypoint_names(names)) == ["l_elbow", "r_knee"], names
    assert map_keypoint_names(["MidHip", "Hip"]) == {"pelvis": "MidHip"}
    assert map_keypoint_names(["head", "spine", "l_wrist"]) == {"head": "head", "spine": "spine", "l_wrist": "l_wrist"}


def test_axis_convention_from_a_reference_and_from_the_cameras():
    world = _walker()
    for name, R in CONVENTIONS.items():
        file_pts = {k: v @ R for k, v in world.items()}  # world = R @ file
        assert choose_convention(file_pts, reference=world)[0] == name
        back = to_world(file_pts, name)
        np.testing.assert_allclose(back["l_knee"], world["l_knee"], atol=1e-12)
    cams = [Camera.look_at(f"cam_{i}", [1.2 + 4 * np.cos(a), 2 + 4 * np.sin(a), 1.8], [1.2, 2.0, 1.0],
                           focal=600.0, size=(640, 480)) for i, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False))]
    for name, R in CONVENTIONS.items():
        got, share = choose_convention({k: v @ R for k, v in world.items()}, cameras=cams)
        assert got == name and share > 0.9, (name, got, share)
    with pytest.raises(KeypointError, match="unknown axis convention"):
        to_world(world, "x-up")


def test_evaluate_against_a_pose2sim_trc(tmp_path):
    truth = _walker(F=12)
    result = {k: v + np.array([0.01, 0.0, 0.0]) for k, v in truth.items()}  # 10 mm off along x
    write_joints_csv(tmp_path / "res" / "joints.csv", result, frames=np.arange(12) + 30)
    trc = _pose2sim_trc(tmp_path / "p2s.trc", truth, frames=np.arange(12))
    e = evaluate(tmp_path / "res", trc, truth_offset=30)
    assert e["axes"] == {"truth": "pose2sim"} and e["frames"] == 12
    assert abs(e["overall_mm"]["mean"] - 10.0) < 1e-6
    assert e["angle_error_deg"]["l_elbow_flexion"]["rms"] < 1e-6  # angles from the centres (a shift keeps them)
    # mocap's own markers.trc (OpenSim's Y up) reads back in its axes
    write_trc(tmp_path / "markers.trc", truth, 60.0, frames=np.arange(12) + 30)
    e2 = evaluate(tmp_path / "markers.trc", tmp_path / "res")
    assert e2["axes"] == {"result": "opensim"} and abs(e2["overall_mm"]["mean"] - 10.0) < 1e-6
    write_trc(tmp_path / "late.trc", truth, 60.0, frames=np.arange(12) + 31)  # one frame later
    e3 = evaluate(tmp_path / "late.trc", tmp_path / "res", truth_offset=1)  # the offset applies either way
    assert e3["frames"] == 12 and abs(e3["overall_mm"]["mean"] - 10.0) < 1e-6
    with pytest.raises(EvaluationError, match="do not overlap"):
        evaluate(tmp_path / "res", trc)  # frames 0-11 against 30-41 without the offset
    bad = tmp_path / "bad.trc"
    write_trc(bad, {"Marker1": truth["neck"], "Marker2": truth["pelvis"]}, 60.0)
    with pytest.raises(EvaluationError, match="named like a joint centre"):
        evaluate(tmp_path / "res", bad, truth_offset=30)


def test_init_joints_from_another_systems_trc(tmp_path):
    from mocap.cli import _load_init

    world = _walker(F=10)
    trc = _pose2sim_trc(tmp_path / "p2s.trc", world, frames=np.arange(10))
    cams = [Camera.look_at(f"cam_{i}", [1.2 + 4 * np.cos(a), 2 + 4 * np.sin(a), 1.8], [1.2, 2.0, 1.0],
                           focal=600.0, size=(640, 480)) for i, a in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False))]
    seq = types.SimpleNamespace(cameras=cams, frame_numbers=np.arange(4, 10))  # --frames 4:10
    first = _load_init(trc, None, False, seq, None)
    assert sorted(first) == sorted(POSE2SIM.values())
    np.testing.assert_allclose(first["r_knee"], world["r_knee"][4], atol=1e-5)  # the first tracked frame
    far = _pose2sim_trc(tmp_path / "far.trc", {k: v + 100.0 for k, v in world.items()})
    import typer

    with pytest.raises(typer.Exit):
        _load_init(far, None, False, seq, None)  # no convention puts it in view
    assert read_keypoints(trc)[2] == pytest.approx(60.0)


def test_a_marker_system_at_another_rate_is_resampled_by_time(tmp_path):
    """A 120 Hz file against a 30 fps result: compared at the result's frame times."""
    import json

    def at(t):  # joint centres moving smoothly (linear in time), world
        base = _walker(F=1, seed=1)
        return {k: v[0][None] + np.stack([0.5 * t, 0.1 * t, 0.0 * t], axis=1) for k, v in base.items()}

    res = tmp_path / "res"
    write_joints_csv(res / "joints.csv", at(np.arange(12) / 30.0), frames=np.arange(12))
    (res / "summary.json").write_text(json.dumps({"fps_sequence": 30.0}))
    _pose2sim_trc(tmp_path / "vicon.trc", at(np.arange(60) / 120.0), frames=np.arange(60), fps=120.0)
    e = evaluate(res, tmp_path / "vicon.trc")
    assert e["frames"] == 12 and e["overall_mm"]["max"] < 1e-6, e["overall_mm"]
    # without the result's rate the frames would be taken as the same instants: 120 Hz frame k
    # against 30 fps frame k, a quarter of the way
    e2 = evaluate(tmp_path / "res" / "joints.csv", tmp_path / "vicon.trc", result_fps=120.0)
    assert e2["overall_mm"]["max"] > 10.0
