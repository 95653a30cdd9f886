"""Success of the ManiSkill scripted experts and their clones on held-out seeds, without and with forces.

For each task and each force scale (newtons per unit of the ``[-1, 1]^3`` grid), ``--episodes``
episodes from held-out env seeds (``--seed``; training used 0-4 and the checkpoint's own
evaluation 10,000): the scripted expert (its joint-delta labels executed, as in the baseline's
round 0) and the clone (the checkpoint's deterministic policy, as the recipe evaluates it), each
step under a force drawn uniformly from the 11^3 grid (the natural distribution the Monte Carlo
estimate samples). Both arms share the env seeds and the force draws of an episode index. Success
rates with Clopper-Pearson 95% intervals (``scipy.stats.binomtest``); the failure rate of the
recipe is one minus them.

Usage: python studies/maniskill_baselines/maniskill_baselines.py [--tasks StackCube-v1] [--checkpoint recipes/maniskill/baseline.pt]
       [--force-scales 0 0.3 0.6] [--episodes 100] [--seed 20000] [--policies expert clone] [--label-noise 0.15]
       [--out studies/maniskill_baselines/results/maniskill_baselines.json]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from scipy.stats import binomtest
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_write_json

HERE = Path(__file__).parent
RECIPE = HERE.parent / "recipes" / "maniskill"
#: The recipe's horizons (recipes/maniskill/env/both.yaml).
HORIZONS = {str(task): int(steps) for task, steps in OmegaConf.load(RECIPE / "env" / "both.yaml").horizon.items()}


def run_episodes(domain, task: str, policy, episodes: int, seed: int, desc: str, label_noise: float = 0.0) -> list[bool]:
    """Success of each episode; ``policy`` is ``"expert"`` or an actor.

    ``label_noise``: the standard deviation of Gaussian noise added to the expert's 7 joint-delta
    labels (then clipped to [-1, 1]), a proxy for a clone's action errors.
    """
    from torchrl_crit.domains.maniskill.experts import JointDeltaLabeler

    labeler = JointDeltaLabeler(task) if policy == "expert" else None
    env = domain.make_base_env(seed=seed, task=task)
    base = env.base_env._env.maniskill_env
    candidates, natural = domain.space.candidates, domain.space.natural_probs()
    outcomes = []
    for episode in tqdm(range(episodes), desc=desc, leave=False):
        env.set_seed(seed + episode)
        forces = torch.Generator().manual_seed(seed + episode)
        noise = torch.Generator().manual_seed(2**32 + seed + episode)  # its own stream: the forces stay those of the noise-free arm
        td = env.reset()
        success = False
        for _ in range(domain.horizon(task)):
            td.set("perturbation", candidates[torch.multinomial(natural, 1, generator=forces)].reshape(-1))
            if labeler is not None:
                action = torch.as_tensor(labeler(base))
                if label_noise > 0:
                    action[:7] = (action[:7] + label_noise * torch.randn(7, generator=noise)).clamp(-1, 1)
                td.set("action", action)
            else:
                with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                    td = policy(td)
            td = env.step(td)
            if bool(td["next", "done"]):
                success = not bool(td["next", "terminated"])
                break
            td = td["next"]
        outcomes.append(success)
    env.close()
    if labeler is not None:
        labeler.close()
    return outcomes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["StackCube-v1"], choices=list(HORIZONS))
    parser.add_argument("--checkpoint", type=Path, default=RECIPE / "baseline.pt")
    parser.add_argument("--force-scales", type=float, nargs="+", default=[0.0, 0.3])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=20_000, help="first held-out env seed")
    parser.add_argument("--policies", nargs="+", default=["expert", "clone"], choices=["expert", "clone"])
    parser.add_argument("--label-noise", type=float, default=0.0,
                        help="std of Gaussian noise on the expert's joint-delta labels (a proxy for a clone's errors)")
    parser.add_argument("--out", type=Path, default=None, help="JSON of the rates (default: print only)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain

    state = torch.load(args.checkpoint, weights_only=True)
    heads = bool(state["config"].get("task_heads", False))  # one network per task (train_baseline.py --task-heads)
    actor = ManiSkillDomain(ManiSkillConfig(task_heads=heads)).make_actor(tuple(state["config"]["hidden"]))
    actor.load_state_dict(state["actor"])
    rows = []
    for scale in args.force_scales:
        domain = ManiSkillDomain(ManiSkillConfig(force_scale=scale, horizon=HORIZONS))
        for task in args.tasks:
            for name in args.policies:
                start = time.perf_counter()
                outcomes = run_episodes(domain, task, "expert" if name == "expert" else actor, args.episodes,
                                        args.seed, desc=f"{name} {task} {scale} N", label_noise=args.label_noise)
                successes = int(sum(outcomes))
                ci = binomtest(successes, len(outcomes)).proportion_ci(method="exact")
                rows.append({"task": task, "policy": name, "force_scale": scale, "episodes": len(outcomes),
                             "label_noise": args.label_noise if name == "expert" else 0.0,
                             "successes": successes, "success_rate": successes / len(outcomes),
                             "low": float(ci.low), "high": float(ci.high),
                             "wall_s": round(time.perf_counter() - start, 1)})
                print(rows[-1], flush=True)
    print(f"\n{args.checkpoint.name}: success on {args.episodes} held-out seeds from {args.seed}, "
          "a uniform grid force every step")
    print("| task | policy | force scale (N) | success [95% CI] | failures |\n|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['task']} | {row['policy']} | {row['force_scale']:g} | {row['success_rate']:.0%} "
              f"[{row['low']:.0%}, {row['high']:.0%}] | {row['episodes'] - row['successes']} / {row['episodes']} |")
    if args.out is not None:
        checkpoint = args.checkpoint.resolve()  # recorded relative to the repository, not this machine
        checkpoint = checkpoint.relative_to(HERE.parent) if checkpoint.is_relative_to(HERE.parent) else checkpoint
        atomic_write_json(args.out, {"checkpoint": str(checkpoint), "seed": args.seed,
                                     "horizons": {t: HORIZONS[t] for t in args.tasks}, "rows": rows})


if __name__ == "__main__":
    main()
