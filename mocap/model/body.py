"""Articulated free-form surface models (paper sections 3.2 and 4.2) and their NumPy posing.

A :class:`BodyModel` is a triangle mesh whose nodes hang on kinematic chains of revolute
joints. Every joint is one revolute degree of freedom with a rest twist
``xi_j = (a_j, -a_j x q_j)`` (axis ``a_j`` through point ``q_j``, both at the rest pose).
The pose is the root motion ``M`` (4x4) and the joint angles ``theta`` (J,) in radians.

Posing is the product of exponentials with rest twists (3.9, 3.11)::

    T_pre[j]  = T_post[joint_parent[j]]            (M when joint_parent[j] == -1)
    T_post[j] = T_pre[j] @ exp(theta_j xi_j)
    X         = sum_k w_k T_post[segment_joint[s_k]] @ (X_rest + morph offsets)

so a joint axis at the current pose is the rest axis moved by the transform of its parent
chain, ``a'_j = R_pre[j] a_j``, ``q'_j = T_pre[j] q_j`` -- the paper's joint transformation
(4.21). Morphs (4.23-4.28) add vertex and joint-point offsets whose amount is steered by a
joint angle; see :class:`Morph`.

Three-axis joints (shoulders; hips; spine and neck in ``full_body``) are three consecutive
joints sharing one point with orthonormal, right-handed rest axes ``a1 x a2 = a3``
(``joint_group``). Their local rotation is ``R_a1(t1) R_a2(t2) R_a3(t3) = B Rx Ry Rz B^T``
with ``B = [a1 a2 a3]``. A solver linearises them with the three rest axes moved by the
transform *before* the group (``solver_axes``) and :func:`apply_update` composes the
increment as an exponential map and converts back to the three angles, so the update never
meets gimbal lock (the decomposition picks the branch nearest the previous angles).
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import zipfile
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from mocap.geometry import exp_so3, exp_twist

__all__ = [
    "BodyModel",
    "Morph",
    "Posed",
    "ModelError",
    "PoseError",
    "MORPH_WEIGHTINGS",
    "CENTRE_NAMES",
    "load_model",
    "available_models",
    "pose",
    "apply_update",
    "centres_dict",
    "morph_amounts",
    "weighting_function",
    "interpolate_surfaces",
    "rbf_weights",
    "group_rotation",
    "group_angles",
]

MORPH_WEIGHTINGS = ("linear", "sqrt", "square")

# the named joint centres a model reports when it has them (DESIGN section 6)
CENTRE_NAMES = (
    "pelvis", "spine", "neck", "head",
    "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
    "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle",
)

_BUILTIN_FILE = "models.npz"
_BUILTIN_NAMES = ("upper_torso", "lower_body", "full_body")
_RESOLUTIONS = ("paper", "full")
_SKINNINGS = ("rigid", "blend")
_FORMAT_VERSION = 1


class ModelError(ValueError):
    """A model name, file or definition that cannot be used; the message says what to do."""


class PoseError(ValueError):
    """A pose (root motion, joint angles or update) that cannot be used: wrong shape or not finite."""


# --------------------------------------------------------------------------------------
# containers


@dataclass
class Morph:
    """One pose-steered morph (paper 4.2): offsets blended in with amount ``weighting(t)``,
    ``t = clip((theta[dof] - angle_range[0]) / (angle_range[1] - angle_range[0]), 0, 1)``.

    A global interpolation between two surfaces of the same topology (4.23-4.26) is the
    vertex offset ``F2 - F1``; a local radial-basis morph (4.27, 4.28) is an offset that is
    non-zero near its centre only; a joint migration moves joint points (``joint_offset``).
    """

    name: str  #: morph name, e.g. "l_shoulder_bulge"
    vertex_offset: np.ndarray  #: (V, 3) float32, metres, rest-frame offset at full amount
    joint_offset: np.ndarray  #: (J, 3) float32, metres, rest-frame offset of joint points
    dof: int  #: index into the joints (theta) of the angle that steers the morph
    angle_range: np.ndarray  #: (2,) float32, radians: angles mapped to t = 0 and t = 1
    weighting: str = "linear"  #: omega(t): "linear" (t), "sqrt" (sqrt t) or "square" (t^2)


@dataclass
class BodyModel:
    """An articulated free-form surface model (rest pose, metres, Z up, subject facing -Y,
    subject's left = +X, feet at z = 0)."""

    name: str  #: model name, e.g. "upper_torso"
    resolution: str  #: "paper" (decimated, ~3,500 nodes) or "full"
    rest_vertices: np.ndarray  #: (V, 3) float32, metres, rest pose
    faces: np.ndarray  #: (F, 3) int32, counter-clockwise seen from outside
    segment_names: list  #: (S,) str, rigid body parts
    vertex_segment: np.ndarray  #: (V,) int32, dominant segment of each vertex
    skin_index: np.ndarray  #: (V, 4) int32, segments of the blend weights (unused: 0)
    skin_weight: np.ndarray  #: (V, 4) float32, blend weights, rows sum to 1 (unused: 0)
    joint_names: list  #: (J,) str, one revolute DOF each, e.g. "l_elbow_flex"
    joint_parent: np.ndarray  #: (J,) int32, preceding joint in the chain, -1 = root motion M
    joint_axis: np.ndarray  #: (J, 3) float32, unit rest axis
    joint_point: np.ndarray  #: (J, 3) float32, metres, a rest point on the axis
    joint_limits: np.ndarray  #: (J, 2) float32, radians, (lo, hi) on theta
    joint_group: np.ndarray  #: (J,) int32, first joint of a three-axis group, else own index
    joint_rest_angle: np.ndarray  #: (J,) float32, radians, anatomical angle at theta = 0
    segment_joint: np.ndarray  #: (S,) int32, last joint moving the segment, -1 = M only
    chain: np.ndarray  #: (S, max_chain) int32, joints from the root to segment_joint, -1 padded
    centre_names: list  #: (N,) str, named joint centres (subset of CENTRE_NAMES)
    centre_rest: np.ndarray  #: (N, 3) float32, metres, rest positions
    centre_segment: np.ndarray  #: (N,) int32, segment carrying each centre rigidly
    centre_joint: np.ndarray  #: (N,) int32, joint whose point is the centre (morph offsets), -1
    face_open: np.ndarray  #: (F,) bool, faces touching a rim made by cutting the mesh
    morphs: list = field(default_factory=list)  #: list[Morph], pose-steered morphs
    source_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  #: (3,) float64, metres, shift after the MakeHuman unit/axis conversion
    skinning: str = "blend"  #: "rigid" (one-hot vertex_segment) or "blend" (skin weights)
    notes: str = ""  #: free text: source, conventions

    # ---- derived

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def dof_names(self) -> list:
        return ["root_rx", "root_ry", "root_rz", "root_tx", "root_ty", "root_tz"] + list(self.joint_names)

    @property
    def n_dofs(self) -> int:
        return 6 + self.n_joints

    @property
    def n_vertices(self) -> int:
        return int(self.rest_vertices.shape[0])

    @property
    def n_segments(self) -> int:
        return len(self.segment_names)

    @property
    def joint_twists(self) -> np.ndarray:
        """(J, 6) float64 rest twists (a, -a x q) in the order of (3.8)."""
        a = self.joint_axis.astype(np.float64)
        return np.concatenate([a, -np.cross(a, self.joint_point.astype(np.float64))], axis=1)

    @property
    def groups(self) -> list:
        """First joint index of every three-axis group."""
        return [int(j) for j in range(self.n_joints) if self.joint_group[j] == j and
                j + 1 < self.n_joints and self.joint_group[j + 1] == j]

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise ModelError(f"model {self.name!r} has no joint {name!r}; joints: {', '.join(self.joint_names)}") from None

    def segment_index(self, name: str) -> int:
        try:
            return self.segment_names.index(name)
        except ValueError:
            raise ModelError(f"model {self.name!r} has no segment {name!r}; segments: {', '.join(self.segment_names)}") from None

    def effective_skin(self) -> tuple[np.ndarray, np.ndarray]:
        """(index (V, K) int32, weight (V, K) float32) used for posing: one-hot of
        ``vertex_segment`` (K = 1) for rigid skinning, the blend weights (K = 4) otherwise."""
        if self.skinning == "rigid":
            return self.vertex_segment[:, None].astype(np.int32), np.ones((self.n_vertices, 1), np.float32)
        return self.skin_index, self.skin_weight

    def with_skinning(self, kind: str) -> "BodyModel":
        """A copy that poses with ``kind`` skinning ("rigid" or "blend"); arrays are shared."""
        if kind not in _SKINNINGS:
            raise ModelError(f"skinning must be one of {_SKINNINGS}, got {kind!r}")
        return dataclasses.replace(self, skinning=kind)

    def descendants(self, joint: int) -> np.ndarray:
        """(J,) bool: joints whose chain contains ``joint`` (itself included)."""
        out = np.zeros(self.n_joints, bool)
        for j in range(self.n_joints):
            k = j
            while k >= 0:
                if k == joint:
                    out[j] = True
                    break
                k = int(self.joint_parent[k])
        return out

    def joint_chains(self) -> np.ndarray:
        """(J, max_depth) int32: each joint's chain from the root to itself, -1 padded."""
        chains = []
        for j in range(self.n_joints):
            c, k = [], j
            while k >= 0:
                c.append(k)
                k = int(self.joint_parent[k])
            chains.append(c[::-1])
        depth = max([len(c) for c in chains] + [1])
        out = np.full((self.n_joints, depth), -1, np.int32)
        for j, c in enumerate(chains):
            out[j, : len(c)] = c
        return out

    def validate(self) -> None:
        """Raise :class:`ModelError` when the arrays are inconsistent."""
        V, J, S, N = self.n_vertices, self.n_joints, self.n_segments, len(self.centre_names)
        shapes = {
            "rest_vertices": (self.rest_vertices, (V, 3)),
            "vertex_segment": (self.vertex_segment, (V,)),
            "skin_index": (self.skin_index, (V, 4)),
            "skin_weight": (self.skin_weight, (V, 4)),
            "joint_parent": (self.joint_parent, (J,)),
            "joint_axis": (self.joint_axis, (J, 3)),
            "joint_point": (self.joint_point, (J, 3)),
            "joint_limits": (self.joint_limits, (J, 2)),
            "joint_group": (self.joint_group, (J,)),
            "joint_rest_angle": (self.joint_rest_angle, (J,)),
            "segment_joint": (self.segment_joint, (S,)),
            "centre_rest": (self.centre_rest, (N, 3)),
            "centre_segment": (self.centre_segment, (N,)),
            "centre_joint": (self.centre_joint, (N,)),
            "face_open": (self.face_open, (self.faces.shape[0],)),
        }
        for key, (arr, shape) in shapes.items():
            if tuple(arr.shape) != shape:
                raise ModelError(f"model {self.name!r}: {key} has shape {arr.shape}, expected {shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.faces.min() < 0 or self.faces.max() >= V:
            raise ModelError(f"model {self.name!r}: faces must be (F, 3) indices into the {V} vertices")
        if np.any(self.joint_parent >= np.arange(J)):
            raise ModelError(f"model {self.name!r}: joint_parent must point to an earlier joint (chain order)")
        if np.any(np.abs(np.linalg.norm(self.joint_axis, axis=1) - 1.0) > 1e-5):
            raise ModelError(f"model {self.name!r}: joint axes must be unit vectors")
        if np.any(self.joint_limits[:, 0] > self.joint_limits[:, 1]):
            raise ModelError(f"model {self.name!r}: joint limits must satisfy lo <= hi")
        if self.chain.shape[0] != S:
            raise ModelError(f"model {self.name!r}: chain must have one row per segment")
        if np.any(np.abs(self.skin_weight.sum(1) - 1.0) > 1e-4):
            raise ModelError(f"model {self.name!r}: skin weight rows must sum to 1")
        if self.skinning not in _SKINNINGS:
            raise ModelError(f"model {self.name!r}: skinning must be one of {_SKINNINGS}")
        for m in self.morphs:
            if m.vertex_offset.shape != (V, 3) or m.joint_offset.shape != (J, 3) or not 0 <= m.dof < J:
                raise ModelError(f"model {self.name!r}: morph {m.name!r} has offsets of the wrong shape or a bad dof")
            if m.weighting not in MORPH_WEIGHTINGS:
                raise ModelError(f"morph {m.name!r}: weighting must be one of {MORPH_WEIGHTINGS}")
        for g in self.groups:
            a1, a2, a3 = self.joint_axis[g : g + 3].astype(np.float64)
            B = np.stack([a1, a2, a3], axis=1)
            if np.abs(B.T @ B - np.eye(3)).max() > 1e-5 or np.abs(np.cross(a1, a2) - a3).max() > 1e-5:
                raise ModelError(f"model {self.name!r}: group {self.joint_names[g]} axes are not orthonormal right-handed")

    # ---- files

    def to_arrays(self, prefix: str = "") -> dict:
        """Flat dict of arrays (the .npz layout); ``prefix`` namespaces the keys."""
        meta = {
            "format_version": _FORMAT_VERSION,
            "name": self.name,
            "resolution": self.resolution,
            "segment_names": list(self.segment_names),
            "joint_names": list(self.joint_names),
            "centre_names": list(self.centre_names),
            "skinning": self.skinning,
            "notes": self.notes,
            "morphs": [
                {"name": m.name, "dof": int(m.dof), "angle_range": [float(x) for x in m.angle_range],
                 "weighting": m.weighting}
                for m in self.morphs
            ],
        }
        out = {prefix + "meta": np.array(json.dumps(meta))}
        for key in _ARRAY_FIELDS:
            out[prefix + key] = np.asarray(getattr(self, key))
        for i, m in enumerate(self.morphs):
            out[prefix + f"morph{i}_vertex_offset"] = m.vertex_offset.astype(np.float32)
            out[prefix + f"morph{i}_joint_offset"] = m.joint_offset.astype(np.float32)
        return out

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "", *, source: str = "<arrays>") -> "BodyModel":
        try:
            meta = json.loads(str(arrays[prefix + "meta"][()]))
            if meta.get("format_version") != _FORMAT_VERSION:
                raise ModelError(f"{source}: model format version {meta.get('format_version')} is not "
                                 f"{_FORMAT_VERSION}; rebuild it with this version of mocap")
            kw = {key: np.asarray(arrays[prefix + key]) for key in _ARRAY_FIELDS}
            morphs = [
                Morph(
                    name=m["name"],
                    vertex_offset=np.asarray(arrays[prefix + f"morph{i}_vertex_offset"], np.float32),
                    joint_offset=np.asarray(arrays[prefix + f"morph{i}_joint_offset"], np.float32),
                    dof=int(m["dof"]),
                    angle_range=np.asarray(m["angle_range"], np.float32),
                    weighting=m["weighting"],
                )
                for i, m in enumerate(meta["morphs"])
            ]
        except ModelError:
            raise
        except (KeyError, ValueError, TypeError, json.JSONDecodeError, zipfile.BadZipFile, OSError) as exc:
            raise ModelError(f"{source}: not a valid mocap model ({type(exc).__name__}: {exc}); "
                             "write model files with BodyModel.save") from None
        model = cls(
            name=meta["name"], resolution=meta["resolution"],
            segment_names=list(meta["segment_names"]), joint_names=list(meta["joint_names"]),
            centre_names=list(meta["centre_names"]), morphs=morphs,
            skinning=meta.get("skinning", "blend"), notes=meta.get("notes", ""),
            **{k: v.astype(_ARRAY_FIELDS[k]) for k, v in kw.items()},
        )
        model.validate()
        return model

    def save(self, path) -> None:
        """Write the model as a compressed .npz (read back with :func:`load_model`)."""
        np.savez_compressed(path, **self.to_arrays())


_ARRAY_FIELDS = {
    "rest_vertices": np.float32, "faces": np.int32, "vertex_segment": np.int32,
    "skin_index": np.int32, "skin_weight": np.float32, "joint_parent": np.int32,
    "joint_axis": np.float32, "joint_point": np.float32, "joint_limits": np.float32,
    "joint_group": np.int32, "joint_rest_angle": np.float32, "segment_joint": np.int32,
    "chain": np.int32, "centre_rest": np.float32, "centre_segment": np.int32,
    "centre_joint": np.int32, "face_open": bool, "source_offset": np.float64,
}


@dataclass
class Posed:
    """A posed model (NumPy reference). Leading pose axis ``B`` present when the input was batched."""

    vertices: np.ndarray  #: ([B,] V, 3) float64, metres, world
    centres: np.ndarray  #: ([B,] N, 3) float64, metres, world, order of model.centre_names
    T_pre: np.ndarray  #: ([B,] J, 4, 4) float64, transform before each joint's own rotation
    T_post: np.ndarray  #: ([B,] J, 4, 4) float64, transform after it (moves the joint's child)
    T_segment: np.ndarray  #: ([B,] S, 4, 4) float64, rigid transform of each segment
    axes: np.ndarray  #: ([B,] J, 3) float64, world joint axes R_pre a_j (4.21)
    points: np.ndarray  #: ([B,] J, 3) float64, metres, world joint points T_pre q_j (morphs in)
    solver_axes: np.ndarray  #: ([B,] J, 3) float64, group axes moved by T_pre of the group's first joint
    morph_amounts: np.ndarray  #: ([B,] n_morphs) float64, omega(t) of each morph


# --------------------------------------------------------------------------------------
# loading

_BUNDLE_CACHE: dict = {}


def available_models() -> list:
    """Names of the built-in models."""
    return list(_BUILTIN_NAMES)


def _bundle():
    if "bundle" not in _BUNDLE_CACHE:
        ref = resources.files("mocap.model") / "data" / _BUILTIN_FILE
        try:
            data = ref.read_bytes()
        except (FileNotFoundError, OSError):
            raise ModelError(f"the built-in model file mocap/model/data/{_BUILTIN_FILE} is missing; "
                             "run `python tools/build_models.py` to build it") from None
        _BUNDLE_CACHE["bundle"] = dict(np.load(io.BytesIO(data), allow_pickle=False))
    return _BUNDLE_CACHE["bundle"]


def load_model(name_or_path, *, resolution: str = "paper", skinning: str = "blend") -> BodyModel:
    """A built-in model ("upper_torso", "lower_body", "full_body") at ``resolution``
    ("paper" or "full"), or a model file written by :meth:`BodyModel.save`.

    ``skinning`` "blend" (linear blend of the MakeHuman weights merged onto the segments) or
    "rigid" (each node on one segment, as in the paper)."""
    if skinning not in _SKINNINGS:
        raise ModelError(f"skinning must be one of {_SKINNINGS}, got {skinning!r}")
    key = str(name_or_path)
    if key in _BUILTIN_NAMES:
        if resolution not in _RESOLUTIONS:
            raise ModelError(f"resolution must be one of {_RESOLUTIONS}, got {resolution!r}")
        cache_key = (key, resolution)
        if cache_key not in _BUNDLE_CACHE:
            _BUNDLE_CACHE[cache_key] = BodyModel.from_arrays(
                _bundle(), prefix=f"{key}/{resolution}/", source=f"built-in model {key}")
        return _BUNDLE_CACHE[cache_key].with_skinning(skinning)
    looks_like_path = os.sep in key or key.endswith(".npz") or os.path.exists(key)
    if not looks_like_path:
        raise ModelError(f"unknown model {key!r}; available models: {', '.join(_BUILTIN_NAMES)} "
                         "(or the path of a file written by BodyModel.save)")
    if not os.path.isfile(key):
        raise ModelError(f"model file {key!r} does not exist; built-in models: {', '.join(_BUILTIN_NAMES)}")
    try:
        with np.load(key, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise ModelError(f"model file {key!r} is corrupt or not a .npz model ({type(exc).__name__}: {exc}); "
                         "write model files with BodyModel.save") from None
    return BodyModel.from_arrays(arrays, source=f"model file {key!r}").with_skinning(skinning)


# --------------------------------------------------------------------------------------
# morph helpers (4.23-4.28)


def weighting_function(t, weighting: str = "linear") -> np.ndarray:
    """omega(t) of (4.25, 4.26) on t in [0, 1]: "linear" t, "sqrt" sqrt(t) (fast start,
    slow end), "square" t^2 (slow start, fast end). omega(0) = 0, omega(1) = 1."""
    t = np.clip(np.asarray(t, np.float64), 0.0, 1.0)
    if weighting == "linear":
        return t
    if weighting == "sqrt":
        return np.sqrt(t)
    if weighting == "square":
        return t * t
    raise ModelError(f"weighting must be one of {MORPH_WEIGHTINGS}, got {weighting!r}")


def interpolate_surfaces(F1, F2, t, weighting: str = "linear") -> np.ndarray:
    """Global interpolation of two surfaces with the same topology (4.23-4.26):
    ``F_t = F1 (1 - omega(t)) + F2 omega(t)``, so ``t = 0`` gives ``F1`` and ``t = 1``
    gives ``F2`` exactly. (The paper writes the weights the other way round; only the
    naming of the ends differs.) ``F1``, ``F2`` (V, 3); ``t`` scalar or (B,) -> ([B,] V, 3)."""
    F1 = np.asarray(F1, np.float64)
    F2 = np.asarray(F2, np.float64)
    if F1.shape != F2.shape:
        raise ModelError(f"interpolate_surfaces: surfaces must have the same shape (same topology), got {F1.shape} and {F2.shape}")
    w = weighting_function(t, weighting)
    w = w.reshape(w.shape + (1,) * F1.ndim)
    # this form gives F1 at omega = 0 and F2 at omega = 1 bit-exactly
    return F1 * (1.0 - w) + F2 * w


def rbf_weights(points, centre, radii, frame=None) -> np.ndarray:
    """Gaussian radial basis function (4.27) at ``points`` (V, 3): the product over the
    three axes of ``frame`` (rows, default identity) of ``exp(-(d . e_i)^2 / r_i^2)`` with
    ``d = x - centre``. (4.27) has two parameter directions; a third axis lets the basis
    be shaped in 3D. ``radii`` (3,) metres. Returns (V,) in (0, 1], 1 at the centre."""
    d = np.asarray(points, np.float64) - np.asarray(centre, np.float64)
    E = np.eye(3) if frame is None else np.asarray(frame, np.float64)
    r = np.asarray(radii, np.float64)
    u = d @ E.T / r
    return np.exp(-np.sum(u * u, axis=-1))


def morph_amounts(model: BodyModel, theta) -> np.ndarray:
    """([B,] n_morphs) float64: omega(t) of every morph at joint angles theta ([B,] J)."""
    theta = np.asarray(theta, np.float64)
    out = np.zeros(theta.shape[:-1] + (len(model.morphs),))
    for i, m in enumerate(model.morphs):
        a0, a1 = float(m.angle_range[0]), float(m.angle_range[1])
        t = (theta[..., m.dof] - a0) / (a1 - a0)
        out[..., i] = weighting_function(t, m.weighting)
    return out


# --------------------------------------------------------------------------------------
# posing (NumPy reference of kernels/kinematics.py)


def _check_pose(model: BodyModel, M, theta):
    M = np.asarray(M, np.float64)
    theta = np.asarray(theta, np.float64)
    if M.shape[-2:] != (4, 4):
        raise PoseError(f"root motion M must be (4, 4) or (B, 4, 4), got {M.shape}")
    if theta.shape[-1:] != (model.n_joints,):
        raise PoseError(f"theta must have {model.n_joints} joint angles for model {model.name!r} "
                        f"(last axis), got shape {theta.shape}")
    if not np.all(np.isfinite(M)):
        raise PoseError("root motion M contains NaN or inf; reset the pose (e.g. to the previous frame)")
    if not np.all(np.isfinite(theta)):
        bad = [model.joint_names[j] for j in np.nonzero(~np.all(np.isfinite(theta.reshape(-1, model.n_joints)), axis=0))[0]]
        raise PoseError(f"theta contains NaN or inf at joints {bad}; reset the pose (e.g. to the previous frame)")
    return M, theta


def _rot_about(axis, point, angle):
    """(R, t) of the rotation by ``angle`` about the line through ``point`` along unit
    ``axis``: exp(angle xi) with xi = (a, -a x q), whose translation is (I - R) q (3.9)."""
    R = exp_so3(axis * angle[..., None])
    t = point - np.einsum("...ij,...j->...i", R, point)
    return R, t


def pose(model: BodyModel, M, theta) -> Posed:
    """Pose ``model`` at root motion ``M`` (4, 4) and joint angles ``theta`` (J,) in
    radians; both may carry a leading pose axis (B, 4, 4) / (B, J). NumPy reference (float64)."""
    M, theta = _check_pose(model, M, theta)
    batched = M.ndim == 3 or theta.ndim == 2
    B = np.broadcast_shapes(M.shape[:-2], theta.shape[:-1])
    M = np.broadcast_to(M, B + (4, 4)).reshape(-1, 4, 4)
    theta = np.broadcast_to(theta, B + (model.n_joints,)).reshape(-1, model.n_joints)
    nb, J = M.shape[0], model.n_joints

    w_morph = morph_amounts(model, theta)  # (nb, nM)
    axis = model.joint_axis.astype(np.float64)
    point = np.broadcast_to(model.joint_point.astype(np.float64), (nb, J, 3)).copy()
    for i, m in enumerate(model.morphs):
        # shoulder-joint migration (4.21 with moving joint points): q_j(theta) = q_j + sum w dq
        point += w_morph[:, i, None, None] * m.joint_offset.astype(np.float64)[None]

    T_pre = np.zeros((nb, J, 4, 4))
    T_post = np.zeros((nb, J, 4, 4))
    for j in range(J):
        p = int(model.joint_parent[j])
        T_pre[:, j] = M if p < 0 else T_post[:, p]
        R, t = _rot_about(axis[j], point[:, j], theta[:, j])
        L = np.zeros((nb, 4, 4))
        L[:, :3, :3], L[:, :3, 3], L[:, 3, 3] = R, t, 1.0
        T_post[:, j] = T_pre[:, j] @ L

    T_seg = np.empty((nb, model.n_segments, 4, 4))
    for s, j in enumerate(model.segment_joint):
        T_seg[:, s] = M if j < 0 else T_post[:, j]

    # vertices: linear blend (or rigid one-hot) of segment transforms
    X = np.broadcast_to(model.rest_vertices.astype(np.float64), (nb, model.n_vertices, 3)).copy()
    for i, m in enumerate(model.morphs):
        X += w_morph[:, i, None, None] * m.vertex_offset.astype(np.float64)[None]
    idx, w = model.effective_skin()
    verts = np.zeros_like(X)
    for k in range(idx.shape[1]):
        Tk = T_seg[:, idx[:, k]]  # (nb, V, 4, 4)
        verts += w[None, :, k, None] * (np.einsum("bvij,bvj->bvi", Tk[..., :3, :3], X) + Tk[..., :3, 3])

    C = np.broadcast_to(model.centre_rest.astype(np.float64), (nb, len(model.centre_names), 3)).copy()
    for n, j in enumerate(model.centre_joint):
        if j >= 0:
            C[:, n] = point[:, j]
    Tc = T_seg[:, model.centre_segment]
    centres = np.einsum("bnij,bnj->bni", Tc[..., :3, :3], C) + Tc[..., :3, 3]

    R_pre = T_pre[..., :3, :3]
    axes = np.einsum("bjik,jk->bji", R_pre, axis)
    points = np.einsum("bjik,bjk->bji", R_pre, point) + T_pre[..., :3, 3]
    R_first = R_pre[:, model.joint_group]
    solver_axes = np.einsum("bjik,jk->bji", R_first, axis)

    def shape(a):
        return a.reshape(B + a.shape[1:]) if batched else a[0]

    return Posed(
        vertices=shape(verts), centres=shape(centres), T_pre=shape(T_pre), T_post=shape(T_post),
        T_segment=shape(T_seg), axes=shape(axes), points=shape(points),
        solver_axes=shape(solver_axes), morph_amounts=shape(w_morph),
    )


def centres_dict(model: BodyModel, posed: Posed) -> dict:
    """{centre name: ([B,] 3) position} of a posed model."""
    return {name: posed.centres[..., n, :] for n, name in enumerate(model.centre_names)}


# --------------------------------------------------------------------------------------
# three-axis groups and the update step


def _orthonormal(axes) -> np.ndarray:
    """Nearest rotation matrix to B = [a1 a2 a3] (the float32 axes are orthonormal to ~1e-8)."""
    U, _, Vt = np.linalg.svd(np.asarray(axes, np.float64).T)
    return U @ Vt


def group_rotation(axes, angles) -> np.ndarray:
    """Local rotation R_a1(t1) R_a2(t2) R_a3(t3) = B Rx(t1) Ry(t2) Rz(t3) B^T of a group:
    axes (3, 3) rows a1, a2, a3; angles (..., 3)."""
    Bm = _orthonormal(axes)
    angles = np.asarray(angles, np.float64)
    R = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3))
    for k in range(3):
        R = R @ exp_so3(Bm[:, k] * angles[..., k, None])
    return R


