"""Name mapping, BVH -> centres, inverse kinematics and retargeting onto the built-in models."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from _paths import SHARED_DATA

from mocap.geometry import exp_twist
from mocap.io.bvh import read_bvh, write_bvh
from mocap.model import apply_update, load_model, pose
from mocap.model.ik import (Guide, IKError, _Problem, _skeleton, fit_joint_centres, reshape_model, rigid_align,
                            segment_frames)
from mocap.model.retarget import (
    STANDARD_CENTRES,
    RetargetError,
    bvh_to_centres,
    map_joint_names,
    poses_to_bvh,
    retarget_bvh,
)

BUNDLED = Path(__file__).resolve().parents[1] / "mocap" / "data" / "cmu_14_14_jumping_jacks.bvh"
SHARED = SHARED_DATA / "bvh"
SHARED_FILES = sorted(SHARED.glob("*.bvh")) if SHARED.is_dir() else []
TEST_SECONDS = 1.5  # of each shared file, at 30 fps: enough motion, a few seconds of CPU

# finite differences of a float64 pose with a 1e-6 step: truncation ~1e-6 of the column
_FD_TOL = 1e-5
# a consistent target set is fitted to solver precision, limited by the 1e-6 m^2/rad^2 prior
_FIT_TOL_MM = 0.05
# centres of the fitted model vs. the retargeted targets: BVH shoulders and neck are not
# where the model's clavicle chain can put them (measured 5-20 mm); limbs and hips < 5 mm
_FOLLOW_MM = 20.0
_FLOOR_M = 0.05  # the bound on ankle height change while standing


@pytest.fixture(scope="module")
def full_body():
    return load_model("full_body")


def test_schemes_detected_and_units():
    src = bvh_to_centres(BUNDLED)
    assert src.scheme == "cmu_asf" and src.unit == "cmu_asf" and src.up_axis == "+Y"
    assert src.names[:16] == list(STANDARD_CENTRES)
    P = src.positions
    head, ankle = P[:, src.index("head")], P[:, src.index("l_ankle")]
    # a standing adult in metres, Z up, floor at 0
    assert 1.2 < np.median(head[:, 2]) < 1.9
    assert 0.0 < np.median(ankle[:, 2]) < 0.15
    # subject's left is "Left": l_hip - r_hip, forward (toes) and up form a right-handed frame
    left = P[0, src.index("l_hip")] - P[0, src.index("r_hip")]
    fwd = P[0, src.index("l_toe_end")] - P[0, src.index("l_ankle")]
    assert np.cross(fwd, left)[2] > 0


@pytest.mark.skipif(not SHARED_FILES, reason="shared BVH data not present")
def test_motionbuilder_scheme():
    src = bvh_to_centres(SHARED / "cmu_1006_wave_hello_1.bvh", fps=30)
    assert src.scheme == "motionbuilder" and src.unit == "inch" and src.up_axis == "+Z"
    # MotionBuilder's LeftShoulder is the clavicle: the shoulder centre is LeftArm
    motion = read_bvh(SHARED / "cmu_1006_wave_hello_1.bvh")
    _, mapping = map_joint_names(motion)
    assert motion.joint_names[mapping["l_shoulder"]] == "LeftArm"
    assert src.fps == 30.0 and abs(len(src.frames) - motion.n_frames * motion.frame_time * 30) <= 1


def test_unmappable_names_are_listed(tmp_path):
    text = BUNDLED.read_text().replace("LeftElbow", "ElbowOfTheLeftArm").replace("RightKnee", "KneeR")
    path = tmp_path / "renamed.bvh"
    path.write_text(text)
    with pytest.raises(RetargetError) as info:
        bvh_to_centres(path)
    msg = str(info.value)
    assert "l_elbow" in msg and "r_knee" in msg and "'LeftElbow'" in msg
    assert "ElbowOfTheLeftArm" in msg and "KneeR" in msg and "renamed.bvh" in msg


def test_resampling_picks_nearest_frames():
    src = bvh_to_centres(BUNDLED, fps=30.0)
    motion = read_bvh(BUNDLED)
    times = np.arange(len(src.frames)) / 30.0
    assert np.all(np.abs(src.frames * motion.frame_time - times) <= 0.5 * motion.frame_time + 1e-12)
    full = bvh_to_centres(BUNDLED)
    # the floor is estimated from the frames used: compare with it added back
    lift = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(src.positions + src.floor_offset_m * lift,
                               full.positions[src.frames] + full.floor_offset_m * lift, atol=1e-12)


# ---------------------------------------------------------------------- inverse kinematics
def _random_pose(model, rng, spread=0.5):
    lo, hi = model.joint_limits[:, 0].astype(float), model.joint_limits[:, 1].astype(float)
    mid = 0.5 * (lo + hi)
    th = np.clip(mid + spread * (rng.uniform(lo, hi) - mid), lo, hi)
    th = 0.5 * th  # toward the rest pose (inside every limit range, which all contain 0)
    M = exp_twist(np.concatenate([rng.normal(scale=0.3, size=3), rng.normal(scale=0.3, size=3)]))
    return M, th


def test_jacobian_matches_finite_differences(full_body, rng):
    # the joint-migration morphs move joint points with their steering angle, a term the
    # Jacobian leaves out (the fit evaluates the exact cost): compare without morphs
    skel = dataclasses.replace(_skeleton(full_body), morphs=[])
    guides = [Guide("l_thumb", full_body.segment_index("l_hand"), (0.47, -0.25, 1.0))]
    names = list(full_body.centre_names) + ["l_thumb"]
    problem = _Problem(skel, names, guides)
    M, th = _random_pose(full_body, rng)
    posed = pose(skel, M, th)
    X = problem.points(posed)
    J = problem.jacobian(posed, X)
    eps = 1e-6
    for d in range(full_body.n_dofs):
        delta = np.zeros(full_body.n_dofs)
        delta[d] = eps
        M2, th2 = apply_update(skel, M, th, delta)  # interior pose: no clamp
        fd = (problem.points(pose(skel, M2, th2)) - X) / eps
        np.testing.assert_allclose(fd, J[:, :, d], atol=_FD_TOL, err_msg=full_body.dof_names[d])


def test_fit_recovers_model_generated_centres(full_body, rng):
    # targets made by the model itself: the fit reaches them from the rest pose
    M, th = _random_pose(full_body, rng, spread=0.3)
    names = list(full_body.centre_names)
    target = pose(full_body, M, th).centres
    fit = fit_joint_centres(full_body, names, target[None])
    assert fit.residual_mm[0] < _FIT_TOL_MM
    np.testing.assert_allclose(fit.centres[0], target, atol=_FIT_TOL_MM / 1000)
    lo, hi = full_body.joint_limits[:, 0], full_body.joint_limits[:, 1]
    assert np.all(fit.theta >= lo - 1e-9) and np.all(fit.theta <= hi + 1e-9)


def test_joint_limits_hold_and_unseen_twist_stays(full_body):
    # elbow targets beyond straight: the elbow stops at its limit; the forearm twist,
    # which no centre sees, keeps its starting value through a sequence
    names = list(full_body.centre_names)
    th0 = np.zeros(full_body.n_joints)
    k_twist = full_body.joint_index("l_forearm_sup")
    th0[k_twist] = 0.3
    rest = pose(full_body, np.eye(4), th0).centres
    targets = np.repeat(rest[None], 4, axis=0)
    e, w, s = (full_body.centre_names.index(n) for n in ("l_elbow", "l_wrist", "l_shoulder"))
    upper = rest[e] - rest[s]
    straight = rest[e] + upper / np.linalg.norm(upper) * np.linalg.norm(rest[w] - rest[e])
    for f in range(1, 4):
        targets[f, w] = rest[w] + f / 3 * (straight - rest[w]) * 1.5  # past straight
    fit = fit_joint_centres(full_body, names, targets, init=(np.eye(4), th0))
    k = full_body.joint_index("l_elbow_flex")
    assert np.all(fit.theta[:, k] >= full_body.joint_limits[k, 0] - 1e-9)
    assert fit.theta[-1, k] == pytest.approx(float(full_body.joint_limits[k, 0]), abs=1e-6)
    np.testing.assert_allclose(fit.theta[:, k_twist], 0.3, atol=1e-3)


def test_scale_fit(full_body, rng):
    M, th = _random_pose(full_body, rng, spread=0.2)
    target = 1.08 * pose(full_body, np.eye(4), th).centres @ M[:3, :3].T + M[:3, 3]
    fit = fit_joint_centres(full_body, list(full_body.centre_names), target[None], scale=True)
    assert fit.scale == pytest.approx(1.08, rel=0.02)
    assert fit.residual_mm[0] < 5.0


def test_scale_fit_ignores_one_centre_defined_differently(full_body, rng):
    """Another system's hip centres 30 % wider apart than the model's leave the scale alone;
    centres in millimetres (a scale of 1000) warn and keep the model's size."""
    M, th = _random_pose(full_body, rng, spread=0.2)
    target = 0.93 * pose(full_body, np.eye(4), th).centres @ M[:3, :3].T + M[:3, 3]
    names = list(full_body.centre_names)
    li, ri = names.index("l_hip"), names.index("r_hip")
    mid = 0.5 * (target[li] + target[ri])
    target[li], target[ri] = mid + 1.3 * (target[li] - mid), mid + 1.3 * (target[ri] - mid)
    assert fit_joint_centres(full_body, names, target[None], scale=True).scale == pytest.approx(0.93, rel=0.01)
    with pytest.warns(UserWarning, match="implausible"):
        assert fit_joint_centres(full_body, names, 1000 * target[None], scale=True, max_iter=1,
                                 first_max_iter=1).scale == 1.0


