"""The one-deviation proposal against the per-step one, on the ground-truth pendulum, through the evaluator.

One value criticality is fitted (stressed proxy + one guided round); then each proposal evaluates the
baseline in ``--replications`` independent runs of ``--episodes`` episodes (no stopping), through
``evaluate_failure_rate`` (the TorchRL transform in a batched env, partial resets included). Reported
per proposal: the mean of the estimates against the exact Monte Carlo truth (z), the relative
variance per episode (``n Var(mu_hat) / mu^2``, Monte Carlo: ``(1 - mu) / mu``) and the coverage of the
95% CIs. The fit is shared, so the two proposals are compared on the same ``V``.

    OMP_NUM_THREADS=1 .venv/bin/python studies/one_deviation/one_deviation_pendulum.py --replications 150 \
        --out studies/one_deviation/results/one_deviation_pendulum.json
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_write_json
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain, monte_carlo_failure_rate
from torchrl_crit.evaluate.evaluator import evaluate_failure_rate
from torchrl_crit.evaluate.value_fit import ValueFitConfig, fit_value_criticality


def replication_seed(seed: int, rep: int) -> int:
    """The env / draw seed of replication ``rep`` of run ``seed``: disjoint across runs.

    (Until 2026-12-18 it was ``seed + 100 + rep``, so ``--seed 1``'s replications were ``--seed 0``'s
    shifted by one: the runs recorded in studies/one_deviation/results/one_deviation_pendulum*.json are correlated.)
    """
    return seed * 1_000_003 + 100 + rep


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--push-scale", type=float, default=20.0, help="mu ~ 1.7e-3 (the evaluator test's setting)")
    parser.add_argument("--replications", type=int, default=150)
    parser.add_argument("--episodes", type=int, default=1000, help="episodes per replication")
    parser.add_argument("--truth-episodes", type=int, default=2_000_000)
    parser.add_argument("--epsilon", type=float, default=0.05)
    parser.add_argument("--kappa", choices=["value_excess", "value"], default="value_excess",
                        help="the one-deviation proposal's shape")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--proposals", nargs="+", choices=["one_deviation", "per_step"],
                        default=["one_deviation", "per_step"])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    domain = PendulumDomain(PendulumConfig(push_scale=args.push_scale))
    failures, n = monte_carlo_failure_rate(domain.config, args.truth_episodes, seed=args.seed)
    truth = failures / n
    policy = domain.make_baseline_policy()

    def make_env(seed: int):
        return domain.make_base_env(seed, num_envs=500)

    fitted = fit_value_criticality(make_env, policy, domain.make_criticality_model(),
                                   ValueFitConfig(proxy_episodes=200, rounds=1, round_episodes=200),
                                   in_keys=domain.crit_state_keys, seed=args.seed + 1, progress=False)
    horizon = int(domain.config.horizon)
    proposals = {"one_deviation": ProposalConfig(epsilon=args.epsilon, kappa=args.kappa, deviation_steps=horizon),
                 "per_step": ProposalConfig.value(epsilon=args.epsilon)}
    out = {"command": "studies/one_deviation/one_deviation_pendulum.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "truth": truth,
           "truth_episodes": n, "monte_carlo_relative_variance": (1 - truth) / truth, "episodes": args.episodes,
           "replications": args.replications, "horizon": horizon, "proposals": {}}
    for name in args.proposals:
        proposal = proposals[name]
        estimates, covered, start = [], 0, time.perf_counter()
        for rep in tqdm(range(args.replications), desc=name):
            result = evaluate_failure_rate(make_env, policy, fitted.model, proposal, in_keys=domain.crit_state_keys,
                                           rel_half_width=1e-9, min_failures=1, max_episodes=args.episodes,
                                           seed=replication_seed(args.seed, rep), progress=False)
            est = result.estimate
            estimates.append(est.rate)
            covered += est.low <= truth <= est.high
        estimates = np.asarray(estimates)
        out["proposals"][name] = {
            "mean": float(estimates.mean()),
            "z": float((estimates.mean() - truth) / (estimates.std(ddof=1) / math.sqrt(len(estimates)))),
            # the truth is a Monte Carlo estimate too: its standard error enters the comparison
            "z_with_truth_error": float((estimates.mean() - truth) / math.sqrt(
                estimates.var(ddof=1) / len(estimates) + truth * (1 - truth) / n)),
            "relative_variance_per_episode": float(estimates.var(ddof=1) * args.episodes / truth**2),
            "coverage": covered / len(estimates), "seconds": time.perf_counter() - start}
        print(name, out["proposals"][name], flush=True)
    atomic_write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
