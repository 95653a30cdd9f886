"""Coverage of the sequential IS evaluator's interval under other stopping rules and intervals.

    python studies/is_efficiency/is_stopping_rules.py --push-scale 16.009 --truth 1.021e-4 --streams 100 --episodes 3000 --out s.json

Fits one value criticality on the ground-truth pendulum (the default budget), records
``--streams`` independent evaluation streams of ``--episodes`` values ``W_i 1_f`` each (batches of
100, fresh seeds), then replays every rule on the same streams: stop at the first batch meeting
the 20% half-width (the evaluator's rule), the target held for 2 or 3 consecutive batches, a
minimum of failures or episodes, and, at the evaluator's stopping point, other intervals
(Johnson's skewness correction, percentile and BCa bootstrap, an inflated half-width).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
from scipy import stats
from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_write_json
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain
from torchrl_crit.evaluate.evaluator import _wrap as wrap_with_proposal
from torchrl_crit.evaluate.evaluator import run_episodes
from torchrl_crit.evaluate.value_fit import ValueFitConfig, fit_value_criticality

Z = 1.959963984540054
BATCH = 100


def record_streams(scale: float, streams: int, episodes: int, seed: int) -> np.ndarray:
    """``[streams, episodes]`` values ``W 1_f`` under the fitted value proposal."""
    torch.manual_seed(seed)
    domain = PendulumDomain(PendulumConfig(push_scale=scale))
    policy = domain.make_baseline_policy()

    def make_env(s: int):
        return domain.make_base_env(s, num_envs=BATCH)

    proposal = ProposalConfig.value()
    fitted = fit_value_criticality(make_env, policy, domain.make_criticality_model(), ValueFitConfig(proposal=proposal),
                                   in_keys=domain.crit_state_keys, seed=seed + 2, progress=False)
    out = np.zeros((streams, episodes))
    for rep in tqdm(range(streams), desc="streams"):
        env, _ = wrap_with_proposal(make_env(seed + 1000 + rep), None, fitted.model, proposal,
                                    in_keys=domain.crit_state_keys, seed=seed + 1000 + rep)
        values = []
        while sum(v.size for v in values) < episodes:
            batch = run_episodes(env, policy, max_steps=1000)
            values.append((batch.log_weight.exp() * batch.failed).numpy())
        env.close()
        out[rep] = np.concatenate(values)[:episodes]
    return out


def stop(values: np.ndarray, *, patience: int = 1, min_failures: int = 10, min_episodes: int = 0) -> int:
    """Episodes used by the rule (the stream's length if it never stops)."""
    streak = 0
    for n in range(BATCH, values.size + 1, BATCH):
        x = values[:n]
        met = (x > 0).sum() >= min_failures and n >= min_episodes and Z * x.std(ddof=1) / math.sqrt(n) <= 0.2 * x.mean()
        streak = streak + 1 if met else 0
        if streak >= patience:
            return n
    return values.size


def interval(x: np.ndarray, kind: str, seed: int) -> tuple[float, float]:
    """A 95% interval for the mean of ``x``."""
    m, s, n = x.mean(), x.std(ddof=1), x.size
    if kind == "normal":
        return m - Z * s / math.sqrt(n), m + Z * s / math.sqrt(n)
    if kind == "inflated_1.2":
        return m - 1.2 * Z * s / math.sqrt(n), m + 1.2 * Z * s / math.sqrt(n)
    if kind == "johnson":  # Johnson (1978): the mean shifted by g s / (6 n) toward the long tail
        shift = stats.skew(x, bias=False) * s / (6 * n)
        return m + shift - Z * s / math.sqrt(n), m + shift + Z * s / math.sqrt(n)
    method = {"percentile": "percentile", "bca": "BCa"}[kind]
    ci = stats.bootstrap((x,), np.mean, n_resamples=2000, method=method, random_state=seed).confidence_interval
    return float(ci.low), float(ci.high)


def main() -> None:
    """Record, replay, print and write the table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--push-scale", type=float, default=16.009)
    parser.add_argument("--truth", type=float, default=1.021e-4, help="the MC truth at that push scale")
    parser.add_argument("--streams", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--streams-file", type=Path, default=None,
                        help="an .npy of recorded streams: replay it (written there when it does not exist)")
    args = parser.parse_args()
    start = time.perf_counter()
    if args.streams_file is not None and args.streams_file.exists():
        streams = np.load(args.streams_file)
    else:
        streams = record_streams(args.push_scale, args.streams, args.episodes, args.seed)
        if args.streams_file is not None:
            np.save(args.streams_file, streams)
    rows = {}
    rules = {"first batch (evaluator)": {}, "target 2 batches": {"patience": 2}, "target 3 batches": {"patience": 3},
             ">= 100 failures": {"min_failures": 100}, ">= 500 episodes": {"min_episodes": 500}}
    for name, rule in rules.items():
        used = [stop(v, **rule) for v in streams]
        cover = [interval(v[:n], "normal", i)[0] <= args.truth <= interval(v[:n], "normal", i)[1]
                 for i, (v, n) in enumerate(zip(streams, used, strict=True))]
        rows[name] = {"coverage": float(np.mean(cover)), "median_episodes": float(np.median(used))}
    used = [stop(v) for v in streams]
    for kind in ("johnson", "percentile", "bca", "inflated_1.2"):
        cover = []
        for i, (v, n) in enumerate(zip(streams, used, strict=True)):
            low, high = interval(v[:n], kind, i)
            cover.append(low <= args.truth <= high)
        rows[f"interval: {kind}"] = {"coverage": float(np.mean(cover)), "median_episodes": float(np.median(used))}
    for name, row in rows.items():
        c = row["coverage"]
        row["coverage_se"] = math.sqrt(c * (1 - c) / len(streams))
        print(f"{name:28s} coverage {c:.3f} +- {row['coverage_se']:.3f}, median episodes {row['median_episodes']:.0f}")
    atomic_write_json(args.out, {"push_scale": args.push_scale, "truth": args.truth, "streams": args.streams,
                                 "episodes": args.episodes, "rules": rows, "wall_s": time.perf_counter() - start})


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
