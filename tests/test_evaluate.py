"""Evaluation (mocap.evaluate): CSV round trips, anatomical angles of known configurations,
and joint / angle errors of known offsets."""

from __future__ import annotations

import numpy as np
import pytest

from mocap.evaluate import (
    EvaluationError,
    anatomical_angles,
    evaluate,
    format_errors,
    read_angles_csv,
    read_joints_csv,
    write_angles_csv,
    write_joints_csv,
)

# joints.csv stores 6 decimals (1 micrometre)
CSV_TOL_M = 5e-7


def _body(elbow_deg=90.0, knee_deg=30.0, elevation_deg=0.0, F=1):
    """A standing body, Z up, with the right elbow flexed by ``elbow_deg`` (forearm forward),
    the left knee flexed by ``knee_deg``, the right upper arm raised sideways by
    ``elevation_deg``; everything else straight."""
    e = np.radians(elevation_deg)
    r_shoulder = np.array([-0.2, 0.0, 1.4])
    upper = 0.3 * np.array([-np.sin(e), 0.0, -np.cos(e)])
    r_elbow = r_shoulder + upper
    # forearm: rotate the upper-arm direction by the flexion about the axis normal to the
    # plane of upper arm and forward (Y)
    u = upper / np.linalg.norm(upper)
    fwd = np.array([0.0, 1.0, 0.0])
    f = np.radians(elbow_deg)
    r_wrist = r_elbow + 0.25 * (np.cos(f) * u + np.sin(f) * fwd)
    k = np.radians(knee_deg)
    l_hip, l_knee = np.array([0.1, 0.0, 0.9]), np.array([0.1, 0.0, 0.5])
    l_ankle = l_knee + 0.4 * np.array([0.0, -np.sin(k), -np.cos(k)])
    J = {
        "pelvis": [0.0, 0.0, 0.95], "neck": [0.0, 0.0, 1.45], "head": [0.0, 0.0, 1.6],
        "r_shoulder": r_shoulder, "r_elbow": r_elbow, "r_wrist": r_wrist,
        "l_shoulder": [0.2, 0.0, 1.4], "l_elbow": [0.2, 0.0, 1.1], "l_wrist": [0.2, 0.0, 0.85],
        "l_hip": l_hip, "l_knee": l_knee, "l_ankle": l_ankle,
        "r_hip": [-0.1, 0.0, 0.9], "r_knee": [-0.1, 0.0, 0.5], "r_ankle": [-0.1, 0.0, 0.1],
    }
    return {n: np.tile(np.asarray(v, float), (F, 1)) for n, v in J.items()}


def test_right_angle_elbow_is_90():
    a = anatomical_angles(_body(elbow_deg=90.0))
    np.testing.assert_allclose(a["r_elbow_flexion"], 90.0, atol=1e-9)
    np.testing.assert_allclose(a["l_elbow_flexion"], 0.0, atol=1e-9)  # straight arm
    np.testing.assert_allclose(a["l_knee_flexion"], 30.0, atol=1e-9)
    np.testing.assert_allclose(a["r_knee_flexion"], 0.0, atol=1e-9)
    np.testing.assert_allclose(a["l_shoulder_elevation"], 0.0, atol=1e-9)  # hanging arm


@pytest.mark.parametrize("elev", [0.0, 45.0, 90.0, 150.0, 180.0])
def test_shoulder_elevation(elev):
    a = anatomical_angles(_body(elevation_deg=elev))
    np.testing.assert_allclose(a["r_shoulder_elevation"], elev, atol=1e-7)


def test_full_flexion_and_missing_joints():
    a = anatomical_angles(_body(elbow_deg=170.0))
    np.testing.assert_allclose(a["r_elbow_flexion"], 170.0, atol=1e-9)
    only_arm = {k: v for k, v in _body().items() if k.startswith("r_") and "hip" not in k and "knee" not in k and "ankle" not in k}
    assert sorted(anatomical_angles(only_arm)) == ["r_elbow_flexion"]  # no neck/pelvis: no elevation


def test_joints_csv_round_trip(tmp_path, rng):
    joints = {n: rng.normal(size=(5, 3)) for n in ("pelvis", "l_elbow", "r_knee")}
    joints["l_elbow"][2] = np.nan  # not tracked in one frame: no row
    frames = np.array([10, 11, 12, 14, 15])
    path = write_joints_csv(tmp_path / "joints.csv", joints, frames)
    text = path.read_text().splitlines()
    assert text[0] == "frame,joint,x,y,z" and len(text) == 1 + 5 * 3 - 1
    back, bf = read_joints_csv(path)
    np.testing.assert_array_equal(bf, frames)
    assert list(back) == ["pelvis", "l_elbow", "r_knee"]
    for n in joints:
        np.testing.assert_allclose(back[n], joints[n], atol=CSV_TOL_M)
    assert np.all(np.isnan(back["l_elbow"][2]))


