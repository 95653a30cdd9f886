"""Go2 terrain domain throughput: env steps per second, and the cost of scoring 10,000 bumps.

Part ``env``: TorchRL env steps (policy steps of 20 physics steps at 200 Hz, one bump edit each)
per second with a zero policy, for 1 env, ``SerialEnv(N)`` and ``ParallelEnv(N)``, each with the
perturbation transform in uniform mode over the two-stage partition (625 cells of 16), plus the
plain gymnasium env without TorchRL. Part ``scoring``: per-step cost of scoring all 10,000
candidates with the ``go2`` preset (56 -> 256 -> 256 -> 2) for a batch of states, single-stage
(factored ``CandidateScorer``) and the whole single-stage and two-stage draws.
Variants alternate round by round; 2 threads.

Usage: python benchmarks/go2.py [--part env|scoring|all] [--steps 400] [--envs 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def gym_steps_per_second(steps: int) -> float:
    from torchrl_crit.domains.go2_terrain import Go2TerrainEnv

    env = Go2TerrainEnv(height_range=(-0.05, 0.05))
    rng = np.random.default_rng(0)
    grid = np.linspace(-1, 1, 10)
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        env.add_bump(rng.choice(grid, 4))
        _, _, terminated, truncated, _ = env.step(np.zeros(12))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def torchrl_steps_per_second(domain, model, num_envs: int, steps: int) -> float:
    env = domain.make_env(model, mode="uniform", seed=0, num_envs=num_envs)
    policy = lambda td: td.set("action", torch.zeros(*td.batch_size, 12))  # noqa: E731
    env.rollout(10, policy, break_when_any_done=False)  # warm-up (spawns ParallelEnv workers)
    start = time.perf_counter()
    td = env.rollout(steps // num_envs, policy, break_when_any_done=False)
    rate = td.numel() / (time.perf_counter() - start)
    env.close()
    return rate


def bench_env(args) -> None:
    from torchrl_crit.domains.go2 import Go2Config, Go2Domain

    results: dict[str, list[float]] = {}
    for _ in range(args.rounds):
        results.setdefault("gymnasium env, no TorchRL", []).append(gym_steps_per_second(args.steps))
        for label, parallel, n in (("TorchRL 1 env", False, 1), (f"SerialEnv({args.envs})", False, args.envs),
                                   (f"ParallelEnv({args.envs})", True, args.envs)):
            domain = Go2Domain(Go2Config(cells_per_dim=5, parallel=parallel, env={"height_range": [-0.05, 0.05]}))
            model = domain.make_criticality_model().eval()
            results.setdefault(label, []).append(torchrl_steps_per_second(domain, model, n, args.steps))
    print(f"\nGo2 env steps/s ({args.steps} steps per variant, median of {args.rounds} rounds)")
    print("| variant | steps/s | physics steps/s |\n|---|---|---|")
    for label, rates in results.items():
        med = float(np.median(rates))
        print(f"| {label} | {med:.0f} | {20 * med:.0f} |")


def bench_scoring(args) -> None:
    from torchrl_crit.core.criticality.presets import make_criticality_model
    from torchrl_crit.core.criticality.scoring import CandidateScorer
    from torchrl_crit.core.proposal import ProposalConfig, draw_uniform_natural
    from torchrl_crit.core.space import PerturbationSpace
    from torchrl_crit.core.two_stage import CellPartition, TwoStageProposal

    torch.manual_seed(0)
    space = PerturbationSpace.grid(10, dims=4)
    model = make_criticality_model("go2").eval()
    scorer = CandidateScorer(model, space.candidates)
    partition = CellPartition.from_grid(space, 5)
    reps = CandidateScorer(model, partition.representatives_for(space.candidates))
    two_stage = TwoStageProposal(space, partition, ProposalConfig.go2())
    config = ProposalConfig.go2()
    gen = torch.Generator().manual_seed(0)
    rows = []
    for batch in args.batches:
        state = torch.randn(batch, 52)
        prior = torch.zeros(batch, dtype=torch.float64)
        variants = {
            "score 10,000 (factored)": lambda s=state: scorer(s),
            "single-stage draw (score + q + draw)": lambda s=state, z=prior: (
                draw_uniform_natural(scorer(s), config, episode_log_weight=z, generator=gen)),
            "two-stage draw (625 + 16 scored)": lambda s=state: two_stage.draw(reps, scorer, s, generator=gen),
        }
        times: dict[str, list[float]] = {k: [] for k in variants}
        with torch.no_grad():
            for fn in variants.values():
                fn()
            for _ in range(args.rounds * 10):
                for name, fn in variants.items():
                    start = time.perf_counter()
                    fn()
                    times[name].append(time.perf_counter() - start)
        for name, ts in times.items():
            rows.append((batch, name, 1e3 * float(np.median(ts))))
    print("\nGo2 scoring per policy step (go2 preset, 2 threads, median)")
    print("| states in batch | variant | ms per step |\n|---|---|---|")
    for batch, name, ms in rows:
        print(f"| {batch} | {name} | {ms:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--part", choices=["env", "scoring", "all"], default="all")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--envs", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    args = parser.parse_args()
    torch.set_num_threads(2)
    if args.part in ("scoring", "all"):
        bench_scoring(args)
    if args.part in ("env", "all"):
        bench_env(args)


if __name__ == "__main__":
    main()
