import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MUJOCO_GL", "egl")  # LIBERO renders offscreen (software EGL) in the camera tests

import pytest
import torch


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(1234)


def pytest_collection_modifyitems(config, items):
    """Run the ``maniskill`` tests last (stable order otherwise).

    They start SAPIEN's Vulkan device inside the pytest process; ``ParallelEnv`` workers forked
    after that stop answering their pipe (the fork-started worker never gets the close command and
    the test hangs in ``ParallelEnv.close``), so every forking test must run before them.
    """
    items.sort(key=lambda item: item.get_closest_marker("maniskill") is not None)