def _centre(model, name):
    return np.asarray(model.centre_rest[model.centre_names.index(name)], np.float64)


def test_reshape_model_lengths_and_girth(full_body, rng):
    same = reshape_model(full_body)
    np.testing.assert_allclose(same.rest_vertices, full_body.rest_vertices, atol=1e-6)
    np.testing.assert_allclose(same.joint_point, full_body.joint_point, atol=1e-6)
    parent, base, axis = segment_frames(full_body)
    seg = full_body.segment_names
    assert seg[parent[seg.index("l_hand")]] == "l_forearm" and seg[parent[seg.index("l_foot")]] == "l_shank"
    # the forearm's supination joint sits at the elbow: the hand's base is the wrist
    np.testing.assert_allclose(base[seg.index("l_hand")], _centre(full_body, "l_wrist"), atol=1e-6)

    out = reshape_model(full_body, lengths={"l_forearm": 1.1, "r_thigh": 0.9}, girth={"torso": 1.2})
    for (a, b), f in ((("l_elbow", "l_wrist"), 1.1), (("r_hip", "r_knee"), 0.9), (("r_elbow", "r_wrist"), 1.0),
                      (("l_knee", "l_ankle"), 1.0)):
        ratio = np.linalg.norm(_centre(out, a) - _centre(out, b)) / np.linalg.norm(_centre(full_body, a) - _centre(full_body, b))
        assert ratio == pytest.approx(f, abs=1e-5), (a, b)
    # the hand moved with the longer forearm, rigidly
    hand = full_body.vertex_segment == seg.index("l_hand")
    shift = out.rest_vertices[hand] - full_body.rest_vertices[hand]
    np.testing.assert_allclose(shift, shift.mean(axis=0) + 0 * shift, atol=2e-3)
    # the chest is wider, its joint centres stay on the axis; the lowest vertex keeps its height
    t = full_body.vertex_segment == seg.index("torso")
    assert np.ptp(out.rest_vertices[t, 0]) > 1.1 * np.ptp(full_body.rest_vertices[t, 0])
    assert out.rest_vertices[:, 2].min() == pytest.approx(float(full_body.rest_vertices[:, 2].min()), abs=1e-6)
    # posed, the bones keep their new lengths (the joints stay connected)
    M, th = _random_pose(full_body, rng, spread=0.4)
    posed, rest = pose(out, M, th), pose(full_body, M, th)
    names = list(full_body.centre_names)
    d = lambda p, a, b: np.linalg.norm(p.centres[names.index(a)] - p.centres[names.index(b)])  # noqa: E731
    assert d(posed, "l_elbow", "l_wrist") == pytest.approx(1.1 * d(rest, "l_elbow", "l_wrist"), rel=1e-4)
    assert np.all(np.isfinite(posed.vertices))
    with pytest.raises(IKError, match="not a segment"):
        reshape_model(full_body, girth={"tail": 1.1})
    with pytest.raises(IKError, match="finite"):
        reshape_model(full_body, lengths={"l_forearm": float("nan")})


