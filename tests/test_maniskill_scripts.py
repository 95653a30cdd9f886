"""The ManiSkill recipe's training scripts at tiny scale, each in its own process (SAPIEN starts there, not in
pytest's process: these run beside the other tests; tests/test_domain_maniskill.py holds the in-process ones)."""

import pytest
import torch

pytest.importorskip("mani_skill")
pytestmark = pytest.mark.vulkan


def test_ppo_script_cpu_path_trains_evaluates_and_writes_a_checkpoint_the_recipe_loads(tmp_path):
    """recipes/maniskill/train_ppo.py at tiny scale on the CPU backend (its GPU path is the same code):
    two PPO batches from the shipped clone, a deterministic evaluation, a checkpoint the recipe's actor loads."""
    import subprocess
    import sys
    from pathlib import Path

    from torchrl_crit.domains.maniskill import ManiSkillDomain

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "ppo.pt"
    cmd = [sys.executable, "recipes/maniskill/train_ppo.py", "--sim-backend", "cpu", "--envs-per-task", "1",
           "--device", "cpu", "--steps-per-env", "10", "--total-frames", "40", "--minibatches", "2", "--epochs", "1",
           "--eval-episodes", "1", "--out", str(out)]
    result = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    state = torch.load(out, weights_only=True)
    assert [h["frames"] for h in state["train"]["history"]] == [20, 40]  # 2 tasks x 10 steps per batch
    assert set(state["train"]["eval_success_no_force"]) == {"StackCube-v1", "PegInsertionSide-v1"}
    actor = ManiSkillDomain().make_actor(tuple(state["config"]["hidden"]))
    actor.load_state_dict(state["actor"])  # what Evolve.baseline() does with env.baseline=<file>
    init = torch.load(root / "recipes" / "maniskill" / "baseline_both.pt", weights_only=True)["actor"]
    assert any(not torch.equal(init[k], v) for k, v in state["actor"].items())  # PPO moved the clone

    bad = subprocess.run([sys.executable, "recipes/maniskill/train_ppo.py", "--sim-backend", "cpu",
                          "--envs-per-task", "4", "--device", "cpu", "--out", str(tmp_path / "bad.pt")],
                         cwd=root, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "one env per process" in bad.stderr and not (tmp_path / "bad.pt").exists()


def test_baseline_script_bc_and_dagger_write_a_checkpoint_the_recipe_loads(tmp_path):
    """recipes/maniskill/train_baseline.py at tiny scale: one expert episode, BC, one DAgger round
    (the clone's visited states labelled and added), evaluation, a checkpoint the recipe's actor loads."""
    import subprocess
    import sys
    from pathlib import Path

    from torchrl_crit.domains.maniskill import ManiSkillDomain

    pytest.importorskip("mani_skill")
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "clone.pt"
    cmd = [sys.executable, "recipes/maniskill/train_baseline.py", "--tasks", "StackCube-v1", "--episodes", "1",
           "--dagger-rounds", "1", "--epochs", "1", "--eval-episodes", "1", "--hidden", "16", "16", "--out", str(out)]
    result = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    state = torch.load(out, weights_only=True)
    history = state["train"]["history"]
    assert [h["round"] for h in history] == [0, 1]
    assert 0 < history[0]["transitions"] <= 80 and history[1]["transitions"] > history[0]["transitions"]  # DAgger added states
    assert history[0]["rollout_success"]["StackCube-v1"] in (0.0, 1.0)
    assert state["config"]["horizon"] == {"StackCube-v1": 80}  # env/both.yaml's
    actor = ManiSkillDomain().make_actor(tuple(state["config"]["hidden"]))
    actor.load_state_dict(state["actor"])  # what Evolve.baseline() does with env.baseline=<file>
