"""Test set-up: Warp's kernel cache in a known folder (CI caches it), quiet Warp, CPU by default."""

import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "disable")

import pytest  # noqa: E402
import torch  # noqa: E402
import warp as wp  # noqa: E402

wp.config.kernel_cache_dir = os.environ.get(
    "WARP_CACHE_PATH", str(pathlib.Path(__file__).resolve().parents[1] / ".warp_cache"))
wp.config.log_level = wp.LOG_WARNING
wp.init()  # wp.from_torch needs an initialised runtime

HAS_CUDA = torch.cuda.is_available()


def pytest_collection_modifyitems(config, items):
    skip = pytest.mark.skip(reason="needs CUDA")
    for item in items:
        if "gpu" in item.keywords and not HAS_CUDA:
            item.add_marker(skip)
