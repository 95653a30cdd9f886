"""IS vs Monte Carlo on the ground-truth pendulum: episodes to a 20% CI half-width, coverage, wall time.

    python studies/is_efficiency/is_efficiency.py --failure-rate 1e-3 --fits 4 --replications 10 --seed 0 --out r.json

1. finds the push scale of the target rate (bisection on Monte Carlo, common random numbers);
2. computes the truth by Monte Carlo (``--truth-episodes``, no TorchRL: seconds per 10^6);
3. fits ``--fits`` value criticalities, each with its own seed and initial weights, within the stated budget
   (stressed proxy + guided refits): what a user meets is one fit, so coverage is counted over fits too;
4. runs the sequential IS evaluator ``--replications`` times per fit to a 20% half-width.

Seeds come from one table (:func:`seeds`): fit ``f`` of ``--seed s`` owns the band
``[s * SEED_STRIDE + f * FIT_STRIDE, + FIT_STRIDE)``, wider than one evaluation's sub-env seeds, so no two
fits, replications or ``--seed`` values share an episode; fit 0 of ``--seed 0`` keeps the env seeds of the
single-fit runs before ``--fits`` (fit seed 2, replication seeds 1000 + r).

``is_episodes_20pct_median`` counts the fitting budget: ``gain`` = MC episodes / IS episodes (fit + evaluation).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_write_json
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.domains.pendulum import (
    PendulumConfig,
    PendulumDomain,
    find_push_scale,
    monte_carlo_failure_rate,
)
from torchrl_crit.evaluate.evaluator import evaluate_failure_rate
from torchrl_crit.evaluate.value_fit import ValueFitConfig, fit_value_criticality

REGIMES = {"decisive": 8.0, "accumulating": 0.0}  # the natural distribution's tail
FIT_STRIDE = 20_000_000  # > an evaluation's sub-env seed span (100 sub-envs x SUB_ENV_SEED_STRIDE 100,003)
SEED_STRIDE = 1_000 * FIT_STRIDE  # room for 1,000 fits per --seed


def seeds(seed: int, fit: int, replication: int | None = None) -> int:
    """The seed table: ``(--seed, fit) -> fit seed``, or ``(--seed, fit, replication) -> evaluation seed``.

    Examples:
        >>> seeds(0, 0), seeds(0, 0, 3), seeds(1, 2, 0) - seeds(1, 2)
        (2, 1003, 998)
    """
    base = seed * SEED_STRIDE + fit * FIT_STRIDE
    return base + 2 if replication is None else base + 1000 + replication


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--failure-rate", type=float, required=True)
    parser.add_argument("--replications", type=int, default=20, help="evaluations per fit")
    parser.add_argument("--fits", type=int, default=1, help="independently fitted value models")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--regime", choices=sorted(REGIMES), default="decisive")
    parser.add_argument("--push-scale", type=float, default=None, help="skip the search")
    parser.add_argument("--truth-episodes", type=int, default=None, help="default max(10^6, 2000 / rate)")
    parser.add_argument("--proxy-episodes", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--round-episodes", type=int, default=200)
    parser.add_argument("--epsilon", type=float, default=0.05)
    parser.add_argument("--gate-ratio", type=float, default=2.0)
    parser.add_argument("--batch", type=int, default=100, help="episodes per IS batch (stopping checks)")
    parser.add_argument("--max-episodes", type=int, default=20_000)
    parser.add_argument("--targets", choices=["outcome", "bootstrap"], default="bootstrap",
                        help="value labels: episode outcomes (future-ratio weights) or fitted value iteration")
    parser.add_argument("--bootstrap-iterations", type=int, default=40)
    parser.add_argument("--proxy-temperature", type=float, default=0.5)
    parser.add_argument("--proxy-tilt", type=float, default=0.0, help="P' ~ P^T exp(tilt |a| / max |a|)")
    args = parser.parse_args(argv)
    if not 0 < args.failure_rate < 1 or args.replications < 1 or args.fits < 1:
        parser.error("--failure-rate must lie in (0, 1), --replications and --fits be >= 1")
    if args.replications >= FIT_STRIDE - 1000:
        parser.error(f"--replications must be < {FIT_STRIDE - 1000} (the seed table's band per fit)")

    torch.manual_seed(args.seed)  # the push-scale search (fit 0's initial weights are seeded the same way below)
    base = PendulumConfig(tail=REGIMES[args.regime])
    t0 = time.perf_counter()
    scale = args.push_scale or find_push_scale(base, args.failure_rate, seed=args.seed)
    config = replace(base, push_scale=scale)
    truth_episodes = args.truth_episodes or max(10**6, int(2000 / args.failure_rate))
    start = time.perf_counter()
    failures, n = monte_carlo_failure_rate(config, truth_episodes, seed=args.seed + 1, progress=True)
    mc_wall = time.perf_counter() - start
    mu = failures / n
    print(f"push_scale {scale:.3f}: truth {mu:.4g} ({failures} / {n}, {mc_wall:.1f} s)")

    domain = PendulumDomain(config)
    policy = domain.make_baseline_policy()

    def make_env(seed: int):
        return domain.make_base_env(seed, num_envs=args.batch)

    proposal = ProposalConfig.value(epsilon=args.epsilon, gate_ratio=args.gate_ratio)
    fit_config = ValueFitConfig(proxy_episodes=args.proxy_episodes, rounds=args.rounds,
                                round_episodes=args.round_episodes, proposal=proposal, targets=args.targets,
                                bootstrap_iterations=args.bootstrap_iterations,
                                proxy_temperature=args.proxy_temperature, proxy_tilt=args.proxy_tilt)
    z = 1.959963984540054
    mc_20 = z**2 * (1 - mu) / (mu * 0.2**2)
    fits, runs = [], []
    for fit in range(args.fits):
        torch.manual_seed(args.seed * SEED_STRIDE + fit * FIT_STRIDE)  # this fit's initial weights
        start = time.perf_counter()
        fitted = fit_value_criticality(make_env, policy, domain.make_criticality_model(), fit_config,
                                       in_keys=domain.crit_state_keys, seed=seeds(args.seed, fit))
        fit_wall = time.perf_counter() - start
        for record in fitted.rounds:
            print(f"fit {fit} round", record)
        fit_runs = []
        for rep in tqdm(range(args.replications), desc=f"fit {fit}: IS replications"):
            result = evaluate_failure_rate(make_env, policy, fitted.model, proposal, in_keys=domain.crit_state_keys,
                                           rel_half_width=0.2, max_episodes=args.max_episodes,
                                           seed=seeds(args.seed, fit, rep), progress=False)
            est = result.estimate
            fit_runs.append({"fit": fit, "rate": est.rate, "low": est.low, "high": est.high,
                             "episodes": result.episodes, "fit_episodes": fitted.episodes,
                             "failures": result.failures, "ess": result.ess, "stopped_by": result.stopped_by,
                             "max_weight_share": result.max_weight_share, "wall_s": result.scoring_seconds +
                             result.simulation_seconds, "scoring_s": result.scoring_seconds})
        median = statistics.median(r["episodes"] for r in fit_runs)
        fits.append({"fit": fit, "seed": seeds(args.seed, fit), "fit_episodes": fitted.episodes,
                     "fit_wall_s": fit_wall, "fit_rounds": fitted.rounds,
                     "coverage": sum(r["low"] <= mu <= r["high"] for r in fit_runs) / len(fit_runs),
                     "mean_is_estimate": statistics.fmean(r["rate"] for r in fit_runs),
                     "is_episodes_20pct_median": median + fitted.episodes,
                     "gain": mc_20 / (median + fitted.episodes)})
        runs += fit_runs
    is_20 = statistics.median(r["episodes"] + r["fit_episodes"] for r in runs)  # one fit per user: its episodes count
    is_wall = sum(r["wall_s"] for r in runs) / sum(r["episodes"] for r in runs)
    fit_wall = statistics.fmean(f["fit_wall_s"] for f in fits)
    results = {
        "regime": args.regime, "push_scale": scale, "config": asdict(config),
        "truth_rate": mu, "truth_failures": failures, "truth_episodes": n,
        "mc_episodes_20pct": mc_20,
        "fits": len(fits), "replications_per_fit": args.replications,
        "fit_budget_episodes": fits[0]["fit_episodes"], "fit_wall_s": fit_wall,
        "is_episodes_20pct_median": is_20, "gain": mc_20 / is_20,
        "coverage": sum(r["low"] <= mu <= r["high"] for r in runs) / len(runs),
        "replications": len(runs),
        "wall_s_mc_per_episode": mc_wall / n, "wall_s_is_per_episode": is_wall,
        "mean_is_estimate": statistics.fmean(r["rate"] for r in runs),
        "proposal": asdict(proposal), "targets": args.targets, "seed": args.seed, "per_fit": fits, "runs": runs,
        "command": "studies/is_efficiency/is_efficiency.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "total_wall_s": time.perf_counter() - t0,
    }
    # wall-clock gain: MC's time for its 20% episodes vs the median IS run plus the fit
    is_eval_median = statistics.median(r["episodes"] for r in runs)
    results["wall_gain"] = (mc_20 * results["wall_s_mc_per_episode"]) / (is_eval_median * is_wall + fit_wall)
    atomic_write_json(args.out, results)
    print(json.dumps({k: v for k, v in results.items() if k not in ("runs", "per_fit", "config")}, indent=1))
    for fit in fits:
        print(f"fit {fit['fit']}: coverage {fit['coverage']:.2f}, gain {fit['gain']:.0f}x, "
              f"mean IS / truth {fit['mean_is_estimate'] / mu:.3f}")
    return results


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
