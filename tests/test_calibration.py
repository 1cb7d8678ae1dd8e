"""Calibration files: Pose2Sim TOML and EasyMocap YAML, round trips and every bad case."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from _paths import SHARED_DATA

from mocap import geometry
from mocap.calibration import CalibrationError, load_calibration, natural_key, save_calibration
from mocap.camera import Camera

DEMO_TOML = SHARED_DATA / "pose2sim-demo" / "calibration" / "Calib_qualisys.toml"
needs_demo = pytest.mark.skipif(not DEMO_TOML.is_file(), reason="Pose2Sim demo calibration not present")

# TOML and FileStorage store float64 in full precision ("%.17g" / repr); Rodrigues
# conversion both ways costs a few ulps of the angle
ROUND_TRIP_TOL = 1e-12


def _random_cameras(rng, names):
    cams = []
    for name in names:
        K = np.array([[rng.uniform(500, 2000), 0.0, rng.uniform(300, 700)],
                      [0.0, rng.uniform(500, 2000), rng.uniform(200, 500)],
                      [0.0, 0.0, 1.0]])
        dist = rng.normal(scale=[0.1, 0.05, 1e-3, 1e-3, 0.01])
        R = geometry.exp_so3(rng.normal(size=3))
        cams.append(Camera(name, K, dist, R, rng.normal(size=3), (int(rng.integers(320, 2000)), int(rng.integers(240, 2000)))))
    return cams


def _assert_same(a: Camera, b: Camera, tol=ROUND_TRIP_TOL):
    assert a.name == b.name
    assert a.size == b.size
    np.testing.assert_allclose(a.K, b.K, rtol=0, atol=tol * np.abs(a.K).max())
    np.testing.assert_allclose(a.dist, b.dist, rtol=0, atol=tol)
    np.testing.assert_allclose(a.R, b.R, rtol=0, atol=tol)
    np.testing.assert_allclose(a.t, b.t, rtol=0, atol=tol)


def test_natural_order():
    names = ["cam_10", "cam_2", "cam_1", "Cam_3"]
    assert sorted(names, key=natural_key) == ["cam_1", "cam_2", "Cam_3", "cam_10"]


def test_toml_round_trip(tmp_path, rng):
    cams = _random_cameras(rng, ["cam_10", "cam_2", "side view", "cam_1"])
    path = save_calibration(tmp_path / "calib.toml", cams)
    back = load_calibration(path)
    assert [c.name for c in back] == ["cam_1", "cam_2", "cam_10", "side view"]
    by_name = {c.name: c for c in cams}
    for b in back:
        _assert_same(by_name[b.name], b)


@needs_demo
def test_pose2sim_demo_loads_four_cameras():
    cams = load_calibration(DEMO_TOML)
    assert [c.name for c in cams] == ["cam_01", "cam_02", "cam_03", "cam_04"]
    for c in cams:
        assert c.size == (1088, 1920)
        # the demo cameras stand 3-5 m from the treadmill; their centres are metres apart
        assert 2.0 < np.linalg.norm(c.t) < 6.0
    np.testing.assert_allclose(cams[0].K[0, 0], 1681.244873046875)
    np.testing.assert_allclose(cams[0].rvec, [1.6882754799999993, 1.0483220499999997, -0.41955852000000016], atol=1e-12)
    assert cams[0].dist[4] == 0.0  # 4 values given, k3 padded


@needs_demo
def test_folder_and_five_distortion_values(tmp_path):
    text = DEMO_TOML.read_text().replace(
        "distortions = [ -0.000721609375, 0.002187234375, 9.5e-06, 1.078125e-05]",
        "distortions = [ -0.000721609375, 0.002187234375, 9.5e-06, 1.078125e-05, 0.125]",
    )
    (tmp_path / "calibration.toml").write_text(text)
    cams = load_calibration(tmp_path)
    assert cams[0].dist[4] == 0.125 and cams[1].dist[4] == 0.0


_GOOD = """
[cam_1]
name = "cam_1"
size = [ 640.0, 480.0]
matrix = [ [ 800.0, 0.0, 320.0], [ 0.0, 800.0, 240.0], [ 0.0, 0.0, 1.0]]
distortions = [ 0.01, -0.002, 0.0, 0.0]
rotation = [ 0.1, 0.2, 0.3]
translation = [ 0.0, 0.0, 3.0]
fisheye = false

