"""Articulated body models: BodyModel, built-in MakeHuman models, posing, morphs.

``mocap.model.body`` holds the container and the NumPy reference; ``mocap.model.poser``
the Warp posing of batches of poses (kernels in ``mocap.kernels.kinematics``);
``mocap.model.draw`` the pictures. Built by ``tools/build_models.py`` (see
``mocap/model/data/SOURCE.md``).

Frame: metres, Z up, the subject faces -Y at rest, the subject's left is +X, feet at z = 0,
pelvis centre above the origin. The rest pose is MakeHuman's (arms lowered ~45 deg, elbows
bent 47 deg); ``theta = 0`` is that pose, ``joint_rest_angle`` gives the anatomical angle
there (anatomical = theta + rest angle; elbow 46.9 deg, knee 8.1 deg, ankle -17.9 deg i.e.
plantarflexed) and the limits are on theta.

Built-in models (DOF = 6 root + joints, root twist order (omega, v) of (3.8)):

* ``upper_torso`` (26): spine_flex, spine_lat, spine_rot (group, at the lumbar joint),
  neck_flex, neck_lat, neck_rot (group, moves the head); per side l_/r_: clav_elev,
  clav_prot, shoulder_flex, shoulder_abd, shoulder_rot (group), elbow_flex, forearm_sup.
  Segments pelvis, torso, head, l/r_clavicle, upperarm, forearm, hand. The paper's upper
  torso has 21 DOF (one spine joint, the head fixed to the chest); with it the chest's
  bend and twist and the head's turn on real motions went into the root and the arms
  (jumping jacks, arms hanging: elbow RMS 12.7 deg against 0.3-0.8 deg with these 26).
* ``lower_body`` (18): per side hip_flex, hip_abd, hip_rot (group), knee_flex,
  ankle_dorsi, ankle_inv. Segments pelvis, l/r_thigh, shank, foot.
* ``full_body`` (38): spine_flex, spine_lat, spine_rot (group, at the lumbar joint),
  neck_flex, neck_lat, neck_rot (group, at the neck base, moves the head segment), both
  arms as in upper_torso, both legs as in lower_body.

Signs (positive angle, same meaning on both sides):
spine/neck flex = bend forward, lat = bend to the subject's left, rot = turn to the left;
clav_elev = shoulder up, clav_prot = shoulder forward; shoulder_flex = arm forward
(about the axis normal to the rest humerus in its frontal plane), shoulder_abd = arm
up and away from the body (antero-posterior axis), shoulder_rot = external rotation
(about the humerus); elbow_flex = bend; forearm_sup = supination (about the forearm);
hip_flex = thigh forward, hip_abd = leg outward, hip_rot = external rotation;
knee_flex = bend (shank backward); ankle_dorsi = toes up; ankle_inv = sole inward.
Three-axis groups have the gimbal lock of their angle triple at the middle angle +-90 deg
(shoulder: abduction 90 deg from rest, arm ~135 deg from hanging); the solver update
(:func:`apply_update`) is an exponential map and does not see it.

Morphs (``upper_torso``, ``full_body``): ``*_shoulder_migration`` (the shoulder joint
moves 0.035 m away from the neck, 0 -> 90 deg abduction, linear; DESIGN's 0.18 -> 0.215 m),
``*_shoulder_bulge`` (RBF (4.27, 4.28) on top of the shoulder, 12 mm along the normal,
steered by abduction 0 -> 90 deg, square weighting) and ``*_shoulder_front`` (RBF at the
front of the shoulder, 8 mm, steered by flexion 0 -> 90 deg, sqrt weighting).
"""

from mocap.model.body import (
    CENTRE_NAMES,
    MORPH_WEIGHTINGS,
    BodyModel,
    ModelError,
    Morph,
    Posed,
    PoseError,
    apply_update,
    available_models,
    centres_dict,
    group_angles,
    group_rotation,
    interpolate_surfaces,
    load_model,
    morph_amounts,
    pose,
    rbf_weights,
    weighting_function,
)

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
    "Poser",
    "PosedDevice",
    "draw_models",
]


def __getattr__(name):
    # Warp and matplotlib load only when their parts are used
    if name in ("Poser", "PosedDevice"):
        from mocap.model import poser

        return getattr(poser, name)
    if name == "draw_models":
        from mocap.model import draw

        return draw.draw_models
    raise AttributeError(f"module 'mocap.model' has no attribute {name!r}")
