"""Motion as one JSON document, for tools that read neither BVH nor OpenSim files.

Layout::

    {"format": "mocap-motion", "version": 1, "fps": 30.0, "units": {"position": "m",
     "angle": "deg"}, "frames": [0, 1, ...], "joints": {"l_elbow": [[x, y, z], ...], ...},
     "angles": {"l_elbow_flexion": [...], ...}}

Positions are world coordinates (Z up); a position or angle not available in a frame is
``null``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["write_motion_json", "read_motion_json", "MotionJSONError"]

_FORMAT = "mocap-motion"


class MotionJSONError(ValueError):
    """A motion JSON file that cannot be used; the message names the file and the field."""


def _clean(a):
    a = np.asarray(a, np.float64)
    return [None if not np.isfinite(v) else float(v) for v in a.ravel()] if a.ndim == 1 else [_clean(r) for r in a]


def write_motion_json(path, joints: dict, fps: float, *, frames=None, angles: dict | None = None) -> Path:
    """Write joint centres ``{name: (F, 3)}`` (metres) and optional angles ``{name: (F,)}``
    (degrees)."""
    path = Path(path)
    n = len(next(iter(joints.values()))) if joints else 0
    frames = np.arange(n) if frames is None else np.asarray(frames)
    doc = {"format": _FORMAT, "version": 1, "fps": float(fps), "units": {"position": "m", "angle": "deg"},
           "frames": [int(f) for f in frames],
           "joints": {k: _clean(v) for k, v in joints.items()},
           "angles": {k: _clean(v) for k, v in (angles or {}).items()}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def read_motion_json(path) -> tuple[dict, dict, np.ndarray, float]:
    """Read a motion JSON: (joints {name: (F, 3)}, angles {name: (F,)}, frames (F,), fps);
    ``null`` becomes NaN."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise MotionJSONError(f"{path}: cannot read as JSON ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
        raise MotionJSONError(f"{path}: 'format' is not {_FORMAT!r}; not a motion file written by mocap")
    try:
        frames = np.asarray(doc["frames"], int)
        fps = float(doc["fps"])
        joints = {k: np.array([[np.nan if x is None else x for x in r] for r in v], np.float64).reshape(-1, 3)
                  for k, v in doc["joints"].items()}
        angles = {k: np.array([np.nan if x is None else x for x in v], np.float64) for k, v in doc.get("angles", {}).items()}
    except (KeyError, TypeError, ValueError) as exc:
        raise MotionJSONError(f"{path}: missing or malformed field ({exc})") from exc
    for k, v in list(joints.items()) + list(angles.items()):
        if len(v) != len(frames):
            raise MotionJSONError(f"{path}: {k!r} has {len(v)} frames, 'frames' lists {len(frames)}")
    return joints, angles, frames, fps
