"""ManiSkill3 env steps per second with and without the criticality transform (1,331 forces).

Same env (CPU backend, state obs, ``pd_joint_delta_pos``), same zero policy, same number of
steps. Variants: the plain TorchRL env (``GymWrapper`` over the wrapped ManiSkill env), + the force
applier, + ``CriticalPerturbation`` in the paper's ManiSkill mode scoring all 1,331 candidates per
step with the ``maniskill`` preset (5-layer residual MLP, 512 wide) and a 128-wide one. Variants alternate round by
round; 2 threads.

Usage: python benchmarks/maniskill.py [--task StackCube-v1] [--steps 300] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def make(domain, variant: str, task: str, width: int | None = None):
    from torchrl.envs import GymWrapper, TransformedEnv

    from torchrl_crit.core.proposal import ProposalConfig
    from torchrl_crit.envs.transforms import CriticalPerturbation

    if variant == "plain":
        return GymWrapper(domain.make_gym_env(task))
    env = domain.make_base_env(seed=0, task=task)
    if variant == "transform":
        model = domain.make_criticality_model((width,) if width else None).eval()
        env = TransformedEnv(env, CriticalPerturbation(domain.space, model,
                                                       proposal=ProposalConfig.maniskill(), seed=0,
                                                       in_keys=list(domain.crit_state_keys)))
    return env


def steps_per_second(env, steps: int) -> float:
    policy = lambda td: td.set("action", torch.zeros(*td.batch_size, 8))  # noqa: E731
    env.rollout(10, policy, break_when_any_done=False)
    start = time.perf_counter()
    td = env.rollout(steps, policy, break_when_any_done=False)
    return td.numel() / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="StackCube-v1")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--widths", type=int, nargs="+", default=[512, 128],
                        help="criticality widths of the transform variant (512: the maniskill preset)")
    args = parser.parse_args()
    torch.set_num_threads(2)
    from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain

    domain = ManiSkillDomain(ManiSkillConfig(task=args.task))
    envs = {"plain": make(domain, "plain", args.task), "applier": make(domain, "applier", args.task)}
    for width in args.widths:
        envs[f"transform (width {width})"] = make(domain, "transform", args.task, width)
    rates: dict[str, list[float]] = {v: [] for v in envs}
    for _ in range(args.rounds):
        for variant, env in envs.items():
            rates[variant].append(steps_per_second(env, args.steps))
    base = float(np.median(rates["plain"]))
    print(f"\n{args.task}: env steps/s ({args.steps} steps, median of {args.rounds} rounds, 2 threads)")
    print("| variant | steps/s | ms/step | step time vs plain |\n|---|---|---|---|")
    for variant, values in rates.items():
        med = float(np.median(values))
        print(f"| {variant} | {med:.0f} | {1e3 / med:.2f} | {base / med:.2f}x |")


if __name__ == "__main__":
    main()
