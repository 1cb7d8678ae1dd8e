"""Errors against ground truth (DESIGN section 6), and the joint / angle CSV files.

Files (DESIGN section 5):

* ``joints.csv``: header ``frame,joint,x,y,z``; one row per frame and joint; metres, world
  frame. A joint missing in a frame has no row (read back as NaN).
* ``angles.csv``: header ``frame,<name>,...``; one row per frame; degrees.

:func:`evaluate` compares two sets of joint centres on the frames both have: per joint and
overall mean and RMS 3D error in millimetres, and the errors of anatomical angles computed
from the joint centres of each side (so any model, marker system or tracker compares the
same way, as the paper compares elbow angles with a marker system):

* ``l/r_elbow_flexion``: 180 deg minus the angle at the elbow between upper arm and forearm
  (a straight arm is 0, a right angle 90).
* ``l/r_knee_flexion``: likewise at the knee between thigh and shank.
* ``l/r_shoulder_elevation``: angle between the upper arm (shoulder to elbow) and the
  downward trunk axis (neck to pelvis): arm hanging 0, horizontal 90, overhead 180.

Angles are reported as RMS, mean absolute and mean signed (bias) error in degrees.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

__all__ = [
    "EvaluationError",
    "ANGLE_DEFINITIONS",
    "anatomical_angles",
    "evaluate",
    "format_errors",
    "read_joints_csv",
    "write_joints_csv",
    "resample_to_frames",
    "read_angles_csv",
    "write_angles_csv",
]


class EvaluationError(ValueError):
    """A joints/angles file or an evaluation input is malformed."""


# name -> (kind, joints): "flexion" uses (proximal, centre, distal); "elevation" uses
# (shoulder, elbow, neck, pelvis)
ANGLE_DEFINITIONS: dict[str, tuple[str, tuple[str, ...]]] = {
    "l_elbow_flexion": ("flexion", ("l_shoulder", "l_elbow", "l_wrist")),
    "r_elbow_flexion": ("flexion", ("r_shoulder", "r_elbow", "r_wrist")),
    "l_knee_flexion": ("flexion", ("l_hip", "l_knee", "l_ankle")),
    "r_knee_flexion": ("flexion", ("r_hip", "r_knee", "r_ankle")),
    "l_shoulder_elevation": ("elevation", ("l_shoulder", "l_elbow", "neck", "pelvis")),
    "r_shoulder_elevation": ("elevation", ("r_shoulder", "r_elbow", "neck", "pelvis")),
}

_JOINT_COLUMNS = ("frame", "joint", "x", "y", "z")


# --- CSV files ---------------------------------------------------------------------------
def read_joints_csv(path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``(joints, frames)``: ``joints[name]`` is (F, 3) float64 metres (NaN where a joint has
    no row in a frame), ``frames`` the (F,) int64 sorted frame numbers."""
    path = Path(path)
    rows = _read_csv(path)
    header = [h.strip() for h in rows[0]]
    missing = [c for c in _JOINT_COLUMNS if c not in header]
    if missing:
        raise EvaluationError(f"{path}: header {header} lacks column(s) {missing}; expected 'frame,joint,x,y,z'")
    col = {c: header.index(c) for c in _JOINT_COLUMNS}
    records = []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < len(header):
            raise EvaluationError(f"{path}:{lineno}: {len(row)} fields, the header has {len(header)}")
        try:
            frame = int(row[col["frame"]])
            xyz = [float(row[col[k]]) for k in "xyz"]
        except ValueError:
            raise EvaluationError(f"{path}:{lineno}: frame must be an integer and x, y, z numbers, got {row}") from None
        records.append((frame, row[col["joint"]].strip(), xyz))
    if not records:
        raise EvaluationError(f"{path}: no data rows")
    frames = np.array(sorted({r[0] for r in records}), dtype=np.int64)
    index = {f: i for i, f in enumerate(frames)}
    names = list(dict.fromkeys(r[1] for r in records))
    joints = {n: np.full((len(frames), 3), np.nan) for n in names}
    seen = set()
    for frame, name, xyz in records:
        if (frame, name) in seen:
            raise EvaluationError(f"{path}: joint {name!r} appears twice in frame {frame}")
        seen.add((frame, name))
        joints[name][index[frame]] = xyz
    return joints, frames


