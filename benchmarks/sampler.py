"""Draws per second: EpisodeWeightSampler vs TorchRL's PrioritizedSampler(alpha=1, beta=0).

Both samplers get the same transition weights W (episodes of 50 steps, log W ~ N(0, 2)) in a
TensorDictReplayBuffer over LazyTensorStorage, and draw batches of 256; the timings alternate
between the two samplers round by round.

Usage: python benchmarks/sampler.py [--sizes 10000 100000 1000000] [--batch 256]
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer

from torchrl_crit import EpisodeWeightSampler
from torchrl_crit.data.samplers import EPISODE_FINAL_LOG_WEIGHT


def make_data(n: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    episodes = (n + 49) // 50
    log_w = (2.0 * torch.randn(episodes, generator=g, dtype=torch.float64)).repeat_interleave(50)[:n]
    return TensorDict({"obs": torch.randn(n, 4, generator=g), EPISODE_FINAL_LOG_WEIGHT: log_w,
                       "priority": log_w.exp().float()}, [n])


def draws_per_second(rb: TensorDictReplayBuffer, batch: int, seconds: float) -> float:
    rb.sample(batch)  # warm-up (builds the CDF / the trees)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        rb.sample(batch)
        count += batch
    return count / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--seconds", type=float, default=1.0)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}")
    print("| transitions | EpisodeWeightSampler draws/s | PrioritizedSampler draws/s | ratio |")
    print("|---|---|---|---|")
    for n in args.sizes:
        data = make_data(n)
        ours = TensorDictReplayBuffer(storage=LazyTensorStorage(n), sampler=EpisodeWeightSampler(),
                                      generator=torch.Generator().manual_seed(0))
        ours.extend(data)
        prio = TensorDictReplayBuffer(storage=LazyTensorStorage(n), sampler=PrioritizedSampler(n, alpha=1.0, beta=0.0),
                                      priority_key="priority", generator=torch.Generator().manual_seed(0))
        prio.extend(data)
        rates = {"ours": [], "prio": []}
        for _ in range(args.rounds):
            rates["ours"].append(draws_per_second(ours, args.batch, args.seconds))
            rates["prio"].append(draws_per_second(prio, args.batch, args.seconds))
        a, b = sorted(rates["ours"])[args.rounds // 2], sorted(rates["prio"])[args.rounds // 2]
        print(f"| {n:,} | {a:,.0f} | {b:,.0f} | {a / b:.2f}x |")


if __name__ == "__main__":
    main()