[metadata]
adjusted = false
"""


@pytest.mark.parametrize(
    "old,new,key,why",
    [
        ("translation = [ 0.0, 0.0, 3.0]\n", "", "translation", "missing"),
        ("[ 0.0, 0.0, 3.0]", "[ 0.0, 3.0]", "translation", "shape"),
        ("[ 0.0, 0.0, 3.0]", "[ 0.0, nan, 3.0]", "translation", "non-finite"),
        ("[ 0.1, 0.2, 0.3]", "[ 0.1, inf, 0.3]", "rotation", "non-finite"),
        ("rotation = [ 0.1, 0.2, 0.3]", "rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]", "rotation", "not a rotation"),
        ("rotation = [ 0.1, 0.2, 0.3]", "rotation = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]", "rotation", "not a rotation"),
        ("[ 0.01, -0.002, 0.0, 0.0]", "[ 0.01, -0.002, 0.0]", "distortions", "4 or 5"),
        ("[ 0.0, 0.0, 1.0]]", "[ 0.0, 0.0]]", "matrix", "shape"),
        ("[ 800.0, 0.0, 320.0]", "[ -800.0, 0.0, 320.0]", "matrix", "positive"),
        ("size = [ 640.0, 480.0]", 'size = "640x480"', "size", "numbers"),
        ("size = [ 640.0, 480.0]", "size = [ 640.0, 0.0]", "size", "positive"),
        ("fisheye = false", "fisheye = true", "fisheye", "not supported"),
    ],
)
def test_toml_bad_camera(tmp_path, old, new, key, why):
    assert old in _GOOD
    path = tmp_path / "bad.toml"
    path.write_text(_GOOD.replace(old, new))
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    msg = str(info.value)
    assert str(path) in msg and "'cam_1'" in msg and f"'{key}'" in msg and why in msg, msg


def test_toml_that_does_not_parse(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text(_GOOD.replace("[metadata]", "[metadata"))
    with pytest.raises(CalibrationError, match="not valid TOML") as info:
        load_calibration(path)
    assert str(path) in str(info.value)


def test_missing_file_and_empty_file(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "nothing.toml")
    (tmp_path / "meta_only.toml").write_text("[metadata]\nerror = 0.0\n")
    with pytest.raises(CalibrationError, match="no camera"):
        load_calibration(tmp_path / "meta_only.toml")


def test_good_minimal_file_loads(tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text(_GOOD)
    (cam,) = load_calibration(path)
    np.testing.assert_allclose(cam.R, cv2.Rodrigues(np.array([0.1, 0.2, 0.3]))[0], atol=1e-12)


# --- EasyMocap -----------------------------------------------------------------------------
def _write_easymocap(folder: Path, cams, *, rodrigues: bool, sizes: bool = True):
    intri = cv2.FileStorage(str(folder / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    extri = cv2.FileStorage(str(folder / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    for fs in (intri, extri):
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for c in cams:
            fs.write("", c.name)
        fs.endWriteStruct()
    for c in cams:
        intri.write(f"K_{c.name}", c.K)
        intri.write(f"dist_{c.name}", c.dist.reshape(1, 5))
        if sizes:
            intri.write(f"H_{c.name}", c.size[1])
            intri.write(f"W_{c.name}", c.size[0])
        if rodrigues:
            extri.write(f"R_{c.name}", cv2.Rodrigues(c.R)[0])
        else:
            extri.write(f"Rot_{c.name}", c.R)
        extri.write(f"T_{c.name}", c.t.reshape(3, 1))
    intri.release()
    extri.release()


@pytest.mark.parametrize("rodrigues", [True, False])
def test_easymocap_round_trip(tmp_path, rng, rodrigues):
    cams = _random_cameras(rng, ["10", "2", "1"])
    _write_easymocap(tmp_path, cams, rodrigues=rodrigues)
    by_name = {c.name: c for c in cams}
    # cv2.Rodrigues is an independent implementation of the rotation-vector map (1e-9 apart)
    tol = 1e-9 if rodrigues else ROUND_TRIP_TOL
    for p in (tmp_path, tmp_path / "intri.yml", tmp_path / "extri.yml"):
        back = load_calibration(p)
        assert [c.name for c in back] == ["1", "2", "10"]
        for b in back:
            _assert_same(by_name[b.name], b, tol=tol)


def test_easymocap_without_size_warns(tmp_path, rng):
    cams = _random_cameras(rng, ["a"])
    _write_easymocap(tmp_path, cams, rodrigues=True, sizes=False)
    with pytest.warns(UserWarning, match="size estimated"):
        (cam,) = load_calibration(tmp_path)
    assert cam.size == (int(round(2 * cams[0].K[0, 2] + 1)), int(round(2 * cams[0].K[1, 2] + 1)))


def test_easymocap_bad_cases(tmp_path, rng):
    cams = _random_cameras(rng, ["c1"])
    _write_easymocap(tmp_path, cams, rodrigues=False)
    extri = tmp_path / "extri.yml"
    good = extri.read_text()

    # a reflection instead of a rotation
    fs = cv2.FileStorage(str(extri), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    fs.write("", "c1")
    fs.endWriteStruct()
    fs.write("Rot_c1", np.diag([1.0, 1.0, -1.0]))
    fs.write("T_c1", np.zeros((3, 1)))
    fs.release()
    with pytest.raises(CalibrationError) as info:
        load_calibration(tmp_path)
    msg = str(info.value)
    assert str(extri) in msg and "'c1'" in msg and "'Rot_c1'" in msg and "not a rotation" in msg

    # a missing translation
    text = good.split("T_c1")[0]
    extri.write_text(text)
    with pytest.raises(CalibrationError) as info:
        load_calibration(tmp_path / "intri.yml")
    msg = str(info.value)
    assert str(extri) in msg and "'c1'" in msg and "'T_c1'" in msg and "missing" in msg

    # a file that does not parse
    extri.write_text("%YAML:1.0\n---\nnames: [ c1\n  : : :\n")
    with pytest.raises(CalibrationError) as info:
        load_calibration(tmp_path)
    assert str(extri) in str(info.value)

    # non-finite intrinsics
    extri.write_text(good)
    intri = tmp_path / "intri.yml"
    K = cams[0].K.copy()
    K[0, 2] = np.nan
    fs = cv2.FileStorage(str(intri), cv2.FILE_STORAGE_WRITE)
    fs.write("K_c1", K)
    fs.write("dist_c1", np.zeros((1, 5)))
    fs.release()
    with pytest.raises(CalibrationError) as info:
        load_calibration(tmp_path)
    msg = str(info.value)
    assert str(intri) in msg and "'c1'" in msg and "'K_c1'" in msg and "non-finite" in msg


def test_easymocap_pair_incomplete(tmp_path, rng):
    _write_easymocap(tmp_path, _random_cameras(rng, ["c1"]), rodrigues=True)
    (tmp_path / "extri.yml").unlink()
    with pytest.raises(CalibrationError, match="extri.yml"):
        load_calibration(tmp_path / "intri.yml")
