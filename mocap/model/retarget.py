"""Motion retargeting: BVH skeletons -> named joint centres -> a body model's pose.

Two steps, kept apart so each can be checked:

1. :func:`bvh_to_centres` maps a BVH skeleton's joints onto the named centres of DESIGN
   section 6 (``pelvis, spine, neck, head, l_shoulder, ... r_ankle``) plus guide points
   (``head_top``, ``l_hand``, ``l_thumb``, ``l_toe``, ``l_toe_end`` and their right twins,
   where the file has them) and converts them to metres, world Z up, floor at z = 0.
2. :func:`retarget_bvh` scales those centres to a :class:`~mocap.model.BodyModel`'s size
   and fits the model to them frame by frame with :func:`mocap.model.ik.fit_joint_centres`.

Naming schemes (``SCHEMES``), picked per file by how many of its names a scheme knows:

- ``cmu_asf``: CMU ASF skeletons converted to BVH (Hips, LHipJoint, LeftHip, LeftKnee,
  LeftAnkle, LeftToe, lowerback, Chest, Chest2, lowerneck, Neck, Head, LeftCollar,
  LeftShoulder, LeftElbow, LeftWrist, lhand, LFingers, LThumb). A BVH joint sits at the
  start of its bone, so ``LeftHip`` is the hip joint and ``LeftShoulder`` the shoulder joint.
- ``motionbuilder``: MotionBuilder / Mixamo style (Hips, Spine..Spine3, Neck, Head,
  LeftShoulder = clavicle, LeftArm, LeftForeArm, LeftHand, LeftHandEnd, LeftHandThumb1,
  LeftUpLeg, LeftLeg, LeftFoot, LeftToeBase).
- ``cmu_cgspeed``: the CMU conversion with MotionBuilder names (Hips, LHipJoint, LeftUpLeg,
  LeftLeg, LeftFoot, LeftToeBase, LowerBack, Spine, Spine1, Neck, Neck1, Head, LeftShoulder,
  LeftArm, LeftForeArm, LeftHand, LeftFingerBase, LeftHandIndex1, LThumb).

Names are matched case-insensitively after dropping a namespace prefix (``mixamorig:``).
End Sites are addressed as ``<joint>_End``.

Units are read from the standing height of the skeleton at its zero pose (the largest
extent along the up axis, End Sites included): of metres, decimetres, centimetres,
millimetres, inches and the CMU ASF unit (1/0.45 inch), the one that makes the skeleton
closest to 1.7 m tall (log ratio). The up axis is the rest-pose direction from the root to
the head. The floor is the 5th percentile over frames of the lowest foot point (ankles,
toes, toe ends), so brief flight phases and foot-skating outliers do not move it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mocap.geometry import exp_so3
from mocap.io.bvh import BVHMotion, read_bvh
from mocap.model.body import pose
from mocap.model.ik import Guide, fit_joint_centres

__all__ = [
    "RetargetError",
    "SCHEMES",
    "GUIDE_NAMES",
    "MappedCentres",
    "map_joint_names",
    "bvh_to_centres",
    "Retargeted",
    "retarget_bvh",
    "scale_centres_to_model",
    "poses_to_bvh",
    "STANDARD_CENTRES",
]

STANDARD_CENTRES = (
    "pelvis", "spine", "neck", "head",
    "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
    "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle",
)

#: extra points that constrain rotations the centres leave open (hand, foot, head direction)
GUIDE_NAMES = ("head_top", "l_hand", "l_thumb", "r_hand", "r_thumb", "l_toe", "l_toe_end", "r_toe", "r_toe_end")


def _sided(table: dict) -> dict:
    """Expand ``{"l_x": "Left{}", ...}``-style entries written once for the left side."""
    out = {}
    for key, value in table.items():
        if key.startswith("l_"):
            out[key] = value.format(L="Left", l="l", Lc="L")
            out["r_" + key[2:]] = value.format(L="Right", l="r", Lc="R")
        else:
            out[key] = value
    return out


#: centre or guide name -> BVH joint (or ``<joint>_End``) name, per naming scheme
SCHEMES = {
    "cmu_asf": _sided({
        "pelvis": "Hips", "spine": "Chest", "neck": "Neck", "head": "Head", "head_top": "Head_End",
        "l_shoulder": "{L}Shoulder", "l_elbow": "{L}Elbow", "l_wrist": "{L}Wrist",
        "l_hand": "{Lc}Fingers", "l_thumb": "{Lc}Thumb_End",
        "l_hip": "{L}Hip", "l_knee": "{L}Knee", "l_ankle": "{L}Ankle",
        "l_toe": "{L}Toe", "l_toe_end": "{L}Toe_End",
    }),
    "motionbuilder": _sided({
        "pelvis": "Hips", "spine": "Spine1", "neck": "Neck", "head": "Head", "head_top": "Head_End",
        "l_shoulder": "{L}Arm", "l_elbow": "{L}ForeArm", "l_wrist": "{L}Hand",
        "l_hand": "{L}HandEnd", "l_thumb": "{L}HandThumb1_End",
        "l_hip": "{L}UpLeg", "l_knee": "{L}Leg", "l_ankle": "{L}Foot",
        "l_toe": "{L}ToeBase", "l_toe_end": "{L}ToeBase_End",
    }),
    "cmu_cgspeed": _sided({
        "pelvis": "Hips", "spine": "Spine", "neck": "Neck", "head": "Head", "head_top": "Head_End",
        "l_shoulder": "{L}Arm", "l_elbow": "{L}ForeArm", "l_wrist": "{L}Hand",
        "l_hand": "{L}HandIndex1", "l_thumb": "{Lc}Thumb_End",
        "l_hip": "{L}UpLeg", "l_knee": "{L}Leg", "l_ankle": "{L}Foot",
        "l_toe": "{L}ToeBase", "l_toe_end": "{L}ToeBase_End",
    }),
}

# candidate units: name -> metres per file unit
_UNITS = {
    "m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu_asf": 0.0254 / 0.45,
}
_TYPICAL_HEIGHT_M = 1.7
_FOOT_POINTS = ("l_ankle", "r_ankle", "l_toe", "r_toe", "l_toe_end", "r_toe_end")
_FLOOR_PERCENTILE = 5.0


class RetargetError(ValueError):
    """A BVH skeleton that cannot be mapped onto the named centres, or a model/motion mismatch."""


def _key(name: str) -> str:
    return name.rsplit(":", 1)[-1].lower()


def map_joint_names(motion: BVHMotion, *, required=STANDARD_CENTRES) -> tuple[str, dict]:
    """Pick the naming scheme of ``motion`` and map centre names to its point indices.

    Points are ``motion.joint_names + motion.end_site_names`` (the layout of
    ``world_positions(end_sites=True)``). Returns ``(scheme name, {centre: point index})``
    with every centre (and guide) the file has. Raises :class:`RetargetError` listing the
    missing centres and the file's unmapped joint names when a ``required`` centre is missing.
    """
    points = list(motion.joint_names) + list(motion.end_site_names)
    index = {}
    for k, name in enumerate(points):
        index.setdefault(_key(name), k)
    best, best_score, best_map = None, -1, {}
    for scheme, table in SCHEMES.items():
        found = {c: index[_key(j)] for c, j in table.items() if _key(j) in index}
        score = (sum(c in found for c in required), len(found))
        if best is None or score > best_score:
            best, best_score, best_map = scheme, score, found
    missing = [c for c in required if c not in best_map]
    if missing:
        used = {best_map[c] for c in best_map}
        unmapped = [points[k] for k in range(motion.n_joints) if k not in used]
        table = SCHEMES[best]
        raise RetargetError(
            f"{motion.source}: cannot map the BVH skeleton onto the centres {missing}. The closest"
            f" naming scheme is {best!r}, which expects "
            + ", ".join(f"{c} <- {table[c]!r}" for c in missing)
            + f". Joints of the file that map to no centre: {unmapped}. Rename the joints, or add"
            " a scheme to mocap.model.retarget.SCHEMES."
        )
    return best, best_map


@dataclass
class MappedCentres:
    """Named centres of a BVH motion in metres, world Z up, floor at z = 0."""

    names: list[str]  # (N,) centre and guide names, STANDARD_CENTRES order first, then guides
    positions: np.ndarray  # (F, N, 3) float64, metres, world (Z up), floor at z = 0
    fps: float  # frames per second of ``positions``
    frames: np.ndarray  # (F,) int64, source BVH frame of each row
    rest: np.ndarray  # (N, 3) float64, metres, Z up: the skeleton at its zero pose, floor at 0
    scheme: str  # naming scheme used (a key of SCHEMES)
    unit: str  # detected file unit (a key of the unit table: "cm", "inch", "cmu_asf", ...)
    metres_per_unit: float  # scale from file units to metres
    up_axis: str  # file up axis, e.g. "+Y"
    to_world: np.ndarray  # (3, 3) float64, rotation from the file frame to Z up
    floor_offset_m: float  # height subtracted (after unit and axis change) to put the floor at 0
    source: str = field(default="<memory>")

    def index(self, name: str) -> int:
        return self.names.index(name)


def _up_rotation(axis: int, sign: float) -> np.ndarray:
    """A rotation taking the file's up direction (axis, sign) to +Z."""
    if axis == 2:
        return np.eye(3) if sign > 0 else np.diag([1.0, -1.0, -1.0])
    if axis == 1:  # +Y up: rotate +90 deg about X, (x, y, z) -> (x, -z, y)
        R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
        return R if sign > 0 else np.diag([1.0, -1.0, -1.0]) @ R
    R = np.array([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]])  # +X up: -90 deg about Y
    return R if sign > 0 else np.diag([-1.0, 1.0, -1.0]) @ R