def test_angles_csv_round_trip(tmp_path, rng):
    angles = {"r_elbow_flexion": rng.uniform(0, 150, 4), "l_knee_flexion": rng.uniform(0, 90, 4)}
    angles["l_knee_flexion"][1] = np.nan
    path = write_angles_csv(tmp_path / "angles.csv", angles, frames=[3, 4, 5, 6])
    back, frames = read_angles_csv(path)
    np.testing.assert_array_equal(frames, [3, 4, 5, 6])
    for n in angles:
        np.testing.assert_allclose(back[n], angles[n], atol=5e-5)  # 4 decimals


def test_bad_csv(tmp_path):
    p = tmp_path / "j.csv"
    p.write_text("frame,name,x,y,z\n0,a,1,2,3\n")
    with pytest.raises(EvaluationError, match="lacks column"):
        read_joints_csv(p)
    p.write_text("frame,joint,x,y,z\n0,a,1,2,oops\n")
    with pytest.raises(EvaluationError, match=r"j.csv:2"):
        read_joints_csv(p)
    p.write_text("frame,joint,x,y,z\n0,a,1,2,3\n0,a,1,2,3\n")
    with pytest.raises(EvaluationError, match="twice"):
        read_joints_csv(p)
    with pytest.raises(EvaluationError, match="not found"):
        read_joints_csv(tmp_path / "none.csv")


def test_evaluate_known_offsets(tmp_path):
    F = 4
    truth = _body(F=F)
    result = {k: v.copy() for k, v in truth.items()}
    result["head"] = result["head"] + [0.0, 0.0, 0.01]  # 10 mm everywhere
    result["l_wrist"][:2] += [0.02, 0.0, 0.0]  # 20 mm in two of four frames
    # move the right wrist so the elbow reads 100 instead of 90 degrees
    moved = _body(elbow_deg=100.0, F=F)
    result["r_wrist"] = moved["r_wrist"]
    write_joints_csv(tmp_path / "out" / "joints.csv", result)
    write_joints_csv(tmp_path / "seq" / "ground_truth" / "joints.csv", truth)

    err = evaluate(tmp_path / "out", tmp_path / "seq")
    assert err["frames"] == F and err["missing_joints"] == []
    je = err["joint_error_mm"]
    assert je["head"]["mean"] == pytest.approx(10.0, abs=1e-3) and je["head"]["rms"] == pytest.approx(10.0, abs=1e-3)
    assert je["l_wrist"]["mean"] == pytest.approx(10.0, abs=1e-3)
    assert je["l_wrist"]["rms"] == pytest.approx(np.sqrt(200.0), abs=1e-3)
    assert je["pelvis"]["max"] == pytest.approx(0.0, abs=1e-3)
    chord = 1e3 * 0.25 * 2 * np.sin(np.radians(10.0) / 2)  # wrist moved on a circle
    assert je["r_wrist"]["mean"] == pytest.approx(chord, abs=1e-3)
    ae = err["angle_error_deg"]
    assert ae["r_elbow_flexion"]["rms"] == pytest.approx(10.0, abs=1e-3)
    assert ae["r_elbow_flexion"]["bias"] == pytest.approx(10.0, abs=1e-3)
    assert ae["r_knee_flexion"]["rms"] == pytest.approx(0.0, abs=1e-3)
    # the l_wrist shift is along X, across the straight arm: flexion atan(20/250) in 2 frames
    shift = np.degrees(np.arctan2(0.02, 0.25))
    assert ae["l_elbow_flexion"]["mean_abs"] == pytest.approx(shift / 2, abs=1e-2)
    n_all = 15 * F
    total = (4 * 10.0 + 2 * 20.0 + 4 * chord) / n_all
    assert err["overall_mm"]["mean"] == pytest.approx(total, abs=1e-3)
    assert "r_elbow_flexion" in format_errors(err)


def test_evaluate_dicts_frame_alignment_and_missing():
    truth = _body(F=5)
    result = {k: v[2:] for k, v in truth.items() if k != "head"}
    err = evaluate((result, np.array([2, 3, 4])), truth)
    assert err["frames"] == 3 and err["missing_joints"] == ["head"]
    assert err["overall_mm"]["max"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(EvaluationError, match="do not overlap"):
        evaluate((result, np.array([7, 8, 9])), truth)
    with pytest.raises(EvaluationError, match="no joints"):
        evaluate("/nonexistent/folder", truth)
