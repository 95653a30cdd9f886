"""Env steps per second with the CriticalPerturbation transform vs without, on Hopper-v5.

Same env, same random policy, same number of steps; the transformed env scores all 1,331
candidates (11^3 push-force grid) with a small criticality MLP every step. Variants alternate
round by round.

Usage: python benchmarks/transform.py [--steps 2000] [--candidates-per-dim 11] [--hidden 64 64]
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import DoubleToFloat, GymEnv, SerialEnv, TransformedEnv

from torchrl_crit import (
    ApplyPerturbation,
    CriticalityMLP,
    CriticalPerturbation,
    MujocoBodyForce,
    PerturbationSpace,
)


def make_env(space, model, variant):
    env = TransformedEnv(GymEnv("Hopper-v5"), DoubleToFloat())
    if variant in ("apply", "full"):
        env.append_transform(ApplyPerturbation(MujocoBodyForce("torso", scale=20.0), space))
    if variant == "full":
        env.append_transform(CriticalPerturbation(space, model, seed=0))
    return env


def steps_per_second(env, steps: int) -> float:
    env.rollout(50, break_when_any_done=False)  # warm-up
    start = time.perf_counter()
    td = env.rollout(steps, break_when_any_done=False)
    return td.numel() / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--candidates-per-dim", type=int, default=11)
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--serial", type=int, default=4, help="envs in the SerialEnv variant")
    args = parser.parse_args()
    torch.set_num_threads(1)  # one core per env, as in collection
    space = PerturbationSpace.grid(args.candidates_per_dim, dims=3)
    model = CriticalityMLP(11 + 3, tuple(args.hidden)).eval()
    print(f"Hopper-v5, {space.num_candidates} candidates, criticality MLP {args.hidden}, 1 thread")
    print("| setting | base steps/s | + ApplyPerturbation | + CriticalPerturbation | step-time ratio (full/base) |")
    print("|---|---|---|---|---|")
    settings = {
        "1 env": lambda v: make_env(space, model, v),
        f"SerialEnv({args.serial}), transform outside": None,
    }
    for name in settings:
        rates = {"base": [], "apply": [], "full": []}
        for _ in range(args.rounds):
            for variant in rates:
                if name == "1 env":
                    env = make_env(space, model, variant)
                else:
                    inner_variant = "apply" if variant != "base" else "base"
                    env = SerialEnv(args.serial, lambda v=inner_variant: make_env(space, model, v))
                    if variant == "full":
                        env = TransformedEnv(env, CriticalPerturbation(space, model, seed=0))
                steps = args.steps if name == "1 env" else args.steps // args.serial
                rates[variant].append(steps_per_second(env, steps))
                env.close()
        med = {k: sorted(v)[len(v) // 2] for k, v in rates.items()}
        print(f"| {name} | {med['base']:,.0f} | {med['apply']:,.0f} | {med['full']:,.0f} | "
              f"{med['base'] / med['full']:.2f}x |")


if __name__ == "__main__":
    main()
