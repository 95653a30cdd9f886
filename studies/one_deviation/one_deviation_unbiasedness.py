"""High-power unbiasedness check of the one-deviation proposal on the ground-truth pendulum.

One value criticality is fitted (stressed proxy + one guided round); then one long stream of
``--batches`` rollouts of ``--num-envs`` pendulums runs through ``CriticalPerturbation`` with the
one-deviation proposal (partial resets included, the first episode of each sub-env kept, as the
evaluator does). Reported against a plain Monte Carlo truth of ``--truth-episodes`` (no TorchRL):
``E_Q[W]`` (must be 1), the estimate ``mean(W 1_f)`` with its standard error and z (the truth's
error included), the guided failure share, and ``E_Q[W 1_f]`` by deviation slot.

    OMP_NUM_THREADS=1 .venv/bin/python studies/one_deviation/one_deviation_unbiasedness.py --push-scale 20 \
        --batches 75 --seed 20 --out studies/one_deviation/results/one_deviation_unbiasedness_rare.json
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from torchrl_crit.core import keys
from torchrl_crit.core.io import atomic_write_json
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain, monte_carlo_outcomes
from torchrl_crit.evaluate.evaluator import _wrap
from torchrl_crit.evaluate.value_fit import ValueFitConfig, fit_value_criticality


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--push-scale", type=float, default=20.0, help="20: mu ~ 1.8e-3; 30: mu ~ 4.7e-2")
    parser.add_argument("--batches", type=int, default=75)
    parser.add_argument("--num-envs", type=int, default=4000)
    parser.add_argument("--truth-episodes", type=int, default=2_000_000)
    parser.add_argument("--epsilon", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    torch.manual_seed(args.seed)
    domain = PendulumDomain(PendulumConfig(push_scale=args.push_scale))
    policy = domain.make_baseline_policy()
    truth_outcomes = monte_carlo_outcomes(domain.config, args.truth_episodes, seed=args.seed + 7)
    truth = float(truth_outcomes.double().mean())
    fitted = fit_value_criticality(lambda s: domain.make_base_env(s, num_envs=500), policy,
                                   domain.make_criticality_model(),
                                   ValueFitConfig(proxy_episodes=200, rounds=1, round_episodes=200),
                                   in_keys=domain.crit_state_keys, seed=args.seed + 1, progress=False)
    horizon = int(domain.config.horizon)
    proposal = ProposalConfig(epsilon=args.epsilon, kappa="value_excess", deviation_steps=horizon)
    env, _ = _wrap(domain.make_base_env(args.seed + 100, num_envs=args.num_envs), None, fitted.model, proposal,
                   in_keys=domain.crit_state_keys, seed=args.seed + 100)
    failed, weight, slot = [], [], []
    start = time.perf_counter()
    with torch.no_grad():
        for _ in tqdm(range(args.batches), desc="one-deviation stream"):
            data = env.rollout(10 * horizon, policy, break_when_any_done=False, break_when_all_done=True)
            first = data["next", "done"].squeeze(-1).float().argmax(-1)  # each sub-env's first episode
            rows = torch.arange(data.shape[0])
            failed.append(data["next", "terminated"].squeeze(-1)[rows, first])
            weight.append(data["next", keys.EPISODE_LOG_WEIGHT][rows, first].exp())
            slot.append(data[keys.DEVIATION_STEP][rows, 0])
    env.close()
    failed, weight, slot = torch.cat(failed).double(), torch.cat(weight).double(), torch.cat(slot)
    n = failed.numel()
    contribution = weight * failed  # W 1_f
    estimate, std_error = float(contribution.mean()), float(contribution.std()) / math.sqrt(n)
    truth_error = math.sqrt(truth * (1 - truth) / args.truth_episodes)
    by_slot = {f"{lo}-{hi - 1}": {"share": float(((slot >= lo) & (slot < hi)).double().mean()),
                                  "mean_w_failed": float(contribution[(slot >= lo) & (slot < hi)].mean()),
                                  "mean_w": float(weight[(slot >= lo) & (slot < hi)].mean())}
               for lo, hi in ((0, 5), (5, 10), (10, 20), (20, 30), (30, horizon))}
    out = {"command": "studies/one_deviation/one_deviation_unbiasedness.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "push_scale": args.push_scale, "epsilon": args.epsilon, "seed": args.seed,
           "truth": truth, "truth_episodes": args.truth_episodes, "episodes": n,
           "mean_weight": float(weight.mean()), "mean_weight_std_error": float(weight.std()) / math.sqrt(n),
           "estimate": estimate, "std_error": std_error, "relative_error": estimate / truth - 1.0,
           "z_with_truth_error": (estimate - truth) / math.sqrt(std_error**2 + truth_error**2),
           "guided_failure_share": float(failed.mean()),
           "relative_variance_per_episode": float(contribution.var()) / truth**2,
           "monte_carlo_relative_variance": (1 - truth) / truth, "by_slot": by_slot,
           "seconds": time.perf_counter() - start}
    atomic_write_json(args.out, out)
    print({k: v for k, v in out.items() if k != "by_slot"})
    return out


if __name__ == "__main__":
    main()