def write_joints_csv(path, joints: dict, frames=None) -> Path:
    """Write ``joints`` (name -> (F, 3) metres) as ``frame,joint,x,y,z``; ``frames`` (F,)
    defaults to 0..F-1. Rows with NaN (joint not available) are left out. Returns the path."""
    path = Path(path)
    joints, frames = _checked_joints(joints, frames, "write_joints_csv")
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(_JOINT_COLUMNS)
        for i, frame in enumerate(frames):
            for name, xyz in joints.items():
                if np.all(np.isfinite(xyz[i])):
                    w.writerow([int(frame), name, *(f"{v:.6f}" for v in xyz[i])])
    return path


def read_angles_csv(path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """``(angles, frames)``: ``angles[name]`` (F,) float64 degrees (NaN for empty cells),
    ``frames`` (F,) int64 as in the file."""
    path = Path(path)
    rows = _read_csv(path)
    header = [h.strip() for h in rows[0]]
    if not header or header[0] != "frame":
        raise EvaluationError(f"{path}: the first column must be 'frame', got {header[:1]}")
    frames, values = [], []
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise EvaluationError(f"{path}:{lineno}: {len(row)} fields, the header has {len(header)}")
        try:
            frames.append(int(row[0]))
            values.append([float(c) if c.strip() else math.nan for c in row[1:]])
        except ValueError:
            raise EvaluationError(f"{path}:{lineno}: expected an integer frame and numbers, got {row}") from None
    data = np.array(values, dtype=np.float64).reshape(len(frames), len(header) - 1)
    return {name: data[:, j] for j, name in enumerate(header[1:])}, np.array(frames, dtype=np.int64)


def write_angles_csv(path, angles: dict, frames=None) -> Path:
    """Write ``angles`` (name -> (F,) degrees) as ``frame,<names>``; NaN as an empty cell."""
    path = Path(path)
    if not angles:
        raise EvaluationError("write_angles_csv: no angles given")
    arrays = {k: np.asarray(v, dtype=np.float64).ravel() for k, v in angles.items()}
    F = len(next(iter(arrays.values())))
    if any(len(v) != F for v in arrays.values()):
        raise EvaluationError("write_angles_csv: all angle series must have the same length")
    frames = np.arange(F) if frames is None else np.asarray(frames, dtype=np.int64)
    if frames.shape != (F,):
        raise EvaluationError(f"write_angles_csv: frames must have shape ({F},), got {frames.shape}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["frame", *arrays])
        for i, frame in enumerate(frames):
            w.writerow([int(frame), *("" if not np.isfinite(v[i]) else f"{v[i]:.4f}" for v in arrays.values())])
    return path


def _read_csv(path: Path) -> list[list[str]]:
    if not path.is_file():
        raise EvaluationError(f"{path}: file not found")
    try:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise EvaluationError(f"{path}: cannot read as CSV ({exc})") from exc
    if not rows:
        raise EvaluationError(f"{path}: empty file")
    return rows


def _checked_joints(joints, frames, who: str):
    if not isinstance(joints, dict) or not joints:
        raise EvaluationError(f"{who}: joints must be a non-empty dict name -> (F, 3) array")
    out = {}
    F = None
    for name, xyz in joints.items():
        a = np.asarray(xyz, dtype=np.float64)
        if a.ndim == 1 and a.shape == (3,):
            a = a[None]
        if a.ndim != 2 or a.shape[1] != 3:
            raise EvaluationError(f"{who}: joint {name!r} must be (F, 3), got {a.shape}")
        if F is None:
            F = len(a)
        elif len(a) != F:
            raise EvaluationError(f"{who}: joint {name!r} has {len(a)} frames, others {F}")
        out[str(name)] = a
    frames = np.arange(F, dtype=np.int64) if frames is None else np.asarray(frames, dtype=np.int64).ravel()
    if frames.shape != (F,):
        raise EvaluationError(f"{who}: frames must have shape ({F},), got {frames.shape}")
    return out, frames


# --- angles --------------------------------------------------------------------------------
def _angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between vectors (..., 3), robust near 0 and 180 (atan2 form)."""
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = np.sum(a * b, axis=-1)
    with np.errstate(invalid="ignore"):
        ang = np.degrees(np.arctan2(cross, dot))
    degenerate = (np.linalg.norm(a, axis=-1) == 0) | (np.linalg.norm(b, axis=-1) == 0)
    return np.where(degenerate, np.nan, ang)


def anatomical_angles(joints: dict) -> dict[str, np.ndarray]:
    """Angles (name -> (F,) degrees) of :data:`ANGLE_DEFINITIONS` whose joints all exist in
    ``joints`` (name -> (F, 3) or (3,))."""
    J = {k: np.atleast_2d(np.asarray(v, dtype=np.float64)) for k, v in joints.items()}
    out = {}
    for name, (kind, needed) in ANGLE_DEFINITIONS.items():
        if not all(j in J for j in needed):
            continue
        if kind == "flexion":
            prox, centre, dist = (J[j] for j in needed)
            out[name] = 180.0 - _angle_between(prox - centre, dist - centre)
        else:
            shoulder, elbow, neck, pelvis = (J[j] for j in needed)
            out[name] = _angle_between(elbow - shoulder, pelvis - neck)
    return out


# --- evaluation ----------------------------------------------------------------------------
def _load_side(x, what: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Joints and frames from a results folder, a ground_truth folder, a sequence folder, a
    joints.csv, a dict, or a (dict, frames) pair."""
    if isinstance(x, tuple) and len(x) == 2 and isinstance(x[0], dict):
        return _checked_joints(x[0], x[1], f"evaluate ({what})")
    if isinstance(x, dict):
        return _checked_joints(x, None, f"evaluate ({what})")
    p = Path(x)
    for cand in (p, p / "joints.csv", p / "ground_truth" / "joints.csv"):
        if cand.is_file():
            return read_joints_csv(cand)
    raise EvaluationError(
        f"evaluate: no joints for the {what} at {p} (looked for {p}, {p / 'joints.csv'}, "
        f"{p / 'ground_truth' / 'joints.csv'}); give a results folder, a ground_truth folder or a joints.csv"
    )


def _is_trc(x) -> bool:
    return isinstance(x, (str, Path)) and Path(x).suffix.lower() == ".trc"


def _result_fps(x) -> float | None:
    """The frame rate a results folder's ``summary.json`` records (``fps_sequence``), or None."""
    if not isinstance(x, (str, Path)):
        return None
    p = Path(x)
    summary = (p if p.is_dir() else p.parent) / "summary.json"
    try:
        fps = float(json.loads(summary.read_text()).get("fps_sequence"))
    except (OSError, ValueError, TypeError, AttributeError):
        return None
    return fps if np.isfinite(fps) and fps > 0 else None


def resample_to_frames(points: dict, frames, fps: float, target_frames, target_fps: float) -> dict:
    """``points`` ({name: (F, 3)} at ``frames`` of a ``fps`` recording) linearly interpolated
    at the times of ``target_frames`` of a ``target_fps`` one (frame k at k / fps, both from
    the same start); NaN where a target time lies outside the samples or next to a NaN."""
    t = np.asarray(frames, np.float64) / float(fps)
    tq = np.asarray(target_frames, np.float64) / float(target_fps)
    order = np.argsort(t)
    t = t[order]
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, max(len(t) - 2, 0))
    ok = (tq >= t[0] - 1e-9) & (tq <= t[-1] + 1e-9) if len(t) else np.zeros(len(tq), bool)
    out = {}
    for name, v in points.items():
        v = np.asarray(v, np.float64)[order]
        if len(t) < 2:
            r = np.full((len(tq), 3), np.nan)
            r[ok] = v[0]
        else:
            a = np.clip((tq - t[k]) / np.maximum(t[k + 1] - t[k], 1e-12), 0.0, 1.0)[:, None]
            r = (1.0 - a) * v[k] + a * v[k + 1]
        r[~ok] = np.nan
        out[name] = r
    return out


def _load_trc(path, other, offset: int = 0, other_fps: float | None = None):
    """Joints of another system's ``.trc`` (:func:`mocap.io.keypoints.read_keypoints`) in the
    world frame, the axis convention that puts them nearest ``other`` ((joints, frames)) on
    the common frames: (joints, frames + offset, convention). A file recorded at another
    rate than ``other_fps`` (a marker system at 100-200 Hz against video) is resampled onto
    the other side's frames by time (:func:`resample_to_frames`), ``offset`` in its own frames."""
    from .io.keypoints import KeypointError, choose_convention, read_keypoints, to_world

    try:
        pts, frames, fps = read_keypoints(path)
    except KeypointError as exc:
        raise EvaluationError(str(exc)) from exc
    frames = frames + int(offset)
    oj, of = other
    if fps and other_fps and abs(fps / other_fps - 1.0) > 5e-3:
        pts = resample_to_frames(pts, frames, fps, of, other_fps)
        frames = np.asarray(of, np.int64)
    common, i, j = np.intersect1d(frames, of, return_indices=True)
    if common.size == 0 or not any(np.isfinite(v[i]).any() for v in pts.values()):
        raise EvaluationError(
            f"evaluate: {path} frames [{frames.min()}..{frames.max()}] and the other side's [{of.min()}..{of.max()}] "
            "do not overlap; check the frame numbering (truth_offset / --truth-offset)")
    try:
        name, _ = choose_convention({k: v[i] for k, v in pts.items()}, reference={k: v[j] for k, v in oj.items()})
    except KeypointError as exc:
        raise EvaluationError(f"evaluate: {path}: {exc}") from exc
    return to_world(pts, name), frames, name


def _stats(err: np.ndarray) -> dict:
    err = err[np.isfinite(err)]
    if err.size == 0:
        return {"mean": math.nan, "rms": math.nan, "max": math.nan, "n": 0}
    return {"mean": float(err.mean()), "rms": float(np.sqrt(np.mean(err**2))), "max": float(err.max()), "n": int(err.size)}


def evaluate(result, truth, *, truth_offset: int = 0, result_fps: float | None = None,
             truth_fps: float | None = None) -> dict:
    """Errors of ``result`` against ``truth`` on the frames both contain.

    Args:
        result, truth: a results folder (with ``joints.csv``), a sequence or
            ``ground_truth`` folder, a ``joints.csv`` path, a dict name -> (F, 3) metres
            (frames 0..F-1), or a ``(dict, frames)`` pair. One of them may be another
            system's ``.trc`` file (Pose2Sim, OpenSim): its point names are mapped onto the
            joint centres and its axes are the convention of
            :data:`mocap.io.keypoints.CONVENTIONS` that puts it nearest the other side
            (reported as ``axes``).
        truth_offset: added to the truth's frame numbers (a file numbered from the start
            of a recording that the result's ``--frames`` cut).
        result_fps, truth_fps: frame rates of the non-TRC side (a results folder's own is
            read from its ``summary.json``); a ``.trc`` at another rate is resampled onto
            that side's frames by time.

    Returns:
        dict with
        ``frames``: number of common frames;
        ``joints``: joint names compared (in both);
        ``missing_joints``: truth joints the result lacks;
        ``joint_error_mm``: name -> {mean, rms, max, n} of the 3D distance, mm;
        ``overall_mm``: {mean, rms, max, n} over all compared joints and frames;
        ``angle_error_deg``: name -> {rms, mean_abs, bias, n} of result - truth, degrees;
        ``overall_angle_deg``: {rms, mean_abs, n} pooled over the angles.
    """
    axes = {}
    if _is_trc(result) and _is_trc(truth):
        raise EvaluationError("evaluate: both sides are .trc files; give the result or the truth as a joints.csv "
                              "(a results folder) so that the other's axes can be found")
    if _is_trc(result):
        tj, tf = _load_side(truth, "truth")
        tf = tf + int(truth_offset)
        rj, rf, axes["result"] = _load_trc(result, (tj, tf), offset=0, other_fps=truth_fps)
    else:
        rj, rf = _load_side(result, "result")
        if _is_trc(truth):
            fps = result_fps if result_fps is not None else _result_fps(result)
            tj, tf, axes["truth"] = _load_trc(truth, (rj, rf), offset=truth_offset, other_fps=fps)
        else:
            tj, tf = _load_side(truth, "truth")
            tf = tf + int(truth_offset)
    common, ri, ti = np.intersect1d(rf, tf, return_indices=True)
    if common.size == 0:
        raise EvaluationError(
            f"evaluate: result frames [{rf.min()}..{rf.max()}] and truth frames [{tf.min()}..{tf.max()}] "
            "do not overlap; check the frame numbering (e.g. --frames offsets)"
        )
    names = [n for n in tj if n in rj]
    if not names:
        raise EvaluationError(f"evaluate: no joint names in common (result {sorted(rj)}, truth {sorted(tj)})")
    r = {n: rj[n][ri] for n in names}
    t = {n: tj[n][ti] for n in names}
    joint_err = {n: _stats(1e3 * np.linalg.norm(r[n] - t[n], axis=-1)) for n in names}
    all_err = np.concatenate([1e3 * np.linalg.norm(r[n] - t[n], axis=-1) for n in names])

    ra, ta = anatomical_angles(r), anatomical_angles(t)
    angle_err, pooled = {}, []
    for name in ta:
        d = ra[name] - ta[name]
        d = d[np.isfinite(d)]
        pooled.append(d)
        angle_err[name] = {
            "rms": float(np.sqrt(np.mean(d**2))) if d.size else math.nan,
            "mean_abs": float(np.mean(np.abs(d))) if d.size else math.nan,
            "bias": float(np.mean(d)) if d.size else math.nan,
            "n": int(d.size),
        }
    pooled = np.concatenate(pooled) if pooled else np.zeros(0)
    return {
        "frames": int(common.size),
        **({"axes": axes} if axes else {}),
        "joints": names,
        "missing_joints": [n for n in tj if n not in rj],
        "joint_error_mm": joint_err,
        "overall_mm": _stats(all_err),
        "angle_error_deg": angle_err,
        "overall_angle_deg": {
            "rms": float(np.sqrt(np.mean(pooled**2))) if pooled.size else math.nan,
            "mean_abs": float(np.mean(np.abs(pooled))) if pooled.size else math.nan,
            "n": int(pooled.size),
        },
    }


def format_errors(errors: dict) -> str:
    """A plain-text table of an :func:`evaluate` result."""
    lines = [f"frames compared: {errors['frames']}"]
    lines += [f"{side} axes: {name} (mocap.io.keypoints.CONVENTIONS)" for side, name in errors.get("axes", {}).items()]
    lines += ["", f"{'joint':<22}{'mean mm':>10}{'rms mm':>10}{'max mm':>10}"]
    for name, s in errors["joint_error_mm"].items():
        lines.append(f"{name:<22}{s['mean']:>10.1f}{s['rms']:>10.1f}{s['max']:>10.1f}")
    o = errors["overall_mm"]
    lines.append(f"{'overall':<22}{o['mean']:>10.1f}{o['rms']:>10.1f}{o['max']:>10.1f}")
    if errors["angle_error_deg"]:
        lines += ["", f"{'angle':<22}{'rms deg':>10}{'|mean| deg':>11}{'bias deg':>10}"]
        for name, s in errors["angle_error_deg"].items():
            lines.append(f"{name:<22}{s['rms']:>10.2f}{s['mean_abs']:>11.2f}{s['bias']:>10.2f}")
        oa = errors["overall_angle_deg"]
        lines.append(f"{'overall':<22}{oa['rms']:>10.2f}{oa['mean_abs']:>11.2f}")
    if errors["missing_joints"]:
        lines += ["", f"missing in result: {', '.join(errors['missing_joints'])}"]
    return "\n".join(lines)
