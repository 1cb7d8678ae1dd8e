"""Where the shared real data (MakeHuman, BVH, Pose2Sim demo) is: ``$MOCAP_SHARED_DATA``, else
``shared/data`` beside the checkout, else ``/work/shared/data``. Tests that need it skip
when it is absent."""

import os
from pathlib import Path


def _find() -> Path:
    env = os.environ.get("MOCAP_SHARED_DATA")
    candidates = ([Path(env)] if env else []) + [
        Path(__file__).resolve().parents[2] / "shared" / "data",
        Path("/work/shared/data"),
    ]
    for c in candidates:
        if c.is_dir():
            return c
    return candidates[0]


SHARED_DATA = _find()
