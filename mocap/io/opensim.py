"""OpenSim motion files: ``.trc`` (marker trajectories) and ``.mot`` (coordinates).

Tracked joint centres go out as TRC markers so that OpenSim's scaling and inverse kinematics
(or any biomechanics package reading TRC) can take them; joint angles go out as a ``.mot``
storage file in degrees.

Axes: mocap's world is Z up; OpenSim's ground frame is Y up. ``write_trc`` rotates by
-90 degrees about X by default (``up="Y"``: x' = x, y' = z, z' = -y), so a standing subject
stands up in OpenSim; ``up="Z"`` writes the world frame unchanged. ``read_trc`` undoes the
rotation it is told about.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_trc", "read_trc", "write_mot", "read_mot", "OpenSimFileError"]

# world (Z up) -> OpenSim ground (Y up)
_Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class OpenSimFileError(ValueError):
    """A TRC/MOT file or its data that cannot be used; the message names the file and line."""


def _rotation(up: str) -> np.ndarray:
    if up == "Y":
        return _Z_TO_Y
    if up == "Z":
        return np.eye(3)
    raise OpenSimFileError(f"up must be 'Y' (OpenSim) or 'Z' (mocap world), got {up!r}")


def write_trc(path, markers: dict, fps: float, *, frames=None, units: str = "m", up: str = "Y") -> Path:
    """Write marker trajectories ``{name: (F, 3)}`` (metres, world) as a TRC file.

    NaN (a marker not seen in a frame) is written as an empty field, as OpenSim expects."""
    path = Path(path)
    names = list(markers)
    if not names:
        raise OpenSimFileError(f"{path}: no markers to write")
    data = np.stack([np.asarray(markers[n], np.float64) for n in names], axis=1)  # (F, N, 3)
    if data.ndim != 3 or data.shape[2] != 3:
        raise OpenSimFileError(f"{path}: markers must be (F, 3) arrays, got {data.shape[1:]}")
    if not fps > 0:
        raise OpenSimFileError(f"{path}: fps must be positive, got {fps}")
    scale = {"m": 1.0, "mm": 1000.0}.get(units)
    if scale is None:
        raise OpenSimFileError(f"{path}: units must be 'm' or 'mm', got {units!r}")
    data = data @ _rotation(up).T * scale
    F, N = data.shape[:2]
    frames = np.arange(F) if frames is None else np.asarray(frames)
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{fps:.6f}\t{fps:.6f}\t{F}\t{N}\t{units}\t{fps:.6f}\t{int(frames[0]) + 1 if F else 1}\t{F}",
        "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in names).rstrip("\t"),
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(N)),
        "",
    ]
    for k in range(F):
        vals = "\t".join("" if not np.isfinite(v) else f"{v:.6f}" for v in data[k].reshape(-1))
        lines.append(f"{int(frames[k]) + 1}\t{frames[k] / fps:.6f}\t{vals}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def read_trc(path, *, up: str = "Y") -> tuple[dict, np.ndarray, float]:
    """Read a TRC file: ({name: (F, 3) metres, world}, frame numbers (F,) from 0, fps)."""
    path = Path(path)
    try:
        rows = path.read_text().splitlines()
    except OSError as exc:
        raise OpenSimFileError(f"{path}: cannot read ({exc})") from exc
    if len(rows) < 5 or not rows[0].startswith("PathFileType"):
        raise OpenSimFileError(f"{path}: line 1: not a TRC file (no PathFileType header)")
    keys = rows[1].split("\t")
    vals = rows[2].split("\t")
    meta = dict(zip(keys, vals))
    try:
        fps = float(meta["DataRate"])
        units = meta.get("Units", "m").strip()
    except (KeyError, ValueError) as exc:
        raise OpenSimFileError(f"{path}: line 3: bad DataRate/Units ({exc})") from exc
    names = [n for n in rows[3].split("\t")[2:] if n.strip()]
    scale = {"m": 1.0, "mm": 1e-3}.get(units)
    if scale is None:
        raise OpenSimFileError(f"{path}: line 3: unknown Units {units!r} (m or mm)")
    frames, data = [], []
    for ln, row in enumerate(rows[5:], start=6):
        if not row.strip():
            continue
        parts = row.split("\t")
        if len(parts) < 2 + 3 * len(names):
            parts += [""] * (2 + 3 * len(names) - len(parts))
        try:
            frames.append(int(float(parts[0])) - 1)
            data.append([float(p) if p.strip() else np.nan for p in parts[2 : 2 + 3 * len(names)]])
        except ValueError as exc:
            raise OpenSimFileError(f"{path}: line {ln}: {exc}") from exc
    arr = np.array(data, np.float64).reshape(len(data), len(names), 3) * scale
    arr = arr @ _rotation(up)  # inverse of the write rotation (orthogonal)
    return {n: arr[:, i] for i, n in enumerate(names)}, np.array(frames, int), fps


def write_mot(path, columns: dict, fps: float, *, frames=None, in_degrees: bool = True) -> Path:
    """Write ``{name: (F,)}`` coordinates as an OpenSim ``.mot`` storage file (time column
    from ``frames / fps``)."""
    path = Path(path)
    names = list(columns)
    data = np.stack([np.asarray(columns[n], np.float64) for n in names], axis=1) if names else np.zeros((0, 0))
    F = data.shape[0]
    frames = np.arange(F) if frames is None else np.asarray(frames)
    head = [path.stem, "version=1", f"nRows={F}", f"nColumns={len(names) + 1}",
            f"inDegrees={'yes' if in_degrees else 'no'}", "endheader", "time\t" + "\t".join(names)]
    body = [f"{frames[k] / fps:.6f}\t" + "\t".join(f"{v:.6f}" for v in data[k]) for k in range(F)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(head + body) + "\n")
    return path


def read_mot(path) -> tuple[dict, np.ndarray, bool]:
    """Read a ``.mot``/``.sto`` file: ({name: (F,)}, time (F,), in_degrees)."""
    path = Path(path)
    try:
        rows = path.read_text().splitlines()
    except OSError as exc:
        raise OpenSimFileError(f"{path}: cannot read ({exc})") from exc
    try:
        end = next(i for i, r in enumerate(rows) if r.strip().lower() == "endheader")
    except StopIteration:
        raise OpenSimFileError(f"{path}: no 'endheader' line; not an OpenSim storage file") from None
    in_deg = any(r.strip().lower() == "indegrees=yes" for r in rows[:end])
    names = rows[end + 1].split("\t")
    data = []
    for ln, row in enumerate(rows[end + 2 :], start=end + 3):
        if not row.strip():
            continue
        try:
            data.append([float(v) for v in row.split("\t")])
        except ValueError as exc:
            raise OpenSimFileError(f"{path}: line {ln}: {exc}") from exc
    arr = np.array(data, np.float64).reshape(len(data), len(names))
    return {n: arr[:, i] for i, n in enumerate(names[1:], start=1)}, arr[:, 0], in_deg
