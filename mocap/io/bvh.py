"""BVH motion files: reader, forward kinematics, writer.

Our own parser for the Biovision Hierarchy format: a ``HIERARCHY`` section (one ``ROOT``,
nested ``JOINT`` blocks and ``End Site`` leaves, each with an ``OFFSET`` and, for joints, a
``CHANNELS`` list in any order and count) followed by a ``MOTION`` section (``Frames:``,
``Frame Time:`` and one line of channel values per frame). Anything that does not parse
raises :class:`BVHError` with the file name and line number.

Conventions (those of the format, kept as read):

- Lengths are in the file's own unit (centimetres, inches or the CMU ASF unit of
  ``0.45`` inch are all common) and in the file's own frame (usually Y up). Converting to
  metres, Z up is the job of :func:`mocap.model.retarget.bvh_to_centres`.
- Rotation channels are degrees. A joint whose channels read ``Zrotation Xrotation
  Yrotation`` has the local rotation ``R = Rz(z) @ Rx(x) @ Ry(y)`` (the listed order,
  multiplied left to right), and a point ``p`` of the joint's frame sits at
  ``offset + position_channels + R @ p`` in its parent's frame.
- Position channels may appear on any joint; they add to the joint's ``OFFSET``.

:func:`write_bvh` writes any :class:`BVHMotion`; :meth:`BVHMotion.from_local_rotations`
builds one from a generic skeleton (names, parents, offsets, a rotation order, per-frame
root translation and per-joint local rotation matrices), which is how tracking results
become BVH files.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "BVHError",
    "BVHMotion",
    "read_bvh",
    "write_bvh",
    "euler_to_matrix",
    "matrix_to_euler",
    "CHANNEL_NAMES",
]

#: the six channel names BVH knows, in their canonical spelling
CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CANONICAL = {name.lower(): name for name in CHANNEL_NAMES}
_AXIS = {"X": 0, "Y": 1, "Z": 2}
_TOKEN = re.compile(r"[{}]|[^\s{}]+")


class BVHError(ValueError):
    """A BVH file (or a skeleton given to the writer) that cannot be read or written."""


@dataclass
class BVHMotion:
    """A BVH skeleton and its motion, as stored in the file.

    Joints are in file order (depth first), so every parent comes before its children.
    """

    joint_names: list[str]  # (J,) joint names, file order
    parents: np.ndarray  # (J,) int32, parent joint index, -1 for the root
    offsets: np.ndarray  # (J, 3) float64, OFFSET of each joint in its parent's frame, file units
    channels: list[tuple[str, ...]]  # (J,) canonical channel names of each joint, file order
    end_parents: np.ndarray  # (E,) int32, joint that carries each End Site
    end_offsets: np.ndarray  # (E, 3) float64, End Site OFFSET in its joint's frame, file units
    frame_time: float  # seconds per frame
    motion: np.ndarray  # (F, C) float64, channel values per frame (degrees / file units)
    source: str = field(default="<memory>")  # file the motion came from, for messages

    # ------------------------------------------------------------------ sizes
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def end_site_names(self) -> list[str]:
        """``<joint>_End`` for each End Site (a numeric suffix if a joint carries several)."""
        names, seen = [], {}
        for p in self.end_parents:
            base = f"{self.joint_names[p]}_End"
            k = seen.get(base, 0)
            seen[base] = k + 1
            names.append(base if k == 0 else f"{base}{k + 1}")
        return names

    def channel_start(self) -> np.ndarray:
        """(J,) int64: the motion column of each joint's first channel."""
        counts = np.array([len(c) for c in self.channels], dtype=np.int64)
        return np.concatenate([[0], np.cumsum(counts)[:-1]])

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"{self.source}: no joint named {name!r}; joints: {self.joint_names}") from None

    # ------------------------------------------------------------------ kinematics
    def local_transforms(self, frames=None) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame local rotation (F, J, 3, 3) and translation (F, J, 3) of every joint.

        ``frames`` (optional index array or slice) selects frames before computing.
        """
        data = self.motion if frames is None else self.motion[frames]
        data = np.atleast_2d(data)
        n = data.shape[0]
        R = np.broadcast_to(np.eye(3), (n, self.n_joints, 3, 3)).copy()
        t = np.broadcast_to(self.offsets, (n, self.n_joints, 3)).copy()
        for j, (start, chans) in enumerate(zip(self.channel_start(), self.channels)):
            for c, name in enumerate(chans):
                values = data[:, start + c]
                axis = _AXIS[name[0]]
                if name.endswith("position"):
                    t[:, j, axis] += values
                else:
                    R[:, j] = R[:, j] @ _axis_rotation(axis, np.deg2rad(values))
        return R, t

    def world_transforms(self, frames=None) -> tuple[np.ndarray, np.ndarray]:
        """World rotation (F, J, 3, 3) and position (F, J, 3) of every joint, file units."""
        R_loc, t_loc = self.local_transforms(frames)
        R = np.empty_like(R_loc)
        p = np.empty_like(t_loc)
        for j, parent in enumerate(self.parents):
            if parent < 0:
                R[:, j] = R_loc[:, j]
                p[:, j] = t_loc[:, j]
            else:
                R[:, j] = R[:, parent] @ R_loc[:, j]
                p[:, j] = p[:, parent] + np.einsum("fab,fb->fa", R[:, parent], t_loc[:, j])
        return R, p

    def world_positions(self, frames=None, *, end_sites: bool = False) -> np.ndarray:
        """Joint positions (F, J, 3) in file units and frame (forward kinematics).

        With ``end_sites=True`` the End Sites follow the joints: (F, J + E, 3), named by
        ``joint_names + end_site_names``.
        """
        R, p = self.world_transforms(frames)
        if not end_sites or len(self.end_parents) == 0:
            return p
        ep = self.end_parents
        ends = p[:, ep] + np.einsum("feab,eb->fea", R[:, ep], self.end_offsets)
        return np.concatenate([p, ends], axis=1)

    def rest_positions(self, *, end_sites: bool = False) -> np.ndarray:
        """Joint (and End Site) positions of the skeleton with all channels zero, (J[+E], 3)."""
        zero = BVHMotion(
            self.joint_names, self.parents, self.offsets, self.channels, self.end_parents,
            self.end_offsets, self.frame_time, np.zeros((1, self.n_channels)), self.source,
        )
        return zero.world_positions(end_sites=end_sites)[0]

    # ------------------------------------------------------------------ building
    @classmethod
    def from_local_rotations(
        cls,
        joint_names,
        parents,
        offsets,
        *,
        root_translation,
        rotations,
        frame_time: float,
        order: str = "ZXY",
        end_parents=(),
        end_offsets=None,
    ) -> "BVHMotion":
        """Build a motion from a generic skeleton and per-frame local rotations.

        ``joint_names`` (J,), ``parents`` (J,) with -1 for the root (parents before
        children), ``offsets`` (J, 3) rest offsets in the parent's frame (file units),
        ``root_translation`` (F, 3) root position per frame (file units, written as the
        root's position channels after subtracting its offset), ``rotations`` (F, J, 3, 3)
        each joint's rotation relative to its parent's frame, ``order`` the Euler order of
        the rotation channels (three distinct axes, e.g. "ZXY", "XYZ"), ``end_parents`` (E,)
        and ``end_offsets`` (E, 3) optional End Sites. Euler angles are unwrapped over
        frames so they do not jump by 360 degrees.
        """
        names = [str(n) for n in joint_names]
        parents = np.asarray(parents, dtype=np.int32)
        offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
        trans = np.asarray(root_translation, dtype=np.float64)
        rot = np.asarray(rotations, dtype=np.float64)
        J = len(names)
        order = _check_order(order)
        if parents.shape != (J,) or offsets.shape != (J, 3):
            raise BVHError(
                f"skeleton has {J} names but parents {parents.shape} and offsets {offsets.shape};"
                " give one parent index and one 3-vector offset per joint"
            )
        roots = np.flatnonzero(parents < 0)
        if roots.tolist() != [0] or np.any(parents[1:] >= np.arange(1, J)):
            raise BVHError(
                "skeleton parents must have exactly one root at index 0 and every parent before"
                f" its child; got parents {parents.tolist()}"
            )
        F = rot.shape[0] if rot.ndim == 4 else -1
        if rot.shape != (F, J, 3, 3) or trans.shape != (F, 3):
            raise BVHError(
                f"rotations must be (F, {J}, 3, 3) and root_translation (F, 3); got"
                f" {rot.shape} and {trans.shape}"
            )
        if not frame_time > 0:
            raise BVHError(f"frame_time must be positive seconds, got {frame_time}")
        euler = np.rad2deg(np.unwrap(np.deg2rad(matrix_to_euler(rot, order)), axis=0))
        channels = [tuple(f"{a}position" for a in "XYZ") + tuple(f"{a}rotation" for a in order)]
        channels += [tuple(f"{a}rotation" for a in order)] * (J - 1)
        cols = [trans - offsets[0], euler[:, 0]] + [euler[:, j] for j in range(1, J)]
        motion = np.concatenate(cols, axis=1)
        end_parents = np.asarray(end_parents, dtype=np.int32).reshape(-1)
        end_offsets = (
            np.zeros((0, 3)) if end_offsets is None else np.asarray(end_offsets, np.float64).reshape(-1, 3)
        )
        if end_offsets.shape[0] != end_parents.shape[0] or np.any((end_parents < 0) | (end_parents >= J)):
            raise BVHError(
                f"end_parents {end_parents.tolist()} and end_offsets {end_offsets.shape} must pair up"
                f" one joint index in [0, {J}) with one 3-vector offset"
            )
        return cls(names, parents, offsets, channels, end_parents, end_offsets, float(frame_time), motion)


# ---------------------------------------------------------------------- rotations
def _axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about a coordinate axis by ``angle`` radians."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def _check_order(order: str) -> str:
    order = str(order).upper()
    if len(order) != 3 or set(order) != {"X", "Y", "Z"}:
        raise BVHError(f"rotation order must name X, Y and Z once each (e.g. 'ZXY'), got {order!r}")
    return order


def euler_to_matrix(angles_deg, order: str = "ZXY") -> np.ndarray:
    """``R = R_a(angles[0]) @ R_b(angles[1]) @ R_c(angles[2])`` for ``order = "abc"``.

    ``angles_deg`` (..., 3) in degrees, in the order's sequence. Returns (..., 3, 3).
    """
    order = _check_order(order)
    angles = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    R = _axis_rotation(_AXIS[order[0]], angles[..., 0])
    for k in (1, 2):
        R = R @ _axis_rotation(_AXIS[order[k]], angles[..., k])
    return R


def matrix_to_euler(R, order: str = "ZXY") -> np.ndarray:
    """Inverse of :func:`euler_to_matrix`: angles (..., 3) in degrees, middle angle in [-90, 90]."""
    order = _check_order(order)
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    i, j, k = (_AXIS[a] for a in order)
    # +1 for cyclic orders (XYZ, YZX, ZXY), -1 for the others
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    b = np.arcsin(np.clip(s * R[..., i, k], -1.0, 1.0))
    a = np.arctan2(-s * R[..., j, k], R[..., k, k])
    c = np.arctan2(-s * R[..., i, j], R[..., i, i])
    # at the singularity (|b| = 90 deg) only a combination of a and c is defined: set c = 0
    # and read a from R_i(a) = R @ R_j(b)^T
    lock = np.abs(R[..., i, k]) > 1.0 - 1e-12
    if np.any(lock):
        Ri = R[lock] @ np.swapaxes(_axis_rotation(j, b[lock]), -1, -2)
        j2, k2 = (i + 1) % 3, (i + 2) % 3
        a = a.copy()
        c = c.copy()
        a[lock] = np.arctan2(Ri[..., k2, j2], Ri[..., j2, j2])
        c[lock] = 0.0
    return np.rad2deg(np.stack([a, b, c], axis=-1)).reshape(batch + (3,))


# ---------------------------------------------------------------------- reading
class _Tokens:
    """Whitespace / brace tokens of the HIERARCHY section with their line numbers."""

    def __init__(self, lines: list[str], start: int, path: str):
        self.items: list[tuple[str, int]] = []
        self.path = path
        self.end_line = start
        self.motion_line: int | None = None  # 1-based line of MOTION, None if absent
        for n, line in enumerate(lines[start:], start=start + 1):
            words = _TOKEN.findall(line)
            if words and words[0].upper() == "MOTION":
                self.motion_line = n
                break
            self.items.extend((w, n) for w in words)
            self.end_line = n
        self.pos = 0

    def error(self, msg: str, line: int | None = None) -> BVHError:
        if line is None:
            line = self.items[min(self.pos, len(self.items) - 1)][1] if self.items else self.end_line
        return BVHError(f"{self.path}, line {line}: {msg}")

    def peek(self) -> tuple[str, int] | None:
        return self.items[self.pos] if self.pos < len(self.items) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.error(f"file ends where {what} was expected (missing '}}' or MOTION?)", self.end_line)
        tok = self.items[self.pos]
        self.pos += 1
        return tok

    def expect(self, word: str) -> int:
        tok, line = self.next(f"'{word}'")
        if tok.upper() != word.upper():
            raise self.error(f"expected '{word}', found {tok!r}", line)
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            return float(tok)
        except ValueError:
            raise self.error(f"{what} must be a number, found {tok!r}", line) from None


def _parse_offset(tok: _Tokens) -> np.ndarray:
    tok.expect("OFFSET")
    return np.array([tok.number(f"OFFSET {a} value") for a in "xyz"])


def _parse_channels(tok: _Tokens, joint: str) -> tuple[str, ...]:
    line = tok.expect("CHANNELS")
    count_tok, count_line = tok.next("the channel count")
    try:
        count = int(count_tok)
    except ValueError:
        raise tok.error(f"CHANNELS of joint {joint!r} must start with a count, found {count_tok!r}", count_line) from None
    if count < 0 or count > 6:
        raise tok.error(f"joint {joint!r} declares {count} channels; a joint has 0 to 6", count_line)
    names = []
    for k in range(count):
        item = tok.peek()
        if item is None or item[0].lower() not in _CANONICAL:
            found = "end of file" if item is None else repr(item[0])
            raise tok.error(
                f"joint {joint!r} declares CHANNELS {count} but has only {k} channel names"
                f" (found {found}; names are {', '.join(CHANNEL_NAMES)})",
                line,
            )
        names.append(_CANONICAL[tok.next("a channel name")[0].lower()])
    nxt = tok.peek()
    if nxt is not None and nxt[0].lower() in _CANONICAL:
        raise tok.error(f"joint {joint!r} declares CHANNELS {count} but lists more channel names", line)
    if len(set(names)) != len(names):
        raise tok.error(f"joint {joint!r} lists a channel twice: {' '.join(names)}", line)
    return tuple(names)


def _parse_joint(tok: _Tokens, name: str, parent: int, out: dict) -> None:
    index = len(out["names"])
    if name in out["names"]:
        raise tok.error(f"joint name {name!r} is used twice")
    out["names"].append(name)
    out["parents"].append(parent)
    out["offsets"].append(None)
    out["channels"].append(None)
    tok.expect("{")
    offset = _parse_offset(tok)
    out["offsets"][index] = offset
    nxt = tok.peek()
    out["channels"][index] = _parse_channels(tok, name) if nxt and nxt[0].upper() == "CHANNELS" else ()
    while True:
        word, line = tok.next(f"JOINT, End Site or '}}' closing joint {name!r}")
        key = word.upper()
        if key == "}":
            return
        if key == "JOINT":
            child, _ = tok.next("a joint name")
            if child in "{}":
                raise tok.error("JOINT needs a name before '{'", line)
            _parse_joint(tok, child, index, out)
        elif key == "END":
            tok.expect("Site")
            tok.expect("{")
            out["end_parents"].append(index)
            out["end_offsets"].append(_parse_offset(tok))
            tok.expect("}")
        else:
            raise tok.error(f"expected JOINT, End Site or '}}' inside joint {name!r}, found {word!r}", line)


def read_bvh(path) -> BVHMotion:
    """Read a BVH file into a :class:`BVHMotion` (file units, file frame, degrees)."""
    path = Path(path)
    name = os.fspath(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise BVHError(f"{name}: cannot read BVH file ({exc.strerror}); check the path") from exc
    lines = text.splitlines()
    first = next((n for n, line in enumerate(lines) if line.strip()), None)
    if first is None or lines[first].split()[0].upper() != "HIERARCHY":
        raise BVHError(f"{name}, line {1 if first is None else first + 1}: a BVH file starts with HIERARCHY")
    tok = _Tokens(lines, first + 1, name)
    out = {"names": [], "parents": [], "offsets": [], "channels": [], "end_parents": [], "end_offsets": []}
    word, line = tok.next("ROOT")
    if word.upper() != "ROOT":
        raise tok.error(f"expected ROOT after HIERARCHY, found {word!r}", line)
    root, _ = tok.next("the root joint name")
    _parse_joint(tok, root, -1, out)
    extra = tok.peek()
    if extra is not None:
        what = "a second ROOT (only one skeleton per file is supported)" if extra[0].upper() == "ROOT" else repr(extra[0])
        raise tok.error(f"unexpected {what} after the root joint's closing '}}'", extra[1])
    if tok.motion_line is None:
        raise BVHError(f"{name}, line {len(lines)}: no MOTION section after the hierarchy")
    motion_line = tok.motion_line  # 0-based index of the line after MOTION
    channels = out["channels"]
    n_channels = sum(len(c) for c in channels)

    def header(n: int, key: str) -> tuple[str, int]:
        while n < len(lines) and not lines[n].strip():
            n += 1
        if n >= len(lines):
            raise BVHError(f"{name}, line {n}: file ends before '{key}'")
        text_line = lines[n].strip()
        if not text_line.lower().startswith(key.lower()):
            raise BVHError(f"{name}, line {n + 1}: expected '{key}', found {text_line[:40]!r}")
        return text_line[len(key):].strip(), n + 1

    value, n = header(motion_line, "Frames:")
    try:
        n_frames = int(value)
    except ValueError:
        raise BVHError(f"{name}, line {n}: 'Frames:' needs a whole number, found {value!r}") from None
    if n_frames < 0:
        raise BVHError(f"{name}, line {n}: negative frame count {n_frames}")
    value, n = header(n, "Frame Time:")
    try:
        frame_time = float(value)
    except ValueError:
        raise BVHError(f"{name}, line {n}: 'Frame Time:' needs seconds per frame, found {value!r}") from None
    if not frame_time > 0:
        raise BVHError(f"{name}, line {n}: 'Frame Time:' must be positive, found {frame_time}")

    motion = np.empty((n_frames, n_channels))
    frame = 0
    for k in range(n, len(lines)):
        words = lines[k].split()
        if not words:
            continue
        if frame >= n_frames:
            raise BVHError(
                f"{name}, line {k + 1}: more frame lines than 'Frames: {n_frames}'; fix the count"
            )
        if len(words) != n_channels:
            raise BVHError(
                f"{name}, line {k + 1}: frame {frame} has {len(words)} values but the hierarchy"
                f" declares {n_channels} channels"
            )
        try:
            motion[frame] = np.array(words, dtype=np.float64)
        except ValueError:
            bad = next(w for w in words if not _is_number(w))
            raise BVHError(f"{name}, line {k + 1}: frame {frame} has a non-numeric value {bad!r}") from None
        frame += 1
    if frame < n_frames:
        raise BVHError(
            f"{name}, line {len(lines)}: file ends after {frame} frames but 'Frames: {n_frames}'"
            " was declared"
        )
    return BVHMotion(
        joint_names=out["names"],
        parents=np.array(out["parents"], dtype=np.int32),
        offsets=np.array(out["offsets"], dtype=np.float64).reshape(-1, 3),
        channels=channels,
        end_parents=np.array(out["end_parents"], dtype=np.int32),
        end_offsets=np.array(out["end_offsets"], dtype=np.float64).reshape(-1, 3),
        frame_time=frame_time,
        motion=motion,
        source=name,
    )


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


# ---------------------------------------------------------------------- writing
def _fmt(x: float, precision: int | None) -> str:
    if precision is None:
        return repr(float(x))
    text = f"{x:.{precision}f}"
    return "0" if float(text) == 0.0 else text.rstrip("0").rstrip(".")


def write_bvh(path, motion: BVHMotion, *, precision: int | None = 6) -> None:
    """Write ``motion`` as a BVH file.

    ``precision``: decimals of every number; ``None`` writes the shortest text that reads
    back to the same float64 exactly (bigger files).
    """
    J = motion.n_joints
    parents = np.asarray(motion.parents)
    if motion.motion.ndim != 2 or motion.motion.shape[1] != motion.n_channels:
        raise BVHError(
            f"motion has shape {motion.motion.shape} but the channels add up to {motion.n_channels} columns"
        )
    children: list[list[int]] = [[] for _ in range(J)]
    for j in range(1, J):
        children[parents[j]].append(j)
    ends: list[list[int]] = [[] for _ in range(J)]
    for e, p in enumerate(motion.end_parents):
        ends[p].append(e)
    # the file order must match the motion columns: depth first, children in index order
    order = []

    def visit(j):
        order.append(j)
        for c in children[j]:
            visit(c)

    visit(0)
    if order != list(range(J)):
        raise BVHError("joints must be in depth-first order (as read) so the motion columns line up")

    out: list[str] = ["HIERARCHY"]

    def vec(v) -> str:
        return " ".join(_fmt(x, precision) for x in v)

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {motion.joint_names[j]}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET {vec(motion.offsets[j])}")
        chans = motion.channels[j]
        out.append(f"{pad}\tCHANNELS {len(chans)}" + "".join(" " + c for c in chans))
        for c in children[j]:
            emit(c, depth + 1)
        for e in ends[j]:
            out.append(f"{pad}\tEnd Site")
            out.append(pad + "\t{")
            out.append(f"{pad}\t\tOFFSET {vec(motion.end_offsets[e])}")
            out.append(pad + "\t}")
        out.append(pad + "}")

    emit(0, 0)
    out.append("MOTION")
    out.append(f"Frames: {motion.n_frames}")
    out.append(f"Frame Time: {_fmt(motion.frame_time, None if precision is None else max(precision, 8))}")
    for row in motion.motion:
        out.append(vec(row))
    Path(path).write_text("\n".join(out) + "\n", encoding="utf-8")
