"""The CUDA normal equations' kernel variants alone, on the tracker's row counts.

``upper_torso``'s solver shape (4 cameras, 600 image and 1,500 rim slots a camera, 26
unknowns in a 32-wide tile), random rows in the slots a frame uses (~300 image and ~830 rim
pairs a camera), for one problem and a batch of 16: each variant is checked against float64
sums (``rel_err``) and timed as a graph of 50 launches with H's memset, replayed 7 times
(``us_per_launch_incl_memset``, the median; the memset alone is the last row). With this
tree: the sliced kernel in 1, 2 and 4 slices and the batch's direct kernel; with a tree
before them, its one kernel (label it ``old``).

    PYTHONPATH=<tree> python bench/ne_variants.py new [cuda:0]    # bench/NOTES.md section 53

On the CPU (``cpu``) it checks the values only. Prints JSON lines.
"""
import sys, time, json
import numpy as np
import warp as wp
wp.config.log_level = wp.LOG_WARNING
from mocap.kernels import constraints as kc
label = sys.argv[1] if len(sys.argv) > 1 else "new"
dev = sys.argv[2] if len(sys.argv) > 2 else "cuda:0"
rng = np.random.default_rng(0)
out = []
for B in (1, 16):
    C, NI, NR, n, T = 4, 600, 1500, 26, 32
    NP = NI + NR
    R = 3 * C * NP
    ic = rng.integers(280, 320, (B, C)).astype(np.int32)
    rc = rng.integers(760, 900, (B, C)).astype(np.int32)
    live = np.zeros((B, R), bool)
    for b in range(B):
        for c in range(C):
            live[b, 3 * c * NP:3 * (c * NP + ic[b, c])] = True
            live[b, 3 * (c * NP + NI):3 * (c * NP + NI + rc[b, c])] = True
    A = (rng.normal(size=(B, R, n)) * (rng.random((B, R, 1)) < 0.85) * live[:, :, None]).astype(np.float32)
    r = (rng.normal(size=(B, R)) * live).astype(np.float32)
    Ad, rd = wp.array(A, dtype=wp.float32, device=dev), wp.array(r, dtype=wp.float32, device=dev)
    icd, rcd = wp.array(ic, dtype=wp.int32, device=dev), wp.array(rc, dtype=wp.int32, device=dev)
    H = wp.zeros((B, n, n + 1), dtype=wp.float32, device=dev)
    ref = np.concatenate([A.transpose(0, 2, 1).astype(np.float64) @ A, A.transpose(0, 2, 1).astype(np.float64) @ r[:, :, None]], axis=2)
    if hasattr(kc, "ne_layout"):
        variants = [(f"slices{S}", kc._tiled_products(T, S), *kc.ne_layout(T, S)) for S in (1, 2, 4)]
        variants.append(("direct", kc.normal_equations_direct_by_size[T], kc.ne_layout(T)[0], 1))
    else:
        roles = ((T + kc.NE_COLS) // kc.NE_COLS) * T
        variants = [("old", kc.normal_equations_by_size[T], roles, 1)]
    for name, k, roles, S in variants:
        dim = (B, -(-R // (kc.NE_ROWS * S)))
        def go():
            H.zero_()
            wp.launch_tiled(k, dim=dim, inputs=[Ad, rd, icd, rcd, NI, NR], outputs=[H], block_dim=roles * S, device=dev)
        go(); wp.synchronize()
        h = H.numpy()
        iu = np.triu_indices(n)
        err = max(np.abs(h[:, :, :n][:, iu[0], iu[1]] - ref[:, :, :n][:, iu[0], iu[1]]).max(), np.abs(h[:, :, n] - ref[:, :, n]).max()) / np.abs(ref).max()
        if dev == "cpu":
            print(name, B, "err", err); continue
        with wp.ScopedCapture(device=dev) as cap:
            for _ in range(50):
                go()
        ts = []
        for _ in range(7):
            wp.synchronize(); t0 = time.perf_counter(); wp.capture_launch(cap.graph); wp.synchronize()
            ts.append((time.perf_counter() - t0) / 50 * 1e6)
        row = dict(label=label, B=B, variant=name, us_per_launch_incl_memset=round(float(np.median(ts)), 2), rel_err=float(err))
        print(json.dumps(row)); out.append(row)
if dev == "cpu":
    sys.exit()
# the memset alone
H = wp.zeros((16, 26, 27), dtype=wp.float32, device=dev)
with wp.ScopedCapture(device=dev) as cap:
    for _ in range(50):
        H.zero_()
ts = []
for _ in range(7):
    wp.synchronize(); t0 = time.perf_counter(); wp.capture_launch(cap.graph); wp.synchronize(); ts.append((time.perf_counter() - t0) / 50 * 1e6)
print(json.dumps(dict(label=label, variant="memset alone", us=round(float(np.median(ts)), 2))))