def bvh_to_centres(motion, *, fps: float | None = None, frames=None, required=STANDARD_CENTRES) -> MappedCentres:
    """Named centres of a BVH motion (a :class:`BVHMotion` or a path), metres, Z up, floor 0.

    ``fps``: resample to this rate by taking the nearest source frame (None keeps every
    frame). ``frames``: a slice or index array of source frames to use before resampling.
    ``required``: centres that must be mappable (others are optional).
    """
    if not isinstance(motion, BVHMotion):
        motion = read_bvh(motion)
    scheme, mapping = map_joint_names(motion, required=required)
    names = [c for c in STANDARD_CENTRES if c in mapping] + [g for g in GUIDE_NAMES if g in mapping]
    cols = np.array([mapping[c] for c in names])

    src = np.arange(motion.n_frames)
    if frames is not None:
        src = src[frames]
    if fps is not None:
        if not fps > 0:
            raise RetargetError(f"fps must be positive, got {fps}")
        duration = (len(src) - 1) * motion.frame_time
        times = np.arange(0.0, duration + 1e-9, 1.0 / fps)  # only times inside the clip
        src = src[np.clip(np.round(times / motion.frame_time).astype(np.int64), 0, len(src) - 1)]
        out_fps = float(fps)
    else:
        out_fps = motion.fps
    if len(src) == 0:
        raise RetargetError(f"{motion.source}: no frames selected (the file has {motion.n_frames})")

    rest = motion.rest_positions(end_sites=True)[cols]
    # up axis: from the root towards the head at the zero pose
    up_vec = rest[names.index("head")] - rest[names.index("pelvis")] if "head" in names else None
    if up_vec is None or np.linalg.norm(up_vec) == 0:
        raise RetargetError(f"{motion.source}: cannot tell the up axis without a head above the pelvis")
    axis = int(np.argmax(np.abs(up_vec)))
    sign = float(np.sign(up_vec[axis]))
    to_world = _up_rotation(axis, sign)

    all_rest = motion.rest_positions(end_sites=True)
    height = float(np.ptp(all_rest[:, axis]))
    if not height > 0:
        raise RetargetError(f"{motion.source}: the skeleton has zero height at its rest pose")
    unit = min(_UNITS, key=lambda u: abs(np.log(height * _UNITS[u] / _TYPICAL_HEIGHT_M)))
    scale = _UNITS[unit]

    P = motion.world_positions(src, end_sites=True)[:, cols] * scale @ to_world.T
    R0 = rest * scale @ to_world.T
    feet = [names.index(n) for n in _FOOT_POINTS if n in names]
    if feet:
        floor = float(np.percentile(P[:, feet, 2].min(axis=1), _FLOOR_PERCENTILE))
    else:
        floor = float(np.percentile(P[:, :, 2].min(axis=1), _FLOOR_PERCENTILE))
    P[..., 2] -= floor
    R0[:, 2] -= R0[:, 2].min() if not feet else R0[feet, 2].min()
    return MappedCentres(
        names=names, positions=P, fps=out_fps, frames=src.astype(np.int64), rest=R0, scheme=scheme,
        unit=unit, metres_per_unit=scale, up_axis=("+" if sign > 0 else "-") + "XYZ"[axis],
        to_world=to_world, floor_offset_m=floor, source=motion.source,
    )