def _wrap_near(angle, ref):
    return angle + 2.0 * np.pi * np.round((ref - angle) / (2.0 * np.pi))


def group_angles(axes, R, previous=None, limits=None) -> np.ndarray:
    """The three angles of a group's local rotation ``R`` (inverse of :func:`group_rotation`).

    With ``B = [a1 a2 a3]`` (right-handed), ``B^T R B = Rx(t1) Ry(t2) Rz(t3)``. There are two
    solutions (t2 and pi - t2, t1 + pi, t3 + pi); each angle is shifted by 2 pi to lie
    nearest ``previous`` (3,), and the solution nearest ``previous`` is returned -- among
    those inside ``limits`` (3, 2) when any is. At gimbal lock (cos t2 = 0) t1 keeps its
    previous value and t3 takes the remaining rotation. Close to the lock the angles of
    an exact decomposition can jump (only t1 +- t3 is well determined); the rotation
    itself is represented exactly."""
    Bm = _orthonormal(axes)
    Q = Bm.T @ np.asarray(R, np.float64) @ Bm
    prev = np.zeros(3) if previous is None else np.asarray(previous, np.float64)
    s2 = np.clip(Q[0, 2], -1.0, 1.0)
    c2 = np.hypot(Q[0, 0], Q[0, 1])
    if c2 < 1e-12:
        t2 = np.copysign(np.pi / 2, s2)
        t1 = prev[0]
        phi = np.arctan2(Q[1, 0], Q[1, 1])  # s2 = +1: t1 + t3, s2 = -1: t3 - t1
        cands = [np.array([t1, t2, phi - t1 if s2 > 0 else phi + t1])]
    else:
        t2a = np.arctan2(s2, c2)
        t1a = np.arctan2(-Q[1, 2], Q[2, 2])
        t3a = np.arctan2(-Q[0, 1], Q[0, 0])
        cands = [np.array([t1a, t2a, t3a]), np.array([t1a + np.pi, np.pi - t2a, t3a + np.pi])]
    cands = [np.array([_wrap_near(c[k], prev[k]) for k in range(3)]) for c in cands]
    if limits is not None:
        lim = np.asarray(limits, np.float64)
        inside = [c for c in cands if np.all(c >= lim[:, 0] - 1e-9) and np.all(c <= lim[:, 1] + 1e-9)]
        cands = inside or cands
    return min(cands, key=lambda c: float(np.sum((c - prev) ** 2)))


