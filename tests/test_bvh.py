"""BVH reader, forward kinematics, Euler conversions and writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from _paths import SHARED_DATA

from mocap.geometry import exp_so3
from mocap.io.bvh import BVHError, BVHMotion, euler_to_matrix, matrix_to_euler, read_bvh, write_bvh

BUNDLED = Path(__file__).resolve().parents[1] / "mocap" / "data" / "cmu_14_14_jumping_jacks.bvh"
SHARED = SHARED_DATA / "bvh"
SHARED_FILES = sorted(SHARED.glob("*.bvh")) if SHARED.is_dir() else []

# float64 products of a few 3x3 rotations: round-off only
_ROUNDOFF = 1e-9

SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 2 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 1 0
    }
  }
  JOINT Leg
  {
    OFFSET 1 0 0
    CHANNELS 1 Zrotation
    End Site
    {
      OFFSET 0 -3 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 0 0 0 0 0 0 0
1 2 3 90 0 0 90 0 0 90
"""


def _write(tmp_path, text, name="m.bvh"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_small_file_structure_and_kinematics(tmp_path):
    m = read_bvh(_write(tmp_path, SMALL))
    assert m.joint_names == ["Hips", "Chest", "Leg"]
    assert m.parents.tolist() == [-1, 0, 0]
    assert m.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert m.channels[2] == ("Zrotation",)
    assert m.n_channels == 10 and m.n_frames == 2 and m.frame_time == 0.5
    assert m.end_site_names == ["Chest_End", "Leg_End"]
    P = m.world_positions(end_sites=True)
    # frame 0: rest pose shifted by the root translation
    np.testing.assert_allclose(P[0], [[1, 2, 3], [1, 4, 3], [2, 2, 3], [1, 5, 3], [2, -1, 3]], atol=_ROUNDOFF)
    # frame 1: the root turns 90 deg about Z (x -> y, y -> -x), Chest a further 90 deg
    # about its own X, Leg a further 90 deg about Z
    np.testing.assert_allclose(P[1, 0], [1, 2, 3], atol=_ROUNDOFF)
    np.testing.assert_allclose(P[1, 1], [1 - 2, 2, 3], atol=_ROUNDOFF)
    np.testing.assert_allclose(P[1, 2], [1, 3, 3], atol=_ROUNDOFF)
    # Chest: Rz(90) @ Rx(90) @ (0,1,0) = Rz(90) @ (0,0,1) = (0,0,1)
    np.testing.assert_allclose(P[1, 3], [1 - 2, 2, 4], atol=_ROUNDOFF)
    # Leg end: Rz(90) @ Rz(90) @ (0,-3,0) = (0,3,0)
    np.testing.assert_allclose(P[1, 4], [1, 6, 3], atol=_ROUNDOFF)


def test_channel_order_is_multiplication_order(tmp_path, rng):
    # the same three angles under two channel orders give R = product in the listed order
    angles = rng.uniform(-80, 80, 3)
    for order in ("ZXY", "XYZ", "YZX"):
        text = SMALL.replace("Xrotation Yrotation Zrotation", " ".join(f"{a}rotation" for a in order))
        m = read_bvh(_write(tmp_path, text))
        m.motion[:] = 0.0
        m.motion[:, 6:9] = angles
        R, _ = m.local_transforms()
        np.testing.assert_allclose(R[0, 1], euler_to_matrix(angles, order), atol=_ROUNDOFF)


@pytest.mark.parametrize("order", ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"])
def test_euler_round_trip(order, rng):
    angles = rng.uniform(-179, 179, (200, 3))
    angles[:, 1] = rng.uniform(-89, 89, 200)
    angles[:3, 1] = [90.0, -90.0, 90.0]  # gimbal lock: only the matrix is recoverable
    R = euler_to_matrix(angles, order)
    back = matrix_to_euler(R, order)
    np.testing.assert_allclose(euler_to_matrix(back, order), R, atol=1e-12)
    np.testing.assert_allclose(back[3:], angles[3:], atol=1e-9)
    assert np.all(np.abs(back[:, 1]) <= 90.0 + 1e-9)


def test_bundled_file_reads():
    m = read_bvh(BUNDLED)
    assert m.n_joints == 31 and m.n_frames == 400 and m.n_channels == 96
    assert m.frame_time == pytest.approx(0.0083333)
    assert len(m.end_parents) == 7


@pytest.mark.parametrize("precision", [None, 6])
def test_write_read_round_trip(tmp_path, precision):
    m = read_bvh(BUNDLED)
    m.motion = m.motion[:40]
    out = tmp_path / "out.bvh"
    write_bvh(out, m, precision=precision)
    r = read_bvh(out)
    assert r.joint_names == m.joint_names and r.channels == m.channels
    assert r.parents.tolist() == m.parents.tolist() and r.end_parents.tolist() == m.end_parents.tolist()
    tol = 0.0 if precision is None else 0.5 * 10.0**-precision  # half a unit in the last decimal
    np.testing.assert_allclose(r.offsets, m.offsets, rtol=0, atol=tol)
    np.testing.assert_allclose(r.end_offsets, m.end_offsets, rtol=0, atol=tol)
    np.testing.assert_allclose(r.motion, m.motion, rtol=0, atol=tol)
    assert r.frame_time == m.frame_time
    # a second write of what was read is the same text: the format is stable
    out2 = tmp_path / "out2.bvh"
    write_bvh(out2, r, precision=precision)
    assert out2.read_text() == out.read_text()


def _reference_fk(parents, offsets, root_t, rot):
    """Independent forward kinematics from local rotation matrices."""
    F, J = rot.shape[:2]
    Rw = np.zeros((F, J, 3, 3))
    P = np.zeros((F, J, 3))
    for f in range(F):
        for j in range(J):
            if parents[j] < 0:
                Rw[f, j], P[f, j] = rot[f, j], root_t[f]
            else:
                p = parents[j]
                Rw[f, j] = Rw[f, p] @ rot[f, j]
                P[f, j] = P[f, p] + Rw[f, p] @ offsets[j]
    return P


@pytest.mark.parametrize("order", ["ZXY", "XYZ"])
def test_generic_skeleton_written_as_bvh(tmp_path, rng, order):
    # a branching tree with random offsets and rotations: the BVH file read back
    # reproduces the joint positions computed straight from the rotation matrices
    J, F = 7, 5
    parents = np.array([-1, 0, 1, 2, 0, 4, 0])  # three branches, in depth-first order
    offsets = rng.normal(size=(J, 3))
    offsets[0] = [0.1, 0.2, 0.9]
    root_t = rng.normal(size=(F, 3))
    rot = exp_so3(rng.normal(size=(F, J, 3)))
    m = BVHMotion.from_local_rotations(
        [f"j{k}" for k in range(J)], parents, offsets, root_translation=root_t, rotations=rot,
        frame_time=1 / 30, order=order, end_parents=[3, 5], end_offsets=[[0, 0.1, 0], [0, 0, 0.2]],
    )
    out = tmp_path / "skel.bvh"
    write_bvh(out, m, precision=None)
    r = read_bvh(out)
    expected = _reference_fk(parents, offsets, root_t, rot)
    np.testing.assert_allclose(r.world_positions(), expected, atol=1e-9)
    R, _ = r.local_transforms()
    np.testing.assert_allclose(R, rot, atol=1e-9)
    assert r.world_positions(end_sites=True).shape == (F, J + 2, 3)


def test_generic_skeleton_bad_parents():
    with pytest.raises(BVHError, match="parent"):
        BVHMotion.from_local_rotations(
            ["a", "b"], [1, -1], np.zeros((2, 3)), root_translation=np.zeros((1, 3)),
            rotations=np.broadcast_to(np.eye(3), (1, 2, 3, 3)), frame_time=0.1,
        )


def _mutations():
    lines = SMALL.splitlines()

    def edit(k, new):
        out = list(lines)
        out[k] = new
        return "\n".join(out) + "\n"

    def drop(k):
        return "\n".join(lines[:k] + lines[k + 1:]) + "\n"

    # (text, line the message must name, words the message must contain)
    yield edit(4, "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation"), 5, "only 5 channel names"
    yield edit(8, "    CHANNELS 2 Xrotation Yrotation Zrotation"), 9, "more channel names"
    yield edit(8, "    CHANNELS three Xrotation"), 9, "count"
    yield edit(7, "    OFFSET 0 two 0"), 8, "number"
    # the '}' closing Chest is gone: Leg becomes its child and the root is never closed
    yield drop(13), 23, "missing '}'"
    yield edit(14, "  Bone Leg"), 15, "expected JOINT, End Site or '}'"
    yield edit(25, "Frames: 3"), 29, "ends after 2 frames"
    yield edit(25, "Frames: 1"), 29, "more frame lines"
    yield edit(28, "1 2 3 90 0 0 90 0 0"), 29, "has 9 values"
    yield edit(28, "1 2 3 90 0 0 90 x 0 90"), 29, "non-numeric value 'x'"
    yield edit(26, "Frame Time: soon"), 27, "Frame Time"
    yield edit(0, "HIERARCHIES"), 1, "starts with HIERARCHY"
    yield "\n".join(lines[:24]) + "\n", 24, "no MOTION"


@pytest.mark.parametrize("text,line,words", list(_mutations()))
def test_bad_files_name_the_line(tmp_path, text, line, words):
    path = _write(tmp_path, text, "broken.bvh")
    with pytest.raises(BVHError) as info:
        read_bvh(path)
    msg = str(info.value)
    assert "broken.bvh" in msg and f"line {line}:" in msg and words in msg, msg


def test_missing_file(tmp_path):
    with pytest.raises(BVHError, match="cannot read"):
        read_bvh(tmp_path / "nope.bvh")


@pytest.mark.skipif(not SHARED_FILES, reason="shared BVH data not present")
@pytest.mark.parametrize("path", SHARED_FILES, ids=lambda p: p.name)
def test_shared_files_parse(path):
    m = read_bvh(path)
    assert m.motion.shape == (m.n_frames, m.n_channels) and m.n_frames > 100
    assert np.all(np.isfinite(m.world_positions(slice(0, 10), end_sites=True)))
