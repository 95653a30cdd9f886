"""Train the tiny recipe's base policy: a state-based ACT on scripted-expert demonstrations.

Records ``--per-task`` expert demonstrations per task (seeds 200,000+, disjoint from the recipe's
pool 100,000+ and demo 500,000+ seeds), trains ACT with ``lerobot-train`` on CPU, copies the final
``pretrained_model`` to ``recipes/libero/baseline`` (and the demonstrations to
``recipes/libero/baseline_demos``) and reports its success rate on the first
official states. Run: ``OMP_NUM_THREADS=1 python recipes/libero/train_baseline.py``.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from lerobot_ext.libero.demos import ScriptedPickPlace, record_demonstrations
from lerobot_ext.libero.env import official_initial_states
from lerobot_ext.libero.pool import generate_initial_state_pool
from lerobot_ext.libero.recipe import RolloutConfig, _train, make_runner
from lerobot_ext.libero.rollout import jobs_for_states

TASKS = [("libero_object", 0), ("libero_object", 5)]
ACT_ARGS = ["--policy.type=act", "--policy.dim_model=128", "--policy.n_heads=4", "--policy.dim_feedforward=256",
            "--policy.n_encoder_layers=2", "--policy.n_decoder_layers=1", "--policy.use_vae=false",
            "--policy.chunk_size=10", "--policy.n_action_steps=5",
            '--policy.normalization_mapping={"VISUAL": "MEAN_STD", "STATE": "MEAN_STD", "ENV": "MEAN_STD", '
            '"ACTION": "MEAN_STD"}', "--policy.pretrained_backbone_weights=null",
            "--num_workers=0", "--log_freq=100"]


def main() -> None:
    """Record, train, copy and evaluate the baseline."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--per-task", type=int, default=25)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--work", default="outputs/libero_baseline")
    parser.add_argument("--eval-states", type=int, default=10)
    args = parser.parse_args()
    start = time.time()
    work = Path(args.work)
    episodes = []
    for suite, task_id in TASKS:
        pool = generate_initial_state_pool(suite, task_id, args.per_task, first_seed=200_000, progress=False)
        episodes += [(suite, task_id, s, int(seed)) for s, seed in zip(pool.states, pool.seeds, strict=False)]
    root = work / "demos"
    if not root.exists():
        record_demonstrations(root, "local/libero_baseline_demos", episodes, pad_to=110,
                              expert=ScriptedPickPlace(action_noise=0.3))
    model = _train(["--dataset.repo_id=local/libero_baseline_demos", f"--dataset.root={root}", *ACT_ARGS,
                    f"--steps={args.steps}", f"--batch_size={args.batch_size}", f"--save_freq={args.steps}"],
                   work / "train", device="cpu")
    target = Path(__file__).parent / "baseline"
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(model, target)
    demos = Path(__file__).parent / "baseline_demos"  # the tiny recipe selects from these demonstrations
    shutil.rmtree(demos, ignore_errors=True)
    shutil.copytree(root, demos)
    print(f"trained in {time.time() - start:.0f} s -> {target}")
    jobs = []
    for suite, task_id in TASKS:
        jobs += jobs_for_states(suite, task_id, official_initial_states(suite, task_id)[: args.eval_states],
                                source="official")
    runner = make_runner(target, RolloutConfig(num_envs=5, cameras=False, episode_length=200),
                         work / "eval.jsonl", pad_to=110, device="cpu")
    records = runner.run(jobs)
    for suite, task_id in TASKS:
        ok = [r["success"] for r in records if r["task_id"] == task_id]
        print(f"{suite}/{task_id}: success {sum(ok)}/{len(ok)}")
    print(f"total {time.time() - start:.0f} s")


if __name__ == "__main__":
    main()
