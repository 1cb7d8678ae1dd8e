"""Articulated body models: BodyModel, built-in MakeHuman models, posing, morphs.

``mocap.model.body`` holds the container and the NumPy reference; ``mocap.model.poser``
the Warp posing of batches of poses (kernels in ``mocap.kernels.kinematics``).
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
