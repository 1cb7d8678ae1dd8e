"""Node look-up buffer rasterisation and rim extraction: 4 cameras at 656x490.

Cases (Warp, per device): rasterise one posed mesh into all cameras; rasterise + rim;
the same replayed as a CUDA graph (CUDA only); a batch of 8 pose hypotheses. Peer (host):
trimesh ray casting (Embree) of face ids and depths, the reference of the tests.

Mesh: the built-in ``full_body`` model at ``paper`` resolution (~3,500 nodes) posed at rest;
while its data file is not built, an ellipsoid icosphere of 2,562 vertices of body size.
"""

from __future__ import annotations

import numpy as np

SIZE = (656, 490)
N_CAMERAS = 4
RIM_CAPACITY = 8192


def _mesh():
    try:
        from mocap.model import ModelError, load_model

        model = load_model("full_body", resolution="paper")
        return "full_body/paper", model.rest_vertices.astype(np.float32), model.faces, model.vertex_segment
    except (ImportError, ModelError, FileNotFoundError):
        import trimesh

        sphere = trimesh.creation.icosphere(subdivisions=4)
        V = (np.asarray(sphere.vertices) * [0.25, 0.15, 0.9] + [0.0, 0.0, 0.9]).astype(np.float32)
        return "icosphere ellipsoid", V, np.asarray(sphere.faces, np.int32), np.zeros(len(V), np.int32)


def _cameras():
    from mocap.camera import Camera

    return [
        Camera.look_at(f"cam_{i + 1:02d}", [3.5 * np.cos(a), 3.5 * np.sin(a), 1.4], [0, 0, 0.9],
                       focal=600.0, size=SIZE)
        for i, a in enumerate(np.linspace(0, 2 * np.pi, N_CAMERAS, endpoint=False) + 0.3)
    ]


def run(devices: list[str]) -> list[dict]:
    import warp as wp
    from run import time_call

    from mocap.render import NodeBuffer, RimBuffer, raycast_reference

    wp.config.quiet = True
    name, V, F, seg = _mesh()
    cams = _cameras()
    size = {"mesh": name, "vertices": len(V), "faces": len(F), "cameras": N_CAMERAS,
            "width": SIZE[0], "height": SIZE[1]}
    rows = []
    for dev in devices:
        verts = wp.array(V, dtype=wp.vec3, device=dev)
        faces = wp.array(F, dtype=wp.vec3i, device=dev)
        segs = wp.array(seg, dtype=wp.int32, device=dev)
        nb = NodeBuffer(cams, device=dev)
        rim = RimBuffer(nb, capacity=RIM_CAPACITY)
        cap_s = 10.0 if dev == "cpu" else 5.0

        def raster():
            nb.rasterize(verts, faces)

        def raster_rim():
            nb.rasterize(verts, faces)
            rim.extract(segs)

        raster_rim()
        wp.synchronize_device(dev)
        pixels = int(nb.mask().sum())
        rim_total = rim.total.numpy().tolist()
        rows.append({"case": "raster", "impl": "warp", "device": dev, "size": size,
                     "model_pixels": pixels, **time_call(raster, device=dev, max_seconds=cap_s)})
        rows.append({"case": "raster+rim", "impl": "warp", "device": dev, "size": size,
                     "rim_pixels": rim_total, **time_call(raster_rim, device=dev, max_seconds=cap_s)})
        if wp.get_device(dev).is_cuda:
            with wp.ScopedCapture(device=dev) as capture:
                raster_rim()
            graph = capture.graph
            # the replay must see new vertices: move the mesh, replay, compare with eager
            wp.copy(verts, wp.array(V + np.float32(0.05), dtype=wp.vec3, device=dev))
            wp.capture_launch(graph)
            replayed = [r["points"].copy() for r in rim.to_numpy()]
            raster_rim()
            eager = [r["points"] for r in rim.to_numpy()]
            same = all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(replayed, eager))
            rows.append({"case": "raster+rim", "impl": "warp graph", "device": dev, "size": size,
                         "replay_equals_eager": bool(same),
                         **time_call(lambda: wp.capture_launch(graph), device=dev, max_seconds=cap_s)})
        batch = 8
        nb8 = NodeBuffer(cams, batch=batch, device=dev)
        shifts = np.linspace(-0.1, 0.1, batch)[:, None, None] * np.array([1.0, 0.0, 0.0])
        verts8 = wp.array((V[None] + shifts).astype(np.float32), dtype=wp.vec3, device=dev)
        rim8 = RimBuffer(nb8, capacity=RIM_CAPACITY)

        def raster_rim8():
            nb8.rasterize(verts8, faces)
            rim8.extract(segs)

        rows.append({"case": "raster+rim, 8 hypotheses", "impl": "warp", "device": dev,
                     "size": {**size, "batch": batch},
                     **time_call(raster_rim8, device=dev, warmup=1, repeats=10 if dev == "cpu" else 30,
                                 max_seconds=cap_s)})

    def raycast():
        for cam in cams:
            raycast_reference(V, F, cam)

    rows.append({"case": "raster", "impl": "trimesh raycast (embree)", "device": "host", "size": size,
                 **time_call(raycast, warmup=1, repeats=3, max_seconds=20.0)})
    return rows


if __name__ == "__main__":
    from run import standalone

    standalone("raster", run)