def test_rigid_align(rng):
    X = rng.normal(size=(10, 3))
    M = exp_twist(rng.normal(size=6))
    Y = X @ M[:3, :3].T + M[:3, 3]
    np.testing.assert_allclose(rigid_align(X, Y), M, atol=1e-9)


def test_ik_bad_input(full_body):
    with pytest.raises(IKError, match="neither a centre"):
        fit_joint_centres(full_body, ["l_elbow", "nose"], np.zeros((1, 2, 3)))
    with pytest.raises(IKError, match=r"\(F, 2, 3\)"):
        fit_joint_centres(full_body, ["l_elbow", "l_wrist"], np.zeros((1, 3, 3)))


# ---------------------------------------------------------------------- retargeting
def _flexion_deg(a, b, c):
    """180 deg minus the angle at b between b->a and b->c (DESIGN section 6)."""
    u, v = a - b, c - b
    cos = np.sum(u * v, -1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
    return 180.0 - np.degrees(np.arccos(np.clip(cos, -1, 1)))


_MAX_FLEX_DEG = 150.0  # elbow and knee limits of the built-in models (anatomical)


def _check_retarget(model, path, frames):
    r = retarget_bvh(model, path, frames=frames)
    lo, hi = model.joint_limits[:, 0], model.joint_limits[:, 1]
    for name in ("l_elbow_flex", "r_elbow_flex", "l_knee_flex", "r_knee_flex"):
        if name in model.joint_names:
            k = model.joint_index(name)
            assert np.all((r.theta[:, k] >= lo[k] - 1e-9) & (r.theta[:, k] <= hi[k] + 1e-9)), name
    for a, b, c in (("l_shoulder", "l_elbow", "l_wrist"), ("r_shoulder", "r_elbow", "r_wrist"),
                    ("l_hip", "l_knee", "l_ankle"), ("r_hip", "r_knee", "r_ankle")):
        if c in r.names:
            flex = _flexion_deg(r.centre(a), r.centre(b), r.centre(c))
            assert np.all(flex <= _MAX_FLEX_DEG), (b, flex.max())
    assert np.all(np.isfinite(r.centres))
    assert np.nanmean(r.mean_distance_mm) < _FOLLOW_MM
    if "l_ankle" in model.centre_names:
        la, ra = model.centre_names.index("l_ankle"), model.centre_names.index("r_ankle")
        rest_z = 0.5 * (model.centre_rest[la, 2] + model.centre_rest[ra, 2])
        # standing: the lower target ankle (the support) is within 2 cm of standing height
        support = np.minimum(r.target_centres[:, la, 2], r.target_centres[:, ra, 2])
        standing = support < rest_z + 0.02
        fitted = np.minimum(r.centres[:, la, 2], r.centres[:, ra, 2])
        assert np.all(np.abs(fitted[standing] - rest_z) < _FLOOR_M)
    return r


@pytest.mark.skipif(not SHARED_FILES, reason="shared BVH data not present")
@pytest.mark.parametrize("path", SHARED_FILES, ids=lambda p: p.name)
def test_shared_files_retarget_full_body(full_body, path):
    motion = read_bvh(path)
    n = int(round(TEST_SECONDS / motion.frame_time))
    _check_retarget(full_body, motion, slice(0, n))


@pytest.mark.parametrize("name", ["upper_torso", "lower_body"])
def test_bundled_file_retargets_partial_models(name):
    model = load_model(name)
    r = _check_retarget(model, BUNDLED, slice(0, 120))
    assert r.theta.shape == (len(r.M), model.n_joints)
    assert r.names == list(model.centre_names)


def test_retarget_bad_guides(full_body):
    with pytest.raises(RetargetError, match="unknown guide"):
        retarget_bvh(full_body, BUNDLED, frames=slice(0, 5), guides=("nose",))


def test_poses_written_as_bvh_follow_the_model(full_body, tmp_path):
    # one BVH joint per segment at its pivot: read back, the joints sit on the model's
    # joint centres (no migration morph, which the BVH skeleton cannot represent)
    plain = dataclasses.replace(full_body, morphs=[])
    r = retarget_bvh(plain, BUNDLED, frames=slice(0, 40))
    motion = poses_to_bvh(plain, r.M, r.theta, fps=r.fps, units="m", up="Z")
    write_bvh(tmp_path / "out.bvh", motion, precision=None)
    back = read_bvh(tmp_path / "out.bvh")
    assert back.joint_names[0] == "pelvis" and back.n_frames == len(r.M)
    P = back.world_positions()
    centres = pose(plain, r.M, r.theta).centres
    for segment, centre in (("l_forearm", "l_elbow"), ("r_upperarm", "r_shoulder"), ("l_shank", "l_knee"),
                            ("r_foot", "r_ankle"), ("head", "neck")):
        np.testing.assert_allclose(P[:, back.joint_names.index(segment)],
                                   centres[:, plain.centre_names.index(centre)], atol=1e-9, err_msg=segment)
    # the usual BVH frame: centimetres, Y up
    cm = poses_to_bvh(plain, r.M, r.theta, fps=r.fps)
    np.testing.assert_allclose(cm.world_positions()[..., 1], 100 * P[..., 2], atol=1e-6)
