"""Warp posing of a :class:`~mocap.model.body.BodyModel` for a batch of poses.

``Poser(model, device)`` uploads the model once; ``pose(M, theta)`` takes host arrays,
``pose_device(M_R, M_t, theta)`` takes Warp arrays already on the device and writes into
preallocated outputs, so a tracker can pose without host round trips (four launches, one
on CUDA; no synchronisation). Kernels: ``mocap.kernels.kinematics``; NumPy reference:
``mocap.model.body.pose``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from mocap.hostpool import launch
from mocap.kernels import kinematics as _k
from mocap.model.body import MORPH_WEIGHTINGS, BodyModel, PoseError

__all__ = ["Poser", "PosedDevice"]


@dataclass
class PosedDevice:
    """Posed model on the device (Warp arrays, float32)."""

    vertices: wp.array  #: (B, V) vec3, metres, world
    centres: wp.array  #: (B, N) vec3, metres, world (order of model.centre_names)
    R_post: wp.array  #: (B, J) mat33, rotation of T_post (after each joint)
    t_post: wp.array  #: (B, J) vec3, metres, translation of T_post
    axes: wp.array  #: (B, J) vec3, world joint axes R_pre a_j (4.21)
    points: wp.array  #: (B, J) vec3, metres, world joint points T_pre q_j
    solver_axes: wp.array  #: (B, J) vec3, group axes moved by the transform before the group

    def numpy(self) -> dict:
        """Host copies as float64 NumPy arrays (R_post (B, J, 3, 3), the others (B, ., 3))."""
        return {k: getattr(self, k).numpy().astype(np.float64) for k in
                ("vertices", "centres", "R_post", "t_post", "axes", "points", "solver_axes")}


class Poser:
    """Poses ``model`` on ``device`` for batches of poses (one launch per stage; on CUDA one
    launch in all, ``FUSED_CUDA``)."""

    # CUDA: kinematics.pose_all instead of its four kernels (the same values)
    FUSED_CUDA = True

    def __init__(self, model: BodyModel, device: str = "cpu", *, batch: int = 1):
        model.validate()
        self.model = model
        self.device = wp.get_device(device)
        d = self.device
        J = model.n_joints
        self._J = J
        self._V = model.n_vertices
        self._N = len(model.centre_names)
        idx, w = model.effective_skin()
        self.rest = wp.array(model.rest_vertices, dtype=wp.vec3, device=d)  # (V,)
        self.skin_index = wp.array(np.ascontiguousarray(idx, np.int32), dtype=wp.int32, device=d)  # (V, K)
        self.skin_weight = wp.array(np.ascontiguousarray(w, np.float32), dtype=wp.float32, device=d)  # (V, K)
        self.segment_joint = wp.array(model.segment_joint, dtype=wp.int32, device=d)  # (S,)
        self.joint_axis = wp.array(model.joint_axis, dtype=wp.vec3, device=d)  # (J,)
        self.joint_point = wp.array(model.joint_point, dtype=wp.vec3, device=d)  # (J,)
        self.joint_chain = wp.array(model.joint_chains(), dtype=wp.int32, device=d)  # (J, D)
        self.joint_group = wp.array(model.joint_group, dtype=wp.int32, device=d)  # (J,)
        self.centre_rest = wp.array(model.centre_rest.reshape(-1, 3), dtype=wp.vec3, device=d)  # (N,)
        self.centre_segment = wp.array(model.centre_segment, dtype=wp.int32, device=d)  # (N,)
        self.centre_joint = wp.array(model.centre_joint, dtype=wp.int32, device=d)  # (N,)
        nM = len(model.morphs)
        self.n_morph = nM
        # one zero morph slot when there are none keeps every array non-empty
        slots = max(nM, 1)
        dof = np.zeros(slots, np.int32)
        rng = np.tile(np.array([0.0, 1.0], np.float32), (slots, 1))
        kind = np.zeros(slots, np.int32)
        voff = np.zeros((slots, self._V, 3), np.float32)
        joff = np.zeros((slots, J, 3), np.float32)
        for i, m in enumerate(model.morphs):
            dof[i], rng[i], kind[i] = m.dof, m.angle_range, MORPH_WEIGHTINGS.index(m.weighting)
            voff[i], joff[i] = m.vertex_offset, m.joint_offset
        self.morph_dof = wp.array(dof, dtype=wp.int32, device=d)
        self.morph_range = wp.array(rng, dtype=wp.vec2, device=d)
        self.morph_weighting = wp.array(kind, dtype=wp.int32, device=d)
        self.morph_vertex_offset = wp.array(voff, dtype=wp.vec3, device=d)  # (nM, V)
        self.morph_joint_offset = wp.array(joff, dtype=wp.vec3, device=d)  # (nM, J)
        self._weights = {}  # batch size -> (B, slots) morph weights (kinematics.morph_weights)
        # CUDA poses by one launch (kinematics.pose_all, the four kernels' values) where the
        # model fits its shared tables; the CPU, where a launch is no latency, by the four
        self.fused = (self.FUSED_CUDA and d.is_cuda and _k.HAS_POSE_ALL and J <= _k.POSE_MAX_JOINTS
                      and nM <= _k.POSE_MAX_MORPHS)
        self._alloc(batch)

    def _alloc(self, batch: int):
        d, J = self.device, self._J
        self.batch = batch
        self._M_R = wp.zeros(batch, dtype=wp.mat33, device=d)
        self._M_t = wp.zeros(batch, dtype=wp.vec3, device=d)
        self._theta = wp.zeros((batch, J), dtype=wp.float32, device=d)
        self.out = PosedDevice(
            vertices=wp.zeros((batch, self._V), dtype=wp.vec3, device=d),
            centres=wp.zeros((batch, self._N), dtype=wp.vec3, device=d),
            R_post=wp.zeros((batch, J), dtype=wp.mat33, device=d),
            t_post=wp.zeros((batch, J), dtype=wp.vec3, device=d),
            axes=wp.zeros((batch, J), dtype=wp.vec3, device=d),
            points=wp.zeros((batch, J), dtype=wp.vec3, device=d),
            solver_axes=wp.zeros((batch, J), dtype=wp.vec3, device=d),
        )

    def pose(self, M, theta) -> PosedDevice:
        """Pose host arrays ``M`` ((B,) 4, 4) and ``theta`` ((B,) J) radians; returns the
        (reused) output buffers. Raises :class:`PoseError` on bad shapes or NaN."""
        M = np.asarray(M, np.float64)
        theta = np.asarray(theta, np.float64)
        if M.ndim == 2:
            M = M[None]
        if theta.ndim == 1:
            theta = theta[None]
        if M.shape[1:] != (4, 4) or theta.shape[1:] != (self._J,) or M.shape[0] != theta.shape[0]:
            raise PoseError(f"Poser.pose: need M (B, 4, 4) and theta (B, {self._J}) with the same B, "
                            f"got {M.shape} and {theta.shape}")
        if not (np.all(np.isfinite(M)) and np.all(np.isfinite(theta))):
            raise PoseError("Poser.pose: M or theta contains NaN or inf; reset the pose")
        B = M.shape[0]
        if B != self.batch:
            self._alloc(B)
        self._M_R.assign(wp.array(np.ascontiguousarray(M[:, :3, :3], np.float32), dtype=wp.mat33, device=self.device))
        self._M_t.assign(wp.array(np.ascontiguousarray(M[:, :3, 3], np.float32), dtype=wp.vec3, device=self.device))
        self._theta.assign(wp.array(np.ascontiguousarray(theta, np.float32), dtype=wp.float32, device=self.device))
        return self.pose_device(self._M_R, self._M_t, self._theta)

    def pose_device(self, M_R: wp.array, M_t: wp.array, theta: wp.array, out: PosedDevice | None = None) -> PosedDevice:
        """Pose from device arrays ``M_R`` (B,) mat33, ``M_t`` (B,) vec3, ``theta`` (B, J)
        float32 into ``out`` (default: this poser's buffers, reallocated if B differs).
        No host synchronisation."""
        B = M_R.shape[0]
        if M_t.shape[0] != B or theta.shape != (B, self._J):
            raise PoseError(f"Poser.pose_device: need M_R (B,), M_t (B,), theta (B, {self._J}), "
                            f"got {M_R.shape}, {M_t.shape}, {theta.shape}")
        if out is None:
            if B != self.batch:
                self._alloc(B)
            out = self.out
        d = self.device
        if self.fused:
            items = self._V + self._N
            wp.launch_tiled(_k.pose_all, dim=(B, -(-items // _k.POSE_ITEMS)),
                            inputs=[M_R, M_t, theta, self.joint_axis, self.joint_point, self.joint_chain,
                                    self.joint_group, self.n_morph, self.morph_dof, self.morph_range,
                                    self.morph_weighting, self.morph_joint_offset, self.morph_vertex_offset,
                                    self.rest, self.skin_index, self.skin_weight, self.segment_joint,
                                    self.centre_rest, self.centre_segment, self.centre_joint],
                            outputs=[out.R_post, out.t_post, out.axes, out.points, out.solver_axes,
                                     out.vertices, out.centres],
                            block_dim=_k.POSE_BLOCK, device=d)
            return out
        weights = self._weights.get(B)
        if weights is None:
            weights = self._weights[B] = wp.zeros((B, self.morph_dof.shape[0]), dtype=wp.float32, device=d)
        launch(_k.morph_weights, dim=weights.shape,
                  inputs=[theta, self.n_morph, self.morph_dof, self.morph_range, self.morph_weighting],
                  outputs=[weights], device=d)
        morph_in = [self.n_morph, weights]
        launch(_k.joint_transforms, dim=(B, self._J),
                  inputs=[M_R, M_t, theta, self.joint_axis, self.joint_point, self.joint_chain,
                          self.joint_group, *morph_in, self.morph_joint_offset],
                  outputs=[out.R_post, out.t_post, out.axes, out.points, out.solver_axes], device=d)
        launch(_k.pose_vertices, dim=(B, self._V),
                  inputs=[self.rest, self.skin_index, self.skin_weight, self.segment_joint, M_R, M_t,
                          out.R_post, out.t_post, *morph_in, self.morph_vertex_offset],
                  outputs=[out.vertices], device=d)
        if self._N:
            launch(_k.pose_centres, dim=(B, self._N),
                      inputs=[self.centre_rest, self.centre_segment, self.centre_joint, self.segment_joint,
                              self.joint_point, M_R, M_t, out.R_post, out.t_post, *morph_in,
                              self.morph_joint_offset],
                      outputs=[out.centres], device=d)
        return out
