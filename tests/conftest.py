"""Shared fixtures: the Warp devices to run on, and kernel modules warmed once per run."""

from __future__ import annotations

import importlib
import os

import numpy as np
import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no start-up banner or per-module load lines
wp.init()

_DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
# MOCAP_TEST_DEVICES=cuda:0 (comma-separated) runs the device-parametrised tests on those only,
# and compiles the kernel modules for those only (a GPU machine need not build the CPU's)
if os.environ.get("MOCAP_TEST_DEVICES"):
    _DEVICES = [d for d in os.environ["MOCAP_TEST_DEVICES"].split(",") if d in _DEVICES] or _DEVICES

# kernel modules under mocap.kernels; each is loaded (compiled) once per test run
_KERNEL_MODULES = ["constraints", "kinematics", "raster", "contour", "levelset", "correspond"]


@pytest.fixture(params=_DEVICES, scope="session")
def device(request):
    """A Warp device name: "cpu", and "cuda:0" when Warp sees a GPU."""
    return request.param


@pytest.fixture(scope="session", autouse=True)
def _warm_kernels():
    for name in _KERNEL_MODULES:
        try:
            mod = importlib.import_module(f"mocap.kernels.{name}")
        except ModuleNotFoundError:
            continue
        for dev in _DEVICES:
            wp.load_module(mod, device=dev)
    yield


@pytest.fixture
def rng(request):
    """A fresh random generator per test; the seed is printed on failure via the node id."""
    seed = np.random.SeedSequence().entropy % (2**32)
    request.node.user_properties.append(("seed", seed))
    return np.random.default_rng(seed)
