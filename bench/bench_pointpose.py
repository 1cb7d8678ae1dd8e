"""Point-based pose (paper 3.1.3): 100 correspondences, 1 and 4 cameras, start within 30
degrees, 1 px noise. Times the whole estimate from pixels (ray reconstruction, device upload,
iterations to tol=1e-10) with the Warp kernel on each device and with the NumPy reference,
next to cv2.solvePnP (ITERATIVE, one camera) in the same run. One iteration's assembly and
solve is timed too. The paper reports 2 ms for 100 correspondences on a 2005 PC.

Run: ``python bench/run.py --only pointpose`` or ``python bench/bench_pointpose.py``.
"""

from __future__ import annotations

import cv2
import numpy as np

from mocap import geometry as g
from mocap.camera import Camera
from mocap.pointpose import _WarpAssembly, estimate_rigid_pose, normal_equations_numpy

PAPER_MS = 2.0
N_CORR = 100


def _problem(rng, k: int):
    cams = []
    for i in range(k):
        a = 2 * np.pi * i / k + 0.3
        cams.append(Camera.look_at(f"c{i}", [3.5 * np.cos(a), 3.5 * np.sin(a), 1.6], [0.0, 0.0, 1.0],
                                   focal=800.0, size=(656, 490), dist=[0.05, -0.02, 1e-3, -1e-3, 0.0]))
    Xm = rng.uniform(-0.3, 0.3, (N_CORR, 3))
    Mt = g.exp_twist(np.concatenate([rng.normal(size=3), rng.normal(size=3) * 0.1]))
    Mt[:3, 3] += [0.0, 0.0, 1.0]
    Xw = g.transform_points(Mt, Xm)
    ci = np.arange(N_CORR) % k
    uv = np.empty((N_CORR, 2))
    for c, cam in enumerate(cams):
        uv[ci == c] = cam.project(Xw[ci == c])
    uv += rng.normal(size=uv.shape)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    init = g.exp_twist(np.concatenate([axis * np.deg2rad(30.0), rng.normal(size=3) * 0.05])) @ Mt
    return cams, Xm, uv, ci, Mt, init


def _errors(M, Mt):
    E = M @ g.invert(Mt)
    return float(np.degrees(np.linalg.norm(g.log_so3(E[:3, :3])))), float(1e3 * np.linalg.norm(M[:3, 3] - Mt[:3, 3]))


def run(devices):
    from run import time_call

    rows = []
    rng = np.random.default_rng(2005)
    for k in (1, 4):
        cams, Xm, uv, ci, Mt, init = _problem(rng, k)
        size = {"correspondences": N_CORR, "cameras": k}
        base = {"size": size, "reference_ms": PAPER_MS, "note": "paper: 2 ms, 100 correspondences, 2005 PC"}

        def add(impl, device, timing, M, iters=None):
            rot, trans = _errors(M, Mt)
            rows.append({"case": "point pose, full solve", "impl": impl, "device": device, **base, **timing,
                         "iterations": iters, "rot_err_deg": rot, "trans_err_mm": trans})

        for dev in devices:
            fn = lambda: estimate_rigid_pose(cams, Xm, uv, ci, init=init, device=dev, return_info=True)  # noqa: E731
            M, info = fn()
            add("warp", dev, time_call(fn, device=dev), M, info.iterations)
        fn = lambda: estimate_rigid_pose(cams, Xm, uv, ci, init=init, backend="numpy", return_info=True)  # noqa: E731
        M, info = fn()
        add("numpy", "host", time_call(fn), M, info.iterations)
        if k == 1:
            cam = cams[0]

            def pnp():
                return cv2.solvePnP(Xm, uv, cam.K, cam.dist, flags=cv2.SOLVEPNP_ITERATIVE)

            _, rvec, tvec = pnp()
            Mc = np.eye(4)
            Mc[:3, :3], Mc[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
            add("cv2.solvePnP", "host", time_call(pnp), g.invert(cam.extrinsic) @ Mc)

        # one iteration: assembly (kernel launch + 6x6 copy back) and the host solve
        n = np.empty_like(Xm)
        m = np.empty_like(Xm)
        for c, cam in enumerate(cams):
            n[ci == c], m[ci == c] = cam.pixel_rays(uv[ci == c])
        origin = np.stack([c.center for c in cams])[ci]
        w = np.ones(N_CORR)
        R, t = init[:3, :3], init[:3, 3]
        for dev in devices:
            asm = _WarpAssembly(Xm, n, m, origin, w, True, dev)
            step = lambda: np.linalg.solve(*asm(R, t)[:2])  # noqa: E731
            rows.append({"case": "point pose, one iteration", "impl": "warp", "device": dev, "size": size,
                         **time_call(step, device=dev, repeats=200)})
        step = lambda: np.linalg.solve(*normal_equations_numpy(Xm, n, m, origin, w, R, t)[:2])  # noqa: E731
        rows.append({"case": "point pose, one iteration", "impl": "numpy", "device": "host", "size": size,
                     **time_call(step, repeats=200)})
    return rows


if __name__ == "__main__":
    from run import standalone

    standalone("pointpose", run)
