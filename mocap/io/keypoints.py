"""3D keypoints of other systems as mocap joint centres.

Another system's output -- Pose2Sim's or OpenSim's ``.trc`` marker files, another tracker's
CSV, mocap's own ``joints.csv`` -- names its points in its own way and may store them in its
own axes. :func:`read_keypoints` reads such a file, maps the names it can onto the joint
centres of DESIGN section 6 (:func:`map_keypoint_names`) and brings the points into the
calibration's world frame (Z up) by one of the axis conventions of :data:`CONVENTIONS`,
chosen by :func:`choose_convention`: given reference joints, the one that puts the file's
points nearest them; given the cameras, the one whose points the cameras see (projected in
front of them, inside the images).

Names are matched case-insensitively with ``_``, ``-``, ``.`` and spaces dropped:
``LElbow`` (OpenPose, HALPE and COCO as Pose2Sim writes them), ``left_elbow`` (COCO,
mmpose), ``LeftElbow``, ``ElbowLeft``, ``l_elbow`` (mocap) all map to ``l_elbow``; ``Hip``,
``MidHip``, ``Pelvis`` and ``Hips`` to ``pelvis``; ``Neck`` to ``neck``. A keypoint named
``Head`` is left out: in HALPE it is the top of the head, elsewhere its centre, and mocap's
``head`` centre is neither. ``spine`` has no common keypoint. The points keep the other
system's definitions (an OpenPose hip or neck lies elsewhere than a model's joint centre),
so errors against them hold that difference too.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

__all__ = ["CONVENTIONS", "KeypointError", "choose_convention", "map_keypoint_names", "read_keypoints",
           "to_world"]


class KeypointError(ValueError):
    """A keypoint file that cannot be read or mapped; the message names the file and what to do."""


#: file axes -> world (Z up): world = R @ file point. "z-up": the file is in the world frame
#: (mocap's joints.csv, TRC written with ``up="Z"``); "opensim": Y up with x kept (mocap's
#: ``markers.trc``: file (x, z, -y)); "pose2sim": Pose2Sim's Z-up to Y-up columns (file
#: (y, z, x)).
CONVENTIONS = {
    "z-up": np.eye(3),
    "opensim": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "pose2sim": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
}

_SIDED = ("shoulder", "elbow", "wrist", "hip", "knee", "ankle")
_UNSIDED = {"pelvis": ("pelvis", "midhip", "hip", "hips", "root", "hipcenter", "hipcentre"),
            "neck": ("neck", "thorax")}


def _norm(name: str) -> str:
    return re.sub(r"[\s_\-.]+", "", str(name)).lower()


def _aliases() -> dict:
    """normalised keypoint name -> mocap centre name."""
    out = {}
    for part in _SIDED:
        for side, words in (("l", ("l", "left")), ("r", ("r", "right"))):
            for w in words:
                out[w + part] = f"{side}_{part}"
                out[part + w] = f"{side}_{part}"
    for centre, names in _UNSIDED.items():
        for n in names:
            out[n] = centre
    return out


_ALIASES = _aliases()


def map_keypoint_names(names) -> dict:
    """{mocap centre: the file's name} for the ``names`` that map onto a joint centre: a
    name that is a centre's own (``l_elbow``, ``head``) maps to it, then the aliases of the
    module docstring (the first of several names that map to one centre wins)."""
    from ..model.retarget import STANDARD_CENTRES

    out = {}
    names = list(names)
    for n in names:  # mocap's own names first (its joints.csv, markers.trc: spine, head too)
        if n in STANDARD_CENTRES and n not in out:
            out[n] = n
    for n in names:
        centre = _ALIASES.get(_norm(n))
        if centre is not None and centre not in out:
            out[centre] = n
    return out


def to_world(points: dict, convention: str) -> dict:
    """``points`` ({name: (F, 3)} in a file's axes) in the world frame (Z up)."""
    if convention not in CONVENTIONS:
        raise KeypointError(f"unknown axis convention {convention!r}; one of {sorted(CONVENTIONS)}")
    R = CONVENTIONS[convention]
    return {k: np.asarray(v, np.float64) @ R.T for k, v in points.items()}


def _in_view_share(points: dict, cameras) -> float:
    P = np.concatenate([np.asarray(v, np.float64).reshape(-1, 3) for v in points.values()])
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) == 0:
        return 0.0
    shares = []
    for cam in cameras:
        uv, depth = cam.project(P, return_depth=True)
        front = depth > 0.1
        w, h = cam.size
        inside = front & np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        shares.append(float(inside.mean()))
    return float(np.mean(shares))


def choose_convention(points: dict, *, reference: dict | None = None, cameras=None) -> tuple[str, float]:
    """The axis convention of :data:`CONVENTIONS` for ``points`` (mocap centre names ->
    (F, 3) in the file's axes) and its score: with ``reference`` (centre -> (F, 3) world,
    the same frames) the one with the smallest median distance to it (score: metres); else
    with ``cameras`` the one whose points most cameras see (score: the share of points in
    front of a camera and inside its image, averaged over the cameras); else "z-up"."""
    if reference is not None:
        common = [k for k in points if k in reference]
        if not common:
            raise KeypointError(f"no joint in common with the reference (file {sorted(points)}, reference {sorted(reference)})")
        best = None
        for name in CONVENTIONS:
            w = to_world({k: points[k] for k in common}, name)
            d = np.concatenate([np.linalg.norm(w[k] - np.asarray(reference[k], np.float64), axis=-1) for k in common])
            d = d[np.isfinite(d)]
            score = float(np.median(d)) if d.size else np.inf
            if best is None or score < best[1]:
                best = (name, score)
        return best
    if cameras is not None:
        scored = [(name, _in_view_share(to_world(points, name), cameras)) for name in CONVENTIONS]
        return max(scored, key=lambda s: s[1])
    return "z-up", float("nan")


def read_keypoints(path) -> tuple[dict, np.ndarray, float | None]:
    """Read 3D keypoints: mocap's ``joints.csv`` (world, metres) or a ``.trc`` file (Pose2Sim,
    OpenSim, mocap's ``markers.trc``; m or mm). Returns ({mocap centre: (F, 3) metres, in the
    file's axes}, frame numbers (F,) from 0, fps or None). The axes are not converted: see
    :func:`choose_convention` and :func:`to_world` (a ``joints.csv`` is "z-up")."""
    path = Path(path)
    if not path.is_file():
        raise KeypointError(f"{path}: file not found; give a joints.csv or a .trc file")
    suffix = path.suffix.lower()
    if suffix == ".trc":
        from .opensim import OpenSimFileError, read_trc

        try:
            raw, frames, fps = read_trc(path, up="Z")  # the file's own axes
        except OpenSimFileError as exc:
            raise KeypointError(str(exc)) from exc
    elif suffix == ".csv":
        from ..evaluate import EvaluationError, read_joints_csv

        try:
            raw, frames = read_joints_csv(path)
        except EvaluationError as exc:
            raise KeypointError(str(exc)) from exc
        fps = None
    else:
        raise KeypointError(f"{path}: unknown keypoint file type {suffix!r}; give a joints.csv or a .trc file")
    names = map_keypoint_names(raw)
    if not names:
        raise KeypointError(
            f"{path}: none of its points {sorted(raw)[:12]} is named like a joint centre (LElbow, left_elbow, "
            "l_elbow, MidHip, Neck, ...); rename the columns")
    return {c: np.asarray(raw[n], np.float64) for c, n in names.items()}, np.asarray(frames, np.int64), fps