# ---------------------------------------------------------------------- retargeting
# limb chains rebuilt with the model's segment lengths: (parent, child) in order
_CHAINS = (
    ("spine", "neck"), ("neck", "head"), ("head", "head_top"), ("neck", "l_shoulder"), ("neck", "r_shoulder"),
    ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"), ("l_wrist", "l_hand"),
    ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"), ("r_wrist", "r_hand"),
    ("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("l_ankle", "l_toe_end"),
    ("r_hip", "r_knee"), ("r_knee", "r_ankle"), ("r_ankle", "r_toe_end"),
)
# centres on the model's pelvis segment, placed as one rigid body
_PELVIS = ("pelvis", "spine", "l_hip", "r_hip")
# guide points: model segment and how its rest point is read from the segment's vertices
# (BVH hand ends lie on the forearm axis, so they say nothing about forearm twist and a
# hand guide only drags the twist to a limit: left out)
_GUIDES = {"head_top": ("head", "top"), "l_toe_end": ("l_foot", "front"), "r_toe_end": ("r_foot", "front")}
_FRONT_DEPTH = 0.03  # m: the toe guide is the centroid of the foot's front 3 cm
_GUIDE_WEIGHT = 0.2  # guides fix directions the centres leave open; landmarks differ more
_STANDING_PERCENTILE = 10.0  # of the lowest ankle's height: the standing ankle height


@dataclass
class Retargeted:
    """A BVH motion fitted by a body model."""

    M: np.ndarray  # (F, 4, 4) float64, root motion per frame
    theta: np.ndarray  # (F, J) float64, radians, joint angles per frame (within the model's limits)
    centres: np.ndarray  # (F, Nm, 3) float64, metres, the model's centres (model.centre_names order)
    names: list  # (Nm,) the model's centre names
    fps: float  # frames per second
    target_centres: np.ndarray  # (F, Nm, 3) float64, metres, the BVH's centres at the model's size
    mean_distance_mm: np.ndarray  # (F,) float64, mm, mean over centres of |centres - target_centres|
    guide_names: list  # (G,) guide points that were fitted
    target_guides: np.ndarray  # (F, G, 3) float64, metres, their targets
    source: MappedCentres  # the BVH centres in metres before scaling to the model
    scale: float  # uniform trunk scale applied to the BVH (model size / BVH size)
    residual_mm: np.ndarray  # (F,) float64, mm, weighted RMS residual of the fit (guides included)

    def centre(self, name: str) -> np.ndarray:
        """(F, 3) positions of one model centre."""
        return self.centres[:, self.names.index(name)]


def _guide_points(model) -> list:
    out = []
    for name, (segment, how) in _GUIDES.items():
        if segment not in model.segment_names:
            continue
        s = model.segment_names.index(segment)
        V = model.rest_vertices[model.vertex_segment == s].astype(np.float64)
        if len(V) == 0:
            continue
        if how == "top":
            p = V[np.argmax(V[:, 2])]
        elif how == "front":  # the model faces -Y
            p = V[V[:, 1] < V[:, 1].min() + _FRONT_DEPTH].mean(axis=0)
        else:
            p = V.mean(axis=0)
        out.append(Guide(name, s, tuple(float(x) for x in p)))
    return out


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _min_rotation(a, b) -> np.ndarray:
    """(..., 3, 3) the smallest rotation taking unit ``a`` (3,) to unit ``b`` (..., 3)."""
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    c = np.sum(a * b, axis=-1, keepdims=True)
    return exp_so3(axis / np.maximum(s, 1e-12) * np.arctan2(s, c))


def _pelvis_frame(l_hip, r_hip, up_hint):
    """(..., 3, 3) columns: left (hip axis), forward-ish, up (orthogonalised hint)."""
    ex = l_hip - r_hip
    ex = ex / np.linalg.norm(ex, axis=-1, keepdims=True)
    ez = up_hint - np.sum(up_hint * ex, axis=-1, keepdims=True) * ex
    ez = ez / np.linalg.norm(ez, axis=-1, keepdims=True)
    ey = np.cross(ez, ex)
    return np.stack([ex, ey, ez], axis=-1)


def _height_ref(points: dict) -> float:
    """Hip-to-head height (or hip-to-ankle where there is no head) at a rest pose."""
    mid = 0.5 * (points["l_hip"] + points["r_hip"])
    if "head" in points:
        return float(points["head"][2] - mid[2])
    return float(mid[2] - 0.5 * (points["l_ankle"][2] + points["r_ankle"][2]))


def scale_centres_to_model(model, src: MappedCentres) -> tuple[dict, float]:
    """Targets {name: (F, 3)} for the model's centres and guides, and the trunk scale.

    The BVH's mid-hip point is scaled uniformly by the ratio of hip-to-head heights at the
    rest poses (so strides scale with the body). Pelvis, spine and hips are placed where the
    model has them, turned by the rotation of the BVH's pelvis frame (its hip axis, and
    its hips-to-spine direction as up) away from the BVH's rest pose, because BVH
    skeletons put their root and lower spine at other landmarks and their hips at other
    widths. Everything else -- neck from the spine, head and
    shoulders from the neck, arms, legs and guides -- is rebuilt outward along the BVH's
    own segment directions with the model's segment lengths, so joint angles survive the
    change of proportions. Finally the motion is shifted vertically so the standing ankle
    height matches the model's.
    """
    model_rest = {n: model.centre_rest[k].astype(np.float64) for k, n in enumerate(model.centre_names)}
    for g in _guide_points(model):
        model_rest[g.name] = np.asarray(g.rest)
    have = {n: src.positions[:, k] for k, n in enumerate(src.names)}
    src_rest = {n: src.rest[k] for k, n in enumerate(src.names)}
    for need in ("l_hip", "r_hip"):
        if need not in model_rest:
            raise RetargetError(f"model {model.name!r} has no {need}; retargeting needs both hips")
    if "head" in model_rest and "head" in src_rest:
        s = _height_ref(model_rest) / _height_ref(src_rest)
    elif all(k in model_rest and k in src_rest for k in ("l_ankle", "r_ankle")):
        s = _height_ref({k: v for k, v in model_rest.items() if k != "head"}) / _height_ref(
            {k: v for k, v in src_rest.items() if k != "head"})
    else:
        raise RetargetError(f"model {model.name!r}: need a head or both ankles to size the BVH skeleton")

    # the pelvis segment (pelvis, spine, hips) as a rigid body: the BVH's mid-hip point
    # (scaled) and the rotation of the BVH's pelvis frame away from its own rest pose
    # (skeletons tilt their hips-to-spine line differently; both rests stand upright)
    mid_src = 0.5 * (have["l_hip"] + have["r_hip"])
    rest_mid = 0.5 * (src_rest["l_hip"] + src_rest["r_hip"])
    if "spine" in have:
        frame = _pelvis_frame(have["l_hip"], have["r_hip"], have["spine"] - mid_src)
        frame0 = _pelvis_frame(src_rest["l_hip"], src_rest["r_hip"], src_rest["spine"] - rest_mid)
    else:
        up = np.array([0.0, 0.0, 1.0])
        frame = _pelvis_frame(have["l_hip"], have["r_hip"], np.broadcast_to(up, mid_src.shape))
        frame0 = _pelvis_frame(src_rest["l_hip"], src_rest["r_hip"], up)
    R_pelvis = frame @ frame0.T
    m_mid = 0.5 * (model_rest["l_hip"] + model_rest["r_hip"])
    out = {}
    for name in _PELVIS:
        if name in model_rest:
            out[name] = s * mid_src + np.einsum("fij,j->fi", R_pelvis, model_rest[name] - m_mid)
    if "spine" not in out:
        # the upper body hangs from the neck when the model has no spine centre
        if "neck" in have and "neck" in model_rest:
            out["neck"] = s * have["neck"]
    for parent, child in _CHAINS:
        if child in have and child in model_rest and parent in out and parent in have and child not in out:
            d = _unit(have[child] - have[parent])
            rest_vec = model_rest[child] - model_rest[parent]
            if child in _GUIDES:
                # guide landmarks differ (a BVH head end points straight up, the model's
                # head top sits forward): carry the model's rest vector by the rotation
                # that takes the BVH's rest direction to its current one
                out[child] = out[parent] + _min_rotation(_unit(src_rest[child] - src_rest[parent]), d) @ rest_vec
            else:
                out[child] = out[parent] + d * np.linalg.norm(rest_vec)
    if "l_ankle" in out and "r_ankle" in out and "l_ankle" in model_rest:
        low = np.minimum(out["l_ankle"][:, 2], out["r_ankle"][:, 2])
        dz = 0.5 * (model_rest["l_ankle"][2] + model_rest["r_ankle"][2]) - np.percentile(low, _STANDING_PERCENTILE)
        for v in out.values():
            v[:, 2] += dz
    return out, s


def retarget_bvh(model, path_or_motion, *, fps: float | None = 30.0, frames=None, max_iter: int = 30,
                 prior: float | None = None, guides=()) -> Retargeted:
    """Fit ``model`` to a BVH motion: per-frame root motion, joint angles and centres.

    ``path_or_motion``: a BVH path, a :class:`BVHMotion` or a :class:`MappedCentres`.
    ``fps``: output rate (nearest source frames; None keeps the file's rate). ``frames``:
    source frames to use (slice or indices) before resampling. ``max_iter``: solver
    iterations per frame; ``prior`` the pull toward the previous frame (m^2/rad^2, default
    that of :func:`~mocap.model.ik.fit_joint_centres`). ``guides``: names from
    ``GUIDE_NAMES`` to fit as well where model and file have them (weight 0.2).

    No guide is fitted by default: on the shared CMU files the hand ends lie on the
    forearm axis and the head end on the neck-head line, so they carry no forearm twist or
    head yaw, and head-top and toe landmarks differ enough between skeletons that fitting
    them drove neck rotation and ankle inversion to their limits. Axial rotations (forearm
    twist, head yaw, hip rotation with a straight knee) and the ankles then stay at their
    previous-frame values (the rest pose), as the tracker expects from joint centres alone.
    """
    required = tuple(c for c in STANDARD_CENTRES if c in model.centre_names)
    if isinstance(path_or_motion, MappedCentres):
        src = path_or_motion
        missing = [c for c in required if c not in src.names]
        if missing:
            raise RetargetError(f"{src.source}: the mapped centres lack {missing} that model {model.name!r} needs")
    else:
        src = bvh_to_centres(path_or_motion, fps=fps, frames=frames, required=required)
    targets, s = scale_centres_to_model(model, src)
    unknown = [g for g in guides if g not in GUIDE_NAMES]
    if unknown:
        raise RetargetError(f"unknown guide points {unknown}; choose from {GUIDE_NAMES}")
    guides = [g for g in _guide_points(model) if g.name in targets and g.name in guides]
    centre_names = [c for c in model.centre_names if c in targets]
    names = centre_names + [g.name for g in guides]
    T = np.stack([targets[n] for n in names], axis=1)
    w = np.array([1.0] * len(centre_names) + [_GUIDE_WEIGHT] * len(guides))
    kw = {} if prior is None else {"prior": prior}
    fit = fit_joint_centres(model, names, T, weights=w, guides=guides, max_iter=max_iter, **kw)
    idx = [model.centre_names.index(n) for n in centre_names]
    target_c = np.full(fit.centres.shape, np.nan)
    target_c[:, idx] = T[:, : len(centre_names)]
    dist = np.linalg.norm(fit.centres[:, idx] - T[:, : len(centre_names)], axis=-1)
    return Retargeted(
        M=fit.M, theta=fit.theta, centres=fit.centres, names=list(model.centre_names), fps=src.fps,
        target_centres=target_c, mean_distance_mm=1000.0 * dist.mean(axis=1),
        guide_names=[g.name for g in guides], target_guides=T[:, len(centre_names):], source=src,
        scale=s, residual_mm=fit.residual_mm,
    )


# ---------------------------------------------------------------------- model poses -> BVH
def _segment_tree(model):
    """Parent segment of each segment (-1 for the root), from the chain table."""
    chains = [tuple(int(j) for j in row if j >= 0) for row in model.chain]
    parents = []
    for s, c in enumerate(chains):
        best, best_len = -1, -1
        for p, cp in enumerate(chains):
            if p != s and len(cp) < len(c) and c[: len(cp)] == cp and len(cp) > best_len:
                best, best_len = p, len(cp)
        parents.append(best)
    return chains, parents


def poses_to_bvh(model, M, theta, *, fps: float, units: str = "cm", up: str = "Y", order: str = "ZXY"):
    """A :class:`~mocap.io.bvh.BVHMotion` of a model pose sequence, one BVH joint per segment.

    ``M`` (F, 4, 4) and ``theta`` (F, J) as from a tracker or :func:`retarget_bvh`. Each
    segment becomes a joint at its pivot (the rest point of its first own joint; the
    pelvis centre for the root) with the segment's rotation relative to its parent, so
    the BVH joints follow the model's joints exactly (a joint-migration morph that shifts a
    pivot is not represented). ``units`` "cm" or "m"; ``up`` "Y" (the usual BVH frame:
    world Z up becomes Y up) or "Z" (world frame as is). Write it with
    :func:`mocap.io.bvh.write_bvh`.
    """
    M = np.asarray(M, np.float64)
    theta = np.asarray(theta, np.float64)
    if M.ndim != 3 or theta.ndim != 2 or M.shape[0] != theta.shape[0]:
        raise RetargetError(f"M must be (F, 4, 4) and theta (F, J) with the same F; got {M.shape}, {theta.shape}")
    if units not in ("cm", "m") or up not in ("Y", "Z"):
        raise RetargetError(f"units must be 'cm' or 'm' and up 'Y' or 'Z'; got {units!r}, {up!r}")
    chains, parents = _segment_tree(model)
    roots = [s for s, p in enumerate(parents) if p < 0]
    if len(roots) != 1:
        raise RetargetError(f"model {model.name!r} has {len(roots)} root segments; a BVH needs one")
    order_s = []

    def visit(s):
        order_s.append(s)
        for c in range(len(parents)):
            if parents[c] == s:
                visit(c)

    visit(roots[0])
    new_index = {s: k for k, s in enumerate(order_s)}
    pivots = np.zeros((len(parents), 3))
    for s in range(len(parents)):
        own = chains[s][len(chains[parents[s]]) if parents[s] >= 0 else 0:]
        if parents[s] < 0 or not own:
            pivots[s] = model.centre_rest[model.centre_names.index("pelvis")] if (
                parents[s] < 0 and "pelvis" in model.centre_names) else 0.0
            if parents[s] >= 0:
                pivots[s] = pivots[parents[s]]
        else:
            pivots[s] = model.joint_point[own[0]]
    scale = 100.0 if units == "cm" else 1.0
    C = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]) if up == "Y" else np.eye(3)
    posed = pose(model, M, theta)
    T = posed.T_segment  # (F, S, 4, 4)
    R_world = np.einsum("ij,fsjk,lk->fsil", C, T[..., :3, :3], C)
    rot = np.empty_like(R_world)
    for s in order_s:
        p = parents[s]
        rot[:, new_index[s]] = R_world[:, s] if p < 0 else np.swapaxes(R_world[:, p], -1, -2) @ R_world[:, s]
    r0 = roots[0]
    root_t = np.einsum("fij,j->fi", T[:, r0, :3, :3], pivots[r0]) + T[:, r0, :3, 3]
    offsets = np.array([pivots[s] - (pivots[parents[s]] if parents[s] >= 0 else 0.0) for s in order_s])
    offsets[0] = pivots[r0]
    return BVHMotion.from_local_rotations(
        [model.segment_names[s] for s in order_s], [-1] + [new_index[parents[s]] for s in order_s[1:]],
        scale * offsets @ C.T, root_translation=scale * root_t @ C.T, rotations=rot,
        frame_time=1.0 / fps, order=order,
    )
