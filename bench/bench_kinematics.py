"""Posing a body model: all vertices and joint centres for 1 and 64 poses.

Cases: ``pose`` = joint transforms + vertices + centres of the built-in ``upper_torso`` and
``full_body`` at ``paper`` resolution with blend skinning and morphs. Implementations: the
Warp kernels (``Poser.pose_device``, inputs already on the device) per device, and the
NumPy reference ``mocap.model.pose`` (batched, float64) on the host.
"""

from __future__ import annotations

import numpy as np

BATCHES = (1, 64)
MODELS = ("upper_torso", "full_body")


def _poses(model, B, seed=0):
    from mocap.geometry import exp_twist

    rng = np.random.default_rng(seed)
    lo, hi = model.joint_limits.T.astype(np.float64)
    theta = rng.uniform(lo, hi, size=(B, model.n_joints))
    M = exp_twist(rng.normal(scale=0.3, size=(B, 6)))
    return M, theta


def run(devices: list[str]) -> list[dict]:
    import warp as wp
    from run import time_call

    from mocap.model import Poser, load_model, pose

    wp.config.quiet = True
    rows = []
    for name in MODELS:
        model = load_model(name, resolution="paper")
        for B in BATCHES:
            size = {"model": name, "vertices": model.n_vertices, "joints": model.n_joints, "poses": B}
            M, theta = _poses(model, B)
            for dev in devices:
                poser = Poser(model, dev, batch=B)
                M_R = wp.array(M[:, :3, :3].astype(np.float32), dtype=wp.mat33, device=dev)
                M_t = wp.array(M[:, :3, 3].astype(np.float32), dtype=wp.vec3, device=dev)
                th = wp.array(theta.astype(np.float32), dtype=wp.float32, device=dev)
                rows.append({"case": "pose", "impl": "warp", "device": dev, "size": size,
                             **time_call(lambda: poser.pose_device(M_R, M_t, th), device=dev, max_seconds=5.0)})
                if wp.get_device(dev).is_cuda:
                    with wp.ScopedCapture(device=dev) as capture:
                        poser.pose_device(M_R, M_t, th)
                    graph = capture.graph
                    rows.append({"case": "pose", "impl": "warp graph", "device": dev, "size": size,
                                 **time_call(lambda: wp.capture_launch(graph), device=dev, max_seconds=5.0)})
            rows.append({"case": "pose", "impl": "numpy", "device": "host", "size": size,
                         **time_call(lambda: pose(model, M, theta), max_seconds=10.0)})
    return rows


if __name__ == "__main__":
    from run import standalone

    standalone("kinematics", run)
