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

from mocap.io.bvh import BVHMotion, read_bvh

__all__ = [
    "RetargetError",
    "SCHEMES",
    "GUIDE_NAMES",
    "MappedCentres",
    "map_joint_names",
    "bvh_to_centres",
    "Retargeted",
    "retarget_bvh",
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
        "pelvis": "Hips", "spine": "Chest", "neck": "lowerneck", "head": "Head", "head_top": "Head_End",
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
        times = np.arange(0.0, duration + 0.5 / fps, 1.0 / fps)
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
