"""Body models: built-in data, NumPy posing, conventions, morphs, update step, bad input."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from _paths import SHARED_DATA

from mocap.geometry import exp_so3, exp_twist, transform_points, transform_twist
from mocap.model import (
    ModelError,
    PoseError,
    apply_update,
    available_models,
    centres_dict,
    group_angles,
    group_rotation,
    interpolate_surfaces,
    load_model,
    morph_amounts,
    pose,
    rbf_weights,
)

MAKEHUMAN = SHARED_DATA / "makehuman"
DEG = np.pi / 180.0
EXACT = 1e-12  # float64 round-off of a few 4x4 products
REST_TOL = 1e-6  # metres: float32 storage of positions ~1 m is ~6e-8
AXES_TOL = 1e-7  # the float32 rest axes of a group are orthonormal to ~1e-8 only

# centre name -> MakeHuman joint vertex group whose centroid defines it
CENTRE_SOURCE = {
    "pelvis": "root____tail", "spine": "spine03____head", "neck": "neck01____head", "head": "head____head",
    **{f"{p}_{c}": f"{b}.{S}____head" for p, S in (("l", "L"), ("r", "R")) for c, b in (
        ("shoulder", "upperarm01"), ("elbow", "lowerarm01"), ("wrist", "wrist"), ("hip", "upperleg01"),
        ("knee", "lowerleg01"), ("ankle", "foot"))},
}


@pytest.fixture(scope="module")
def models():
    return {n: load_model(n) for n in available_models()}


def random_pose(model, rng, margin=0.05):
    lo, hi = model.joint_limits.T.astype(np.float64)
    theta = rng.uniform(lo + margin, hi - margin)
    M = exp_twist(np.r_[rng.normal(scale=0.3, size=3), rng.normal(scale=0.2, size=3)])
    return M, theta


def test_dof_counts_and_names(models):
    assert models["upper_torso"].n_dofs == 26
    assert models["lower_body"].n_dofs == 18
    assert models["full_body"].n_dofs == 38
    for m in models.values():
        assert m.dof_names[:6] == ["root_rx", "root_ry", "root_rz", "root_tx", "root_ty", "root_tz"]
        assert m.dof_names[6:] == m.joint_names and len(set(m.joint_names)) == m.n_joints
    ut = models["upper_torso"]
    arm = ["clav_elev", "clav_prot", "shoulder_flex", "shoulder_abd", "shoulder_rot", "elbow_flex", "forearm_sup"]
    trunk = ["spine_flex", "spine_lat", "spine_rot", "neck_flex", "neck_lat", "neck_rot"]
    assert ut.joint_names == trunk + [f"l_{a}" for a in arm] + [f"r_{a}" for a in arm]


@pytest.mark.parametrize("name", ["upper_torso", "lower_body", "full_body"])
def test_resolutions(name):
    paper = load_model(name, resolution="paper")
    full = load_model(name, resolution="full")
    assert 3000 <= paper.n_vertices <= 4000
    assert full.n_vertices >= paper.n_vertices
    for m in (paper, full):
        m.validate()
        assert m.faces.dtype == np.int32 and m.rest_vertices.dtype == np.float32
        assert np.all(np.bincount(m.vertex_segment, minlength=m.n_segments) > 0)
        assert np.allclose(m.skin_weight.sum(1), 1.0, atol=1e-5)
        assert np.all(m.skin_index[m.skin_weight == 0] == 0)
    # the cut models have an open rim, the full body is closed (every edge in two faces)
    assert paper.face_open.any() == (name != "full_body")
    for m in (paper, full):
        F = m.faces.astype(np.int64)
        e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        counts = np.unique(e[:, 0] * m.n_vertices + e[:, 1], return_counts=True)[1]
        assert np.all(counts <= 2)
        assert np.all(counts == 2) == (name == "full_body")


def test_axes_limits_and_groups(models):
    for m in models.values():
        assert np.allclose(np.linalg.norm(m.joint_axis, axis=1), 1.0, atol=1e-6)
        for g in m.groups:
            a1, a2, a3 = m.joint_axis[g : g + 3].astype(np.float64)
            assert np.allclose(np.cross(a1, a2), a3, atol=1e-6)
            assert np.all(m.joint_group[g : g + 3] == g)
            assert np.all(m.joint_point[g] == m.joint_point[g : g + 3])
            assert list(m.joint_parent[g + 1 : g + 3]) == [g, g + 1]
        # anatomical elbow / knee flexion 0 .. 150 deg
        for j, n in enumerate(m.joint_names):
            if n.endswith(("elbow_flex", "knee_flex")):
                anat = m.joint_limits[j] + m.joint_rest_angle[j]
                assert np.allclose(anat, [0.0, 150 * DEG], atol=1e-5)
    assert len(models["upper_torso"].groups) == 4  # spine, neck, two shoulders
    assert len(models["lower_body"].groups) == 2
    assert len(models["full_body"].groups) == 6


def test_chain_tables(models):
    for m in models.values():
        for s, j in enumerate(m.segment_joint):
            row = [int(k) for k in m.chain[s] if k >= 0]
            expect, k = [], int(j)
            while k >= 0:
                expect.append(k)
                k = int(m.joint_parent[k])
            assert row == expect[::-1]


@pytest.mark.skipif(not (MAKEHUMAN / "default.mhskel").is_file(), reason="MakeHuman source data not present")
def test_rest_pose_reproduces_makehuman_centroids(models):
    verts = []
    with open(MAKEHUMAN / "base.obj") as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
    V = np.asarray(verts)
    skel = json.loads((MAKEHUMAN / "default.mhskel").read_text())
    for m in models.values():
        P = 0.1 * np.stack([V[:, 0], -V[:, 2], V[:, 1]], axis=1) + m.source_offset
        posed = pose(m, np.eye(4), np.zeros(m.n_joints))
        for name, c in centres_dict(m, posed).items():
            ref = P[skel["joints"][CENTRE_SOURCE[name]]].mean(0)
            assert np.abs(c - ref).max() < REST_TOL, name
        assert np.abs(posed.vertices - m.rest_vertices).max() < REST_TOL
    # frame: feet on the floor, pelvis above the origin, subject's left (.L) on +X
    fb = models["full_body"]
    c = dict(zip(fb.centre_names, fb.centre_rest))
    assert abs(fb.rest_vertices[:, 2].min()) < 1e-3
    assert np.allclose(c["pelvis"][:2], 0.0, atol=1e-6)
    assert c["l_shoulder"][0] > 0 > c["r_shoulder"][0]


@pytest.mark.parametrize("skinning", ["rigid", "blend"])
def test_one_joint_moves_only_descendants(models, rng, skinning):
    for m in models.values():
        m = m.with_skinning(skinning)
        M, theta = random_pose(m, rng)
        base = pose(m, M, theta)
        j = int(rng.integers(m.n_joints))
        moved = theta.copy()
        moved[j] += 0.2 if moved[j] + 0.2 < m.joint_limits[j, 1] else -0.2
        new = pose(m, M, moved)
        desc_joint = m.descendants(j)
        desc_seg = np.array([sj >= 0 and desc_joint[sj] for sj in m.segment_joint])
        idx, w = m.effective_skin()
        touched = np.any((w > 0) & desc_seg[idx], axis=1)
        # morphs steered by this joint also move their (non-descendant) vertices
        steered = np.zeros(m.n_vertices, bool)
        for mo in m.morphs:
            if mo.dof == j:
                steered |= np.any(mo.vertex_offset != 0, axis=1)
        still = ~touched & ~steered
        d = np.linalg.norm(new.vertices - base.vertices, axis=1)
        assert np.all(d[still] < EXACT), m.joint_names[j]
        assert d[touched].max() > 1e-3, m.joint_names[j]
        if skinning == "rigid":
            assert np.array_equal(touched, desc_seg[m.vertex_segment])


def test_batched_pose_matches_single(models, rng):
    m = models["upper_torso"]
    poses = [random_pose(m, rng) for _ in range(3)]
    batch = pose(m, np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses]))
    for b, (M, th) in enumerate(poses):
        one = pose(m, M, th)
        assert np.abs(batch.vertices[b] - one.vertices).max() < EXACT
        assert np.abs(batch.centres[b] - one.centres).max() < EXACT


def _move(model, name, angle):
    theta = np.zeros(model.n_joints)
    theta[model.joint_index(name)] = angle
    return dict(zip(model.centre_names, pose(model, np.eye(4), theta).centres))


def test_sign_conventions(models):
    """Positive angles: flexion forward / bending, abduction away from the body, left for the trunk."""
    ut, lb, fb = models["upper_torso"], models["lower_body"], models["full_body"]
    rest = dict(zip(fb.centre_names, fb.centre_rest.astype(np.float64)))
    a = 0.3
    for p, sx in (("l", 1.0), ("r", -1.0)):
        c = _move(ut, f"{p}_shoulder_flex", a)
        assert c[f"{p}_elbow"][1] < rest[f"{p}_elbow"][1] - 0.02  # elbow forward (-Y)
        c = _move(ut, f"{p}_shoulder_abd", a)
        assert c[f"{p}_elbow"][2] > rest[f"{p}_elbow"][2] + 0.02  # elbow up
        c = _move(ut, f"{p}_elbow_flex", a)
        d0 = np.linalg.norm(rest[f"{p}_wrist"] - rest[f"{p}_shoulder"])
        assert np.linalg.norm(c[f"{p}_wrist"] - c[f"{p}_shoulder"]) < d0 - 0.01  # arm bends
        c = _move(ut, f"{p}_clav_elev", a)
        assert c[f"{p}_shoulder"][2] > rest[f"{p}_shoulder"][2] + 0.02
        c = _move(ut, f"{p}_clav_prot", a)
        assert c[f"{p}_shoulder"][1] < rest[f"{p}_shoulder"][1] - 0.02
        c = _move(lb, f"{p}_hip_flex", a)
        assert c[f"{p}_knee"][1] < rest[f"{p}_knee"][1] - 0.05  # knee forward
        c = _move(lb, f"{p}_hip_abd", a)
        assert sx * c[f"{p}_knee"][0] > sx * rest[f"{p}_knee"][0] + 0.05  # leg outward
        c = _move(lb, f"{p}_knee_flex", a)
        assert c[f"{p}_ankle"][1] > rest[f"{p}_ankle"][1] + 0.05  # shank backward
    c = _move(ut, "spine_flex", a)
    assert c["neck"][1] < rest["neck"][1] - 0.05
    c = _move(fb, "spine_lat", a)
    assert c["neck"][0] > 0.05  # bends to the subject's left
    c = _move(fb, "neck_flex", a)
    assert c["head"][1] < rest["head"][1] - 0.01


def test_joint_transformation_moves_axes_like_points(models, rng):
    """(4.21): the world axis of a joint is where the preceding rigid motion takes two points of its rest axis."""
    m = models["full_body"]
    M, theta = random_pose(m, rng)
    theta[m.joint_index("l_shoulder_abd")] = 0.0  # migration morph off: rest points apply
    theta[m.joint_index("r_shoulder_abd")] = 0.0
    P = pose(m, M, theta)
    for j in range(m.n_joints):
        q = m.joint_point[j].astype(np.float64)
        a = m.joint_axis[j].astype(np.float64)
        p1, p2 = transform_points(P.T_pre[j], q), transform_points(P.T_pre[j], q + a)
        assert np.abs(P.points[j] - p1).max() < 1e-10
        assert np.abs(P.axes[j] - (p2 - p1)).max() < 1e-10
        xi = m.joint_twists[j]
        xi_w = transform_twist(P.T_pre[j], xi)
        assert np.abs(xi_w[:3] - P.axes[j]).max() < 1e-10
        assert np.abs(xi_w[3:] + np.cross(P.axes[j], P.points[j])).max() < 1e-10
        # exp(t xi') T_pre == T_pre exp(t xi) == T_post
        assert np.abs(exp_twist(xi_w, theta[j]) @ P.T_pre[j] - P.T_post[j]).max() < 1e-10


# ---------------------------------------------------------------- morphs


@pytest.mark.parametrize("weighting", ["linear", "sqrt", "square"])
def test_interpolate_surfaces_endpoints_exact(rng, weighting):
    F1, F2 = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    assert np.array_equal(interpolate_surfaces(F1, F2, 0.0, weighting), F1)
    assert np.array_equal(interpolate_surfaces(F1, F2, 1.0, weighting), F2)
    w = {"linear": 0.25, "sqrt": 0.5, "square": 0.0625}[weighting]
    assert np.allclose(interpolate_surfaces(F1, F2, 0.25, weighting), F1 + w * (F2 - F1))
    both = interpolate_surfaces(F1, F2, np.array([0.0, 1.0]), weighting)
    assert np.array_equal(both[0], F1) and np.array_equal(both[1], F2)
    with pytest.raises(ModelError):
        interpolate_surfaces(F1, F2[:10], 0.5, weighting)


def test_rbf_decays_with_distance(rng):
    c = rng.normal(size=3)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    r = rbf_weights(c + np.linspace(0, 0.3, 30)[:, None] * d, c, (0.05, 0.05, 0.05))
    assert r[0] == 1.0 and np.all(np.diff(r) < 0)


def test_model_rbf_morphs_local_and_steered(models, rng):
    m = models["upper_torso"]
    rbf = [mo for mo in m.morphs if mo.name.endswith(("bulge", "front"))]
    assert len(rbf) == 4
    for mo in rbf:
        mag = np.linalg.norm(mo.vertex_offset, axis=1)
        centre = m.rest_vertices[np.argmax(mag)].astype(np.float64)
        dist = np.linalg.norm(m.rest_vertices - centre, axis=1)
        # influence falls off with distance from the centre and is local
        near, far = mag[dist < 0.03], mag[dist > 0.15]
        assert near.min() > far.max() and far.max() == 0.0
        assert np.corrcoef(dist[mag > 0], mag[mag > 0])[0, 1] < -0.5
        # zero steering angle: no morph
        M, theta = random_pose(m, rng)
        theta[mo.dof] = 0.0
        without = dataclasses.replace(m, morphs=[x for x in m.morphs if x is not mo])
        assert np.abs(pose(m, M, theta).vertices - pose(without, M, theta).vertices).max() < EXACT
        # full steering angle: rigid skinning moves each node by exactly its (rotated) offset
        theta[mo.dof] = mo.angle_range[1]
        rigid, without = m.with_skinning("rigid"), without.with_skinning("rigid")
        d = np.linalg.norm(pose(rigid, M, theta).vertices - pose(without, M, theta).vertices, axis=1)
        assert np.abs(d - mag).max() < 1e-6


def test_shoulder_migration_follows_neck_distance(models):
    m = models["upper_torso"]
    rest = dict(zip(m.centre_names, m.centre_rest.astype(np.float64)))
    d0 = np.linalg.norm(rest["l_shoulder"] - rest["neck"])
    assert 0.17 < d0 < 0.19  # arms down (DESIGN: 0.18 m)
    c = _move(m, "l_shoulder_abd", 90 * DEG)
    d1 = np.linalg.norm(c["l_shoulder"] - c["neck"])
    assert 0.21 < d1 < 0.22  # arm raised (DESIGN: 0.215 m)
    amounts = morph_amounts(m, np.zeros(m.n_joints))
    assert np.all(amounts == 0.0)


# ---------------------------------------------------------------- update step


def _group(m, name):
    g = m.joint_index(name)
    return g, m.joint_axis[g : g + 3].astype(np.float64)


@pytest.mark.parametrize("abd_deg", [30.0, 90.0, 89.9, 90.2])
def test_group_update_recovers_rotation(models, rng, abd_deg):
    m = models["upper_torso"]
    g, axes = _group(m, "l_shoulder_flex")
    M, theta = random_pose(m, rng, margin=0.3)
    # 90 deg abduction is the gimbal lock of the angle triple; keep flexion and axial
    # rotation mid-range so an exact decomposition fits inside the limits
    theta[g : g + 3] = [rng.uniform(0.3, 1.2), abd_deg * DEG, rng.uniform(-0.2, 0.2)]
    omega = rng.normal(scale=0.05, size=3)
    target = exp_so3(axes.T @ omega) @ group_rotation(axes, theta[g : g + 3])
    delta = np.zeros(m.n_dofs)
    delta[6 + g : 6 + g + 3] = omega
    M_new, th_new = apply_update(m, M, theta, delta)
    assert np.abs(M_new - M).max() < EXACT
    assert np.abs(group_rotation(axes, th_new[g : g + 3]) - target).max() < AXES_TOL
    others = np.ones(m.n_joints, bool)
    others[g : g + 3] = False
    assert np.array_equal(th_new[others], theta[others])


def test_group_angles_round_trip(models, rng):
    m = models["lower_body"]
    g, axes = _group(m, "r_hip_flex")
    for _ in range(20):
        ang = rng.uniform(-1.2, 1.2, size=3)
        back = group_angles(axes, group_rotation(axes, ang), previous=ang + rng.normal(scale=0.1, size=3))
        assert np.allclose(back, ang, atol=1e-9)


def test_group_update_matches_solver_axes(models, rng):
    """A small group step moves vertices by omega'_k x (X - q') with the solver axes."""
    # without morphs: the shoulder migration would add the motion of the joint point
    m = dataclasses.replace(models["upper_torso"].with_skinning("rigid"), morphs=[])
    g, _ = _group(m, "r_shoulder_flex")
    M, theta = random_pose(m, rng, margin=0.3)
    P = pose(m, M, theta)
    eps = 1e-6
    for k in range(3):
        delta = np.zeros(m.n_dofs)
        delta[6 + g + k] = eps
        _, th = apply_update(m, M, theta, delta)
        dX = (pose(m, M, th).vertices - P.vertices) / eps
        pred = np.cross(P.solver_axes[g + k], P.vertices - P.points[g + k])
        desc = m.descendants(g)
        arm = np.array([sj >= 0 and desc[sj] for sj in m.segment_joint])[m.vertex_segment]
        assert np.abs(dX[arm] - pred[arm]).max() < 1e-4
        assert np.abs(dX[~arm]).max() < 1e-9


def test_root_update_is_world_twist(models, rng):
    m = models["lower_body"]
    M, theta = random_pose(m, rng)
    xi = rng.normal(scale=0.1, size=6)
    M_new, th = apply_update(m, M, theta, np.r_[xi, np.zeros(m.n_joints)])
    assert np.abs(M_new - exp_twist(xi) @ M).max() < EXACT
    assert np.allclose(th, theta)


def test_limits_clamp(models):
    m = models["upper_torso"]
    theta = np.zeros(m.n_joints)
    _, th = apply_update(m, np.eye(4), theta, np.r_[np.zeros(6), np.full(m.n_joints, 10.0)])
    singles = [j for j in range(m.n_joints) if m.joint_group[j] == j and j not in m.groups]
    assert np.allclose(th[singles], m.joint_limits[singles, 1])
    _, th = apply_update(m, np.eye(4), theta, np.r_[np.zeros(6), np.full(m.n_joints, -10.0)])
    assert np.allclose(th[singles], m.joint_limits[singles, 0])
    assert np.all(th >= m.joint_limits[:, 0] - 1e-6) and np.all(th <= m.joint_limits[:, 1] + 1e-6)


# ---------------------------------------------------------------- files and bad input


def test_unknown_model_lists_available():
    with pytest.raises(ModelError, match="upper_torso.*lower_body.*full_body"):
        load_model("upper_torsoo")
    with pytest.raises(ModelError, match="resolution"):
        load_model("upper_torso", resolution="high")
    with pytest.raises(ModelError, match="skinning"):
        load_model("upper_torso", skinning="dual")


def test_save_load_round_trip(models, tmp_path):
    m = models["upper_torso"].with_skinning("rigid")
    path = tmp_path / "m.npz"
    m.save(path)
    back = load_model(str(path), skinning="rigid")
    assert back.joint_names == m.joint_names and back.segment_names == m.segment_names
    assert back.skinning == "rigid" and len(back.morphs) == len(m.morphs)
    th = np.full(m.n_joints, 0.2)
    assert np.abs(pose(back, np.eye(4), th).vertices - pose(m, np.eye(4), th).vertices).max() == 0.0


def test_corrupt_model_file(tmp_path, models):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"this is not a zip archive")
    with pytest.raises(ModelError, match="corrupt"):
        load_model(str(bad))
    partial = tmp_path / "partial.npz"
    arrays = models["lower_body"].to_arrays()
    del arrays["joint_axis"]
    np.savez(partial, **arrays)
    with pytest.raises(ModelError, match="joint_axis"):
        load_model(str(partial))
    with pytest.raises(ModelError, match="does not exist"):
        load_model(str(tmp_path / "missing.npz"))


def test_nan_pose_raises(models):
    m = models["upper_torso"]
    M = np.eye(4)
    theta = np.zeros(m.n_joints)
    theta[m.joint_names.index("l_shoulder_flex")] = np.nan
    with pytest.raises(PoseError, match="l_shoulder_flex"):
        pose(m, M, theta)
    M_bad = np.eye(4)
    M_bad[0, 3] = np.nan
    with pytest.raises(PoseError, match="M"):
        pose(m, M_bad, np.zeros(m.n_joints))
    with pytest.raises(PoseError):
        apply_update(m, M, np.zeros(m.n_joints), np.full(m.n_dofs, np.nan))
    with pytest.raises(PoseError, match=f"{m.n_joints} joint angles"):
        pose(m, M, np.zeros(4))
