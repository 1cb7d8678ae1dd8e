"""Warp posing (kernels/kinematics.py via mocap.model.Poser) against the NumPy reference."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from mocap.geometry import exp_twist
from mocap.model import Poser, PoseError, load_model, pose

POSE_TOL = 1e-5  # metres: float32 chains of up to ~9 rigid motions on positions ~1 m
AXIS_TOL = 1e-5  # float32 rotation products


def random_poses(model, rng, B):
    lo, hi = model.joint_limits.T.astype(np.float64)
    theta = rng.uniform(lo, hi, size=(B, model.n_joints))
    M = exp_twist(np.concatenate([rng.normal(scale=0.5, size=(B, 3)), rng.normal(scale=0.5, size=(B, 3))], axis=1))
    return M, theta


@pytest.mark.parametrize("name", ["upper_torso", "lower_body", "full_body"])
@pytest.mark.parametrize("skinning", ["blend", "rigid"])
def test_warp_matches_numpy(device, rng, name, skinning):
    model = load_model(name, skinning=skinning)
    M, theta = random_poses(model, rng, B=3)
    ref = pose(model, M, theta)
    out = Poser(model, device).pose(M, theta).numpy()
    assert out["vertices"].shape == (3, model.n_vertices, 3)
    assert np.abs(out["vertices"] - ref.vertices).max() < POSE_TOL
    assert np.abs(out["centres"] - ref.centres).max() < POSE_TOL
    assert np.abs(out["R_post"] - ref.T_post[..., :3, :3]).max() < AXIS_TOL
    assert np.abs(out["t_post"] - ref.T_post[..., :3, 3]).max() < POSE_TOL
    assert np.abs(out["axes"] - ref.axes).max() < AXIS_TOL
    assert np.abs(out["points"] - ref.points).max() < POSE_TOL
    assert np.abs(out["solver_axes"] - ref.solver_axes).max() < AXIS_TOL


def test_rest_pose_and_morphs_on_device(device):
    model = load_model("upper_torso", resolution="full")
    poser = Poser(model, device)
    out = poser.pose(np.eye(4), np.zeros(model.n_joints)).numpy()
    assert np.abs(out["vertices"][0] - model.rest_vertices).max() < POSE_TOL
    assert np.abs(out["centres"][0] - model.centre_rest).max() < POSE_TOL
    # both shoulders raised: every morph at full amount
    theta = np.zeros(model.n_joints)
    for mo in model.morphs:
        theta[mo.dof] = mo.angle_range[1]
    ref = pose(model, np.eye(4), theta)
    assert np.all(ref.morph_amounts == 1.0)
    out = poser.pose(np.eye(4), theta).numpy()
    assert np.abs(out["vertices"][0] - ref.vertices).max() < POSE_TOL
    assert np.abs(out["centres"][0] - ref.centres).max() < POSE_TOL


def test_pose_device_into_preallocated(device, rng):
    model = load_model("lower_body")
    B = 4
    M, theta = random_poses(model, rng, B)
    poser = Poser(model, device, batch=B)
    M_R = wp.array(M[:, :3, :3].astype(np.float32), dtype=wp.mat33, device=device)
    M_t = wp.array(M[:, :3, 3].astype(np.float32), dtype=wp.vec3, device=device)
    th = wp.array(theta.astype(np.float32), dtype=wp.float32, device=device)
    buffers = poser.out
    out = poser.pose_device(M_R, M_t, th)
    assert out is buffers  # no reallocation for the same batch
    ref = pose(model, M, theta)
    assert np.abs(out.vertices.numpy() - ref.vertices).max() < POSE_TOL
    assert np.abs(out.centres.numpy() - ref.centres).max() < POSE_TOL


def test_poser_bad_input(device):
    model = load_model("lower_body")
    poser = Poser(model, device)
    theta = np.zeros(model.n_joints)
    theta[0] = np.nan
    with pytest.raises(PoseError, match="NaN"):
        poser.pose(np.eye(4), theta)
    with pytest.raises(PoseError, match="theta"):
        poser.pose(np.eye(4), np.zeros(3))


@pytest.mark.skipif(not __import__("mocap.kernels.kinematics", fromlist=["x"]).HAS_POSE_ALL,
                    reason="this Warp has no tile_scatter_masked")
@pytest.mark.parametrize("dev", ["cpu", pytest.param("cuda:0", marks=pytest.mark.skipif(
    not wp.is_cuda_available(), reason="no CUDA device"))])
@pytest.mark.parametrize("name", ["upper_torso", "lower_body"])
def test_one_launch_posing_equals_the_four_kernels(rng, name, dev):
    """kinematics.pose_all (CUDA's posing) against the four kernels, bit for bit; on the CPU
    a block has one lane (every shared write and each block's roles in turn)."""
    from mocap.kernels import kinematics as k

    model = load_model(name, skinning="blend")
    B = 3
    M, theta = random_poses(model, rng, B)
    ref = Poser(model, dev)
    ref.fused = False
    want = {key: v.copy() for key, v in ref.pose(M, theta).numpy().items()}
    out = ref.out
    for a in (out.vertices, out.centres, out.R_post, out.t_post, out.axes, out.points, out.solver_axes):
        a.zero_()
    items = model.n_vertices + len(model.centre_names)
    wp.launch_tiled(k.pose_all, dim=(B, -(-items // k.POSE_ITEMS)),
                    inputs=[ref._M_R, ref._M_t, ref._theta, ref.joint_axis, ref.joint_point, ref.joint_chain,
                            ref.joint_group, ref.n_morph, ref.morph_dof, ref.morph_range, ref.morph_weighting,
                            ref.morph_joint_offset, ref.morph_vertex_offset, ref.rest, ref.skin_index,
                            ref.skin_weight, ref.segment_joint, ref.centre_rest, ref.centre_segment,
                            ref.centre_joint],
                    outputs=[out.R_post, out.t_post, out.axes, out.points, out.solver_axes, out.vertices,
                             out.centres], block_dim=k.POSE_BLOCK, device=dev)
    got = out.numpy()
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    if dev != "cpu":
        assert Poser(model, dev).fused  # the tracker's CUDA posing is this launch