def apply_update(model: BodyModel, M, theta, delta) -> tuple[np.ndarray, np.ndarray]:
    """One solver update: ``delta`` (6 + J,) = [omega(3), v(3), dtheta(J)].

    ``M_new = exp(delta[:6]^) @ M`` (a world-frame twist, 3.9); single joints
    ``theta + dtheta`` clamped to the limits; three-axis groups
    ``R_new = exp_so3(sum_k dtheta_k a_k) @ R_local(theta_group)`` decomposed back into
    the three angles (nearest branch) and clamped. Returns (M_new (4, 4), theta_new (J,))."""
    M, theta = _check_pose(model, M, theta)
    delta = np.asarray(delta, np.float64)
    if M.shape != (4, 4) or theta.shape != (model.n_joints,):
        raise PoseError("apply_update takes one pose: M (4, 4) and theta (J,)")
    if delta.shape != (model.n_dofs,):
        raise PoseError(f"delta must have n_dofs = {model.n_dofs} entries [omega, v, dtheta], got {delta.shape}")
    if not np.all(np.isfinite(delta)):
        raise PoseError("the update delta contains NaN or inf; the linear solve failed (add damping)")
    M_new = exp_twist(delta[:6]) @ M
    dth = delta[6:]
    new = theta + dth
    for g in model.groups:
        if not np.any(dth[g : g + 3]):
            continue  # untouched groups keep their angles bit-exactly
        axes = model.joint_axis[g : g + 3].astype(np.float64)
        R_local = group_rotation(axes, theta[g : g + 3])
        R_new = exp_so3(_orthonormal(axes) @ dth[g : g + 3]) @ R_local
        new[g : g + 3] = group_angles(axes, R_new, previous=theta[g : g + 3], limits=model.joint_limits[g : g + 3])
    lo, hi = model.joint_limits[:, 0].astype(np.float64), model.joint_limits[:, 1].astype(np.float64)
    return M_new, np.clip(new, lo, hi)
