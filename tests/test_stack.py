"""The verified stack: fail loudly when torch and torchrl do not match."""

import importlib

import torch


def test_torchrl_cpp_extension_loads():
    # A torch/torchrl mismatch makes this import fail, and PrioritizedSampler then breaks
    # only when first used: fail here, loudly, instead.
    module = importlib.import_module("torchrl._torchrl")
    assert hasattr(module, "SumSegmentTreeFp32")


def test_prioritized_sampler_samples():
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer

    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(16), sampler=PrioritizedSampler(16, alpha=1.0, beta=0.0),
        batch_size=4, priority_key="p",
    )
    rb.extend(TensorDict({"x": torch.arange(16.0), "p": torch.ones(16)}, batch_size=[16]))
    assert rb.sample()["x"].shape == (4,)


def test_versions_in_tested_ranges():
    import tensordict
    import torchrl

    assert torch.__version__.startswith("2.11"), torch.__version__
    assert torchrl.__version__.startswith("0.13"), torchrl.__version__
    assert tensordict.__version__.startswith("0.13"), tensordict.__version__


def test_core_imports_no_simulator_or_lerobot():
    import subprocess
    import sys

    code = (
        "import sys, torchrl_crit.core;"
        "bad = [m for m in ('mujoco', 'lerobot', 'mani_skill', 'libero', 'gymnasium', 'torchrl.envs')"
        " if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_lerobot_ext_never_imports_the_torchrl_adapters():
    import subprocess
    import sys

    code = (
        "import sys, lerobot_ext.selection, lerobot_ext.sampler, lerobot_ext.hub, lerobot_ext.weighting,"
        " lerobot_ext.policies.crit_routed.modeling_crit_routed, lerobot_ext.train;"
        "bad = [m for m in ('torchrl_crit.envs.transforms', 'torchrl_crit.data.samplers', 'torchrl_crit.objectives',"
        " 'torchrl_crit.modules', 'torchrl_crit.envs.appliers') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]


def test_in_ci_a_missing_extra_fails_instead_of_skipping(tmp_path):
    """``CRIT_REQUIRE_EXTRAS=1`` (set by .ci/run, where every extra is installed) turns importorskip into a failure."""
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_probe.py").write_text('import pytest\n\ndef test_probe():\n    pytest.importorskip("no_such_extra_xyz")\n')
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path / "test_probe.py")]
    env = {k: v for k, v in os.environ.items() if k != "CRIT_REQUIRE_EXTRAS"}
    skipped = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    failed = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300,
                            env={**env, "CRIT_REQUIRE_EXTRAS": "1"})
    assert skipped.returncode == 0 and "1 skipped" in skipped.stdout, skipped.stdout[-1000:]
    assert failed.returncode == 1 and "CRIT_REQUIRE_EXTRAS=1: no_such_extra_xyz must import" in failed.stdout
