"""Tracker accuracy per motion: the tracker issue's cases on synthetic sequences, with their bounds.

Every shared CMU motion (``MOCAP_BVH_DIR``, default ``../shared/data/bvh`` beside the project;
the bundled jumping jacks alone where that folder is absent) is rendered by
:func:`mocap.synthesize` (4 cameras on a ring at 656x490, 30 fps, the full-resolution
blended MakeHuman body in clothes' colours, the textured noise background) and its first
``MOCAP_ACC_FRAMES`` frames (default 30) are tracked with the default ``TrackerConfig``,
started from the ground-truth joint centres of the first frame (the tracker's default start,
its build fit included). Cases (``MOCAP_ACC_CASES``, comma-separated, picks some):

``masks``    every motion, ``upper_torso``, given masks, on the whole body's render and on a
             render of the upper torso alone (``mocap synth --model upper_torso``): mean and
             worst joint-centre error, elbow-flexion RMS, lost frames (any joint of the model
             over 100 mm off).
             Bound: elbow RMS <= 1.5 deg, mean <= 15 mm, no frame lost.
``segment``  every motion, ``upper_torso``, level-set segmentation of the noisy render (pixel
             noise 8), no masks. Bound: elbow RMS <= 3 deg, mean <= 25 mm.
``corrupt``  jumping jacks, ``upper_torso``, 5 % of the (frame, camera) images and masks
             corrupted as in the paper's Fig. 33: frames after each corrupted frame until the
             frame's mean error is under the given-mask bound again. Bound: <= 3.
``lower``    ``cmu_1006_walking`` frames 70 onwards (the walk proper), ``lower_body``.
             Bound: mean <= 20 mm, knee-flexion RMS <= 3 deg.
``full``     jumping jacks, ``full_body``, given masks (reported, no bound).
``cameras``  jumping jacks, ``full_body``, given masks, one camera and two cameras 90 deg
             apart: the error split into its part along each joint's viewing ray of the
             first camera and across it (the depth ambiguity of the paper's Fig. 16).
``skinning`` jumping jacks, ``full_body``, given masks of the blended render, the tracker's
             model rigid (every vertex on one segment) and blended, each with and without
             the paper's shoulder morphs (joint migration and RBF morphs, 4.21-4.28): the
             elbow-flexion bias (mean signed error) and RMS of each.

Accuracy is the point here, not speed; frames per second over ``track`` are recorded too.
Run alone (``python bench/bench_accuracy.py``, writes ``bench/results/accuracy.json``, or
``accuracy_<cases>.json`` for a subset) or
through ``bench/run.py``. Runs on the given devices in turn: the CPU and CUDA rows of one
case should agree to ~1 mm / 0.1 deg (the fast path's bound).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

FRAMES = int(os.environ.get("MOCAP_ACC_FRAMES", "30"))
CASES = ("masks", "segment", "corrupt", "lower", "full", "cameras", "skinning")
_CACHE = Path(tempfile.gettempdir()) / "mocap-bench-accuracy"
BOUNDS = {
    "masks": {"mean_joint_mm": 15.0, "elbow_rms_deg": 1.5, "lost_frames": 0},
    "segment": {"mean_joint_mm": 25.0, "elbow_rms_deg": 3.0},
    "corrupt": {"recovery_frames": 3},
    "lower": {"mean_joint_mm": 20.0, "knee_rms_deg": 3.0},
}
WALK_START = 70  # cmu_1006_walking stands for its first second


def _selected() -> list[str]:
    spec = os.environ.get("MOCAP_ACC_CASES", "")
    chosen = [c.strip() for c in spec.split(",") if c.strip()] or list(CASES)
    unknown = sorted(set(chosen) - set(CASES))
    if unknown:
        raise ValueError(f"MOCAP_ACC_CASES: unknown case(s) {unknown}; choose from {list(CASES)}")
    return chosen


def motions() -> dict[str, Path]:
    """``{name: bvh}`` of the motions measured: the shared CMU clips, else the bundled one."""
    import mocap

    bundled = Path(mocap.__file__).parent / "data" / "cmu_14_14_jumping_jacks.bvh"
    root = Path(os.environ.get("MOCAP_BVH_DIR", Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh"))
    found = {p.stem: p for p in sorted(root.glob("*.bvh"))} if root.is_dir() else {}
    found.pop("cmu_14_14_short", None)  # the bundled clip is this one
    return {"cmu_14_14_jumping_jacks": bundled, **found}


def _sequence(name: str, bvh: Path, *, frames, noise: float = 0.0, corrupt: float = 0.0, device: str = "cpu",
              model: str = "full_body") -> Path:
    import mocap

    tag = f"{name}_{frames.start}-{frames.stop}_n{noise:g}_c{corrupt:g}" + ("" if model == "full_body" else f"_{model}")
    out = _CACHE / tag
    if not (out / "meta.json").is_file():
        mocap.synthesize(out, bvh=bvh, model=model, frames=frames, background="noise", noise=noise, seed=7,
                         corrupt_fraction=corrupt, corrupt_masks=corrupt > 0, device=device)
    return out


def _joint_offsets(res, seq):
    """Names of the model's centres that the ground truth has, and their (F, N, 3) offsets
    from it (result - truth, mm) and truth (m) over the tracked frames."""
    gt = seq.ground_truth_joints
    names = [n for n in res.centre_names if n in gt]
    truth = np.stack([gt[n][res.frames] for n in names], axis=1)
    cols = [res.centre_names.index(n) for n in names]
    return names, (res.centres[:, cols] - truth) * 1000.0, truth


def errors(res, seq) -> dict:
    """Per-frame and pooled errors of a ``TrackResult`` against the sequence's ground truth;
    the angles' RMS and bias are :func:`mocap.evaluate`'s."""
    import mocap

    names, d, truth = _joint_offsets(res, seq)
    err = np.linalg.norm(d, axis=-1)  # (F, N) mm
    ev = mocap.evaluate((res.joints(), res.frames), (dict(zip(names, truth.transpose(1, 0, 2))), res.frames))
    angles = {k: {"rms": v["rms"], "bias": v["bias"]} for k, v in ev["angle_error_deg"].items()
              if ("elbow" in k or "knee" in k) and v["n"]}

    def worst(part):
        vals = [v["rms"] for k, v in angles.items() if part in k]
        return max(vals) if vals else None

    return {"frames": len(res.frames), "mean_joint_mm": float(err.mean()), "max_joint_mm": float(err.max()),
            "lost_frames": int((err.max(axis=1) > 100.0).sum()), "per_frame_mm": err.mean(axis=1).round(2).tolist(),
            "elbow_rms_deg": worst("elbow"), "knee_rms_deg": worst("knee"), "angles_deg": angles}


def _track(seq_dir, model_name, *, use_masks, device, cameras=None, skinning="blend", morphs=True):
    import dataclasses

    import mocap
    from mocap.tracker import Tracker, TrackerConfig

    seq = mocap.open_sequence(seq_dir, cameras=cameras, use_masks=use_masks)
    model = mocap.load_model(model_name, skinning=skinning)
    if not morphs:  # without the shoulder's joint migration and RBF morphs (4.21-4.28)
        model = dataclasses.replace(model, morphs=[])
    tr = Tracker(model, seq.cameras, config=TrackerConfig(), device=device)
    t0 = time.perf_counter()
    res = tr.track(seq)
    dt = time.perf_counter() - t0
    return res, seq, dt


def _row(case, impl, device, seq_dir, res, seq, dt, extra=None):
    e = errors(res, seq)
    bounds = BOUNDS.get(case.split(" ")[0], {})
    passed = {k: (e[k] is not None and e[k] <= v) for k, v in bounds.items() if k in e}
    row = {"case": case, "impl": impl, "device": device,
           "size": {"cameras": len(seq.cameras), "width": seq.cameras[0].width, "height": seq.cameras[0].height,
                    "frames": len(res.frames)},
           "median_ms": float(np.median(res.diagnostics["seconds"]) * 1000), "min_ms": float(np.min(res.diagnostics["seconds"]) * 1000),
           "repeats": len(res.frames), "fps": len(res.frames) / dt, "sequence": str(seq_dir), **e,
           "body_scale": float(res.body_scale), "build": res.build}
    if passed:
        row["bounds"], row["passed"] = bounds, all(passed.values())
    if extra:
        row.update(extra)
    return row


def _recovery(per_frame_mm, frames, seq_dir, bound_mm: float) -> dict:
    """Frames after each corrupted frame until the frame's mean error is under ``bound_mm``."""
    import json

    meta = json.loads((Path(seq_dir) / "meta.json").read_text())
    bad = sorted({c["frame"] for c in meta.get("corrupted", [])})
    per = np.asarray(per_frame_mm)
    pos = {int(f): i for i, f in enumerate(frames)}
    rec = {}
    for f in bad:
        if f not in pos:
            continue
        i, k = pos[f], 0
        while i + k < len(per) and per[i + k] > bound_mm:
            k += 1
        rec[str(f)] = k if i + k < len(per) else None  # None: not back by the sequence's end
    never = [f for f, v in rec.items() if v is None]
    worst = max((v for v in rec.values() if v is not None), default=0)
    return {"corrupted_frames": bad, "recovery": rec, "recovery_frames": worst if not never else None,
            "not_recovered": never}


