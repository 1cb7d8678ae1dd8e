"""mocap: markerless, silhouette-based multi-view human motion capture.

After Rosenhahn, Kersting, He, Smith, Brox, Klette, Seidel, "A Silhouette Based Human
Motion Tracking System". Public names are imported lazily so that ``import mocap`` stays
cheap (Warp initialises only when a kernel is first needed).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# public name -> defining module (one import path per name)
_EXPORTS = {
    "Camera": "mocap.camera",
    "load_calibration": "mocap.calibration",
    "save_calibration": "mocap.calibration",
    "CalibrationError": "mocap.calibration",
    "estimate_rigid_pose": "mocap.pointpose",
    "BodyModel": "mocap.model",
    "load_model": "mocap.model",
    "available_models": "mocap.model",
    "ModelError": "mocap.model",
    "NodeBuffer": "mocap.render",
    "Sequence": "mocap.sequence",
    "open_sequence": "mocap.sequence",
    "SequenceError": "mocap.sequence",
    "Segmenter": "mocap.segment",
    "SegmentConfig": "mocap.segment",
    "BackgroundModel": "mocap.background",
    "BackgroundError": "mocap.background",
    "Tracker": "mocap.tracker",
    "BatchTracker": "mocap.batch",
    "TrackerConfig": "mocap.tracker",
    "TrackResult": "mocap.tracker",
    "evaluate": "mocap.evaluate",
    "EvaluationError": "mocap.evaluate",
    "anatomical_angles": "mocap.evaluate",
    "read_joints_csv": "mocap.evaluate",
    "write_joints_csv": "mocap.evaluate",
    "read_keypoints": "mocap.io.keypoints",
    "PointPoseError": "mocap.pointpose",
    "Poser": "mocap.model",
    "PoseError": "mocap.model",
    "RimBuffer": "mocap.render",
    "ContourBuffer": "mocap.render",
    "synthesize": "mocap.synth",
    "SegmentResult": "mocap.segment",
    "SegmentError": "mocap.segment",
    "SegmentState": "mocap.segment",
    "read_bvh": "mocap.io.bvh",
    "write_bvh": "mocap.io.bvh",
    "BVHMotion": "mocap.io.bvh",
    "BVHError": "mocap.io.bvh",
    "retarget_bvh": "mocap.model.retarget",
    "RetargetError": "mocap.model.retarget",
    "fit_joint_centres": "mocap.model.ik",
}

__all__ = sorted(_EXPORTS) + ["__version__"]

# ``evaluate`` is also the name of its module: bind the function now, or importing the
# submodule anywhere would leave ``mocap.evaluate`` pointing at the module
from .evaluate import evaluate  # noqa: E402, F401


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'mocap' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
