import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MUJOCO_GL", "egl")  # LIBERO renders offscreen (software EGL) in the camera tests

import pytest
import torch

if os.environ.get("PYTEST_XDIST_WORKER"):  # `make test` runs TEST_WORKERS processes: one thread each, as many as cores
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # the subprocesses a test starts, too
    torch.set_num_threads(1)

if os.environ.get("CRIT_REQUIRE_EXTRAS") == "1":  # CI installs every extra: a module that cannot import is a failure
    _importorskip = pytest.importorskip

    def _import_or_fail(modname, *args, **kwargs):
        import importlib

        try:
            importlib.import_module(modname)
        except ImportError as err:
            raise ImportError(f"CRIT_REQUIRE_EXTRAS=1: {modname} must import here, where every extra is installed "
                              f"({type(err).__name__}: {err})") from err
        return _importorskip(modname, *args, **kwargs)  # its minversion check, as before

    pytest.importorskip = _import_or_fail


@pytest.fixture
def generator():
    return torch.Generator().manual_seed(1234)


_VULKAN_PROBE = """
import mani_skill.envs, gymnasium as gym
env = gym.make("StackCube-v1", obs_mode="state", sim_backend="cpu", num_envs=1, render_mode=None)
env.reset(seed=0); env.close()
"""


def _vulkan_problem() -> str | None:
    """Why SAPIEN cannot start here (None: it can), probed in a subprocess so a failure stays there."""
    import importlib.util
    import subprocess
    import sys

    if importlib.util.find_spec("mani_skill") is None:
        return None  # the tests skip themselves (importorskip)
    try:
        result = subprocess.run([sys.executable, "-c", _VULKAN_PROBE], capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        return "starting a ManiSkill env timed out"
    if result.returncode == 0:
        return None
    lines = [line for line in result.stderr.splitlines() if "rror" in line] or result.stderr.splitlines()[-1:]
    return lines[-1].strip() if lines else f"exit code {result.returncode}"


def _needs_vulkan(item) -> bool:
    return any(item.get_closest_marker(name) is not None for name in ("maniskill", "vulkan"))


@pytest.hookimpl(trylast=True)  # after -m has deselected: no probe for a run without ManiSkill tests
def pytest_collection_modifyitems(config, items):
    """Run the ``maniskill`` tests last (stable order otherwise); skip them, once, without a Vulkan driver.

    They start SAPIEN's Vulkan device inside the pytest process; ``ParallelEnv`` workers forked
    after that stop answering their pipe (the fork-started worker never gets the close command and
    the test hangs in ``ParallelEnv.close``), so every forking test must run before them. Without
    a driver SAPIEN accepts (Mesa >= 25 lavapipe: ``scripts/install_vulkan.sh``, which ``make test``
    runs as root) they are skipped with the reason instead of failing.
    """
    items.sort(key=lambda item: item.get_closest_marker("maniskill") is not None)
    needing = [item for item in items if _needs_vulkan(item)]
    if not needing:
        return
    problem = _vulkan_problem()
    if problem is None:
        return
    reason = f"no Vulkan device SAPIEN accepts ({problem}): run scripts/install_vulkan.sh as root (Debian 12)"
    if os.environ.get("CRIT_REQUIRE_VULKAN") == "1":  # CI: a missing driver is a failure, not a skip
        raise pytest.UsageError(f"CRIT_REQUIRE_VULKAN=1 but {reason}")
    config.issue_config_time_warning(pytest.PytestWarning(f"skipping {len(needing)} ManiSkill tests: {reason}"), 2)
    for item in needing:
        item.add_marker(pytest.mark.skip(reason=reason))