def _depth_split(res, seq, cam) -> dict:
    """Mean error along each joint's viewing ray of ``cam`` and across it, mm."""
    _, d, truth = _joint_offsets(res, seq)
    ray = truth - cam.center
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    along = np.sum(d * ray, axis=-1, keepdims=True)
    return {"along_ray_mm": float(np.abs(along).mean()),
            "across_ray_mm": float(np.linalg.norm(d - along * ray, axis=-1).mean())}


def run(devices):
    chosen = _selected()
    rows = []
    mots = motions()
    jj = "cmu_14_14_jumping_jacks"
    first = range(0, FRAMES)
    for dev in devices:
        if "masks" in chosen:
            for name, bvh in mots.items():
                for render in ("full_body", "upper_torso"):
                    sd = _sequence(name, bvh, frames=first, device=dev, model=render)
                    res, seq, dt = _track(sd, "upper_torso", use_masks=True, device=dev)
                    rows.append(_row(f"masks {name} ({render} render)", "mocap upper_torso", dev, sd, res, seq, dt))
        if "segment" in chosen:
            for name, bvh in mots.items():
                sd = _sequence(name, bvh, frames=first, noise=8.0, device=dev)
                res, seq, dt = _track(sd, "upper_torso", use_masks=False, device=dev)
                rows.append(_row(f"segment {name} (noise 8)", "mocap upper_torso level set", dev, sd, res, seq, dt))
        if "corrupt" in chosen:
            sd = _sequence(jj, mots[jj], frames=first, corrupt=0.05, device=dev)
            res, seq, dt = _track(sd, "upper_torso", use_masks=True, device=dev)
            row = _row(f"corrupt {jj} (5 % of images and masks)", "mocap upper_torso", dev, sd, res, seq, dt)
            rec = _recovery(row["per_frame_mm"], res.frames, sd, BOUNDS["masks"]["mean_joint_mm"])
            row.update(rec)
            row["bounds"] = BOUNDS["corrupt"]
            row["passed"] = rec["recovery_frames"] is not None and rec["recovery_frames"] <= 3
            rows.append(row)
        if "lower" in chosen and "cmu_1006_walking" in mots:
            sd = _sequence("cmu_1006_walking", mots["cmu_1006_walking"], frames=range(WALK_START, WALK_START + FRAMES),
                           device=dev)
            res, seq, dt = _track(sd, "lower_body", use_masks=True, device=dev)
            rows.append(_row(f"lower cmu_1006_walking frames {WALK_START}-{WALK_START + FRAMES - 1}", "mocap lower_body",
                             dev, sd, res, seq, dt))
        sd = _sequence(jj, mots[jj], frames=first, device=dev) if {"full", "cameras", "skinning"} & set(chosen) else None
        if "full" in chosen:
            res, seq, dt = _track(sd, "full_body", use_masks=True, device=dev)
            rows.append(_row(f"full {jj}", "mocap full_body", dev, sd, res, seq, dt))
        if "cameras" in chosen:
            import mocap

            names = [c.name for c in mocap.open_sequence(sd).cameras]
            for label, cams in (("one camera", names[:1]), ("two cameras 90 deg apart", names[:2])):
                res, seq, dt = _track(sd, "full_body", use_masks=True, device=dev, cameras=cams)
                rows.append(_row(f"cameras {jj}: {label}", "mocap full_body", dev, sd, res, seq, dt,
                                 _depth_split(res, seq, seq.cameras[0])))
        if "skinning" in chosen:
            for skin, morphs in (("rigid", True), ("rigid", False), ("blend", True), ("blend", False)):
                res, seq, dt = _track(sd, "full_body", use_masks=True, device=dev, skinning=skin, morphs=morphs)
                tag = skin if morphs else f"{skin}, no morphs"
                rows.append(_row(f"skinning {jj}: model {tag}", f"mocap full_body {tag}", dev, sd, res, seq, dt))
    return rows


if __name__ == "__main__":
    from run import standalone

    picked = _selected()
    standalone("accuracy" if picked == list(CASES) else "accuracy_" + "_".join(picked), run)
