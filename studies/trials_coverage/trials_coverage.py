"""Coverage and width of the real-robot trial estimate against a simulated operator with a known failure rate.

The operator fails a configuration with a known probability (a logistic rule: the banana far from
the plate fails; ~2.4% of the workspace). One uniform round of ``--fit-trials`` trials trains the
``real_robot`` criticality preset; then, ``--reps`` times, a fresh plan of ``--trials`` guided trials
(10,000 candidates, eps 0.1, with replacement) is drawn, the operator's outcomes simulated and the
IS estimate with its 95% CI computed, the calibrated mid-p gamma (the default: its tails simulated under the plan's
``C``), the uncalibrated mid-p gamma and the percentile bootstrap (``lerobot_ext.trials``: the same
``draw_plan`` -> outcomes -> ``estimate_trials`` path as ``crit-trials``, which falls back to the uncalibrated
interval where ``C`` saw fewer than 20 failures or the outcomes fail its model check); beside it uniform trials
on the same budget with the exact Clopper-Pearson interval. Reports coverage of the truth (a
200,000-configuration Monte Carlo of the rule) and the mean CI width per arm, and (diagnostics,
``guided_interval_variants``) the guided plans' coverage under the mid-p gamma interval with its
extra event's weight scaled by 0 / 0.3 / 0.5 / 1 and a Jeffreys-type gamma. Writes a JSON.

Usage:
    python studies/trials_coverage/trials_coverage.py [--reps 300] [--trials 100] [--fit-trials 2000] [--epsilon 0.1] [--seed 0] \\
        [--slip-rate 0.0] [--out studies/trials_coverage/results/trials_coverage.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def failure_probability(features, slip_rate: float = 0.0):
    """The simulated operator: P(failure | configuration) from the banana's distance to the plate (pixels).

    ``slip_rate``: a failure anywhere with this probability besides (a slip that no configuration
    explains, so ``C`` cannot steer to it: ``p = s + (1 - s) logistic``).
    """
    import numpy as np

    distance = np.hypot(features[:, 2] - features[:, 0], features[:, 3] - features[:, 1])
    return slip_rate + (1.0 - slip_rate) / (1.0 + np.exp(-(distance - 230.0) / 12.0))


def scaled_midp_interval(values, weights, fraction: float, confidence: float = 0.95) -> tuple[float, float]:
    """The mid-p gamma interval with the extra event's weight scaled by ``fraction`` (1: uncalibrated ``gamma_midp``; a diagnostic)."""
    from scipy import stats
    from scipy.optimize import brentq

    n, alpha = values.size, 1.0 - confidence
    y, spread, extra = values.mean(), float((values**2).sum()) / n**2, fraction * float(weights.mean()) / n
    observed = stats.gamma(y**2 / spread, scale=spread / y) if y > 0 else None
    if extra == 0:
        return (0.0, 0.0) if observed is None else (float(observed.ppf(alpha / 2)), float(observed.ppf(1 - alpha / 2)))
    more = stats.gamma((y + extra) ** 2 / (spread + extra**2), scale=(spread + extra**2) / (y + extra))
    if observed is None:
        return 0.0, float(more.ppf(1 - alpha))

    def midp(rate):
        return 0.5 * (observed.cdf(rate) + more.cdf(rate))

    top = float(max(observed.ppf(1 - 1e-12), more.ppf(1 - 1e-12)))
    return (float(brentq(lambda r: midp(r) - alpha / 2, 0.0, top)),
            float(brentq(lambda r: midp(r) - (1 - alpha / 2), 0.0, top)))


def jeffreys_gamma_interval(values, weights, confidence: float = 0.95) -> tuple[float, float]:
    """One gamma with half an extra event of the mean weight (the Jeffreys Poisson interval at unit weights)."""
    from scipy import stats

    n, alpha = values.size, 1.0 - confidence
    y, spread, extra = values.mean(), float((values**2).sum()) / n**2, float(weights.mean()) / n
    mean, var = y + extra / 2, spread + extra**2 / 2
    law = stats.gamma(mean**2 / var, scale=var / mean)
    return (0.0 if y <= 0 else float(law.ppf(alpha / 2))), min(1.0, float(law.ppf(1 - alpha / 2)))


FRACTIONS = (0.0, 0.3, 0.5, 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reps", type=int, default=300)
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--fit-trials", type=int, default=2000)
    parser.add_argument("--epsilon", type=float, default=0.1, help="mixture weight of P (the paper: 0.1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--slip-rate", type=float, default=0.0,
                        help="the operator also fails anywhere with this probability (default 0: the distance rule only)")
    parser.add_argument("--out", type=Path, default=ROOT / "studies" / "trials_coverage" / "results" / "trials_coverage.json")
    args = parser.parse_args()
    import numpy as np
    import torch
    from tqdm.auto import tqdm

    from lerobot_ext.trials.outcomes import estimate_trials, outcomes_from_flags
    from lerobot_ext.trials.plan import (
        Workspace,
        configuration_features,
        draw_plan,
        sample_candidates,
    )
    from torchrl_crit.core.criticality.presets import get_preset, make_criticality_model
    from torchrl_crit.core.fit import fit_criticality, predict_proba
    from torchrl_crit.core.io import atomic_write_json

    torch.manual_seed(args.seed)
    workspace = Workspace(plate_x=(40, 280), plate_y=(40, 200), banana_x=(40, 280), banana_y=(40, 200),
                          banana_length=60, min_separation=70)
    truth_features = configuration_features(workspace, sample_candidates(workspace, 200_000, seed=args.seed + 99))
    truth = float(failure_probability(truth_features, args.slip_rate).mean())
    rng = np.random.default_rng(args.seed)
    fit_configs = sample_candidates(workspace, args.fit_trials, seed=args.seed + 7)
    fit_features = configuration_features(workspace, fit_configs)
    fit_failed = rng.random(args.fit_trials) < failure_probability(fit_features, args.slip_rate)
    model = make_criticality_model("real_robot")
    config = dataclasses.replace(get_preset("real_robot").fit, progress=False)
    start = time.perf_counter()
    fitted = fit_criticality(model, torch.as_tensor(fit_features, dtype=torch.float32),
                             torch.as_tensor(fit_failed, dtype=torch.float32), config=config)
    model.eval()
    fit_seconds = time.perf_counter() - start
    # the fitted C's own rate: how far its level is off (the calibrated CI rescales it)
    model_rate = float(predict_proba(model, torch.as_tensor(truth_features, dtype=torch.float32)).mean())
    arms: dict[str, dict[str, list[float]]] = {arm: {"rate": [], "low": [], "high": []}
                                               for arm in ("guided", "guided_gamma_midp", "guided_bootstrap", "uniform")}
    guided_plans, calibrated_share = [], []
    for rep in tqdm(range(args.reps), desc="plan -> record -> estimate"):
        for arm, arm_model in (("guided", model), ("uniform", None)):
            plan = draw_plan(arm_model, workspace, num_trials=args.trials, epsilon=args.epsilon,
                             seed=args.seed * 100_000 + rep, fit_failures=int(fit_failed.sum()))  # as crit-trials plan
            features = plan.table[[c for c in plan.table if c.startswith("f_")]].to_numpy()
            failed = np.random.default_rng([args.seed, rep, arm == "guided"]).random(len(features)) \
                < failure_probability(features, args.slip_rate)
            outcomes = outcomes_from_flags(plan, failed)
            if arm == "guided":  # per-trial W 1_f and W, for the interval variants below
                weights = plan.table["w"].to_numpy(float)
                guided_plans.append((weights * failed, weights))
            est = estimate_trials(plan, outcomes, n_boot=1000, seed=rep)["policies"]["policy"]  # the default CI
            for key in ("rate", "low", "high"):
                arms[arm][key].append(est[key])
            if arm == "guided":
                calibrated_share.append(est["interval_used"] == "calibrated")
            for interval in ("gamma_midp", "bootstrap") if arm == "guided" else ():  # the same plan, other CIs
                est = estimate_trials(plan, outcomes, n_boot=1000, seed=rep, interval=interval)["policies"]["policy"]
                for key in ("rate", "low", "high"):
                    arms[f"guided_{interval}"][key].append(est[key])
    summary = {}
    for arm, values in arms.items():
        low, high, rate = (np.array(values[k]) for k in ("low", "high", "rate"))
        summary[arm] = {"coverage": float(np.mean((low <= truth) & (truth <= high))),
                        "mean_width": float(np.mean(high - low)), "mean_rate": float(rate.mean()),
                        "rate_std": float(rate.std(ddof=1)), "upper_misses": float(np.mean(high < truth)),
                        "lower_misses": float(np.mean(low > truth))}
    variants = {f"extra_event_x{f:g}": [scaled_midp_interval(v, w, f) for v, w in guided_plans] for f in FRACTIONS}
    variants["jeffreys_gamma"] = [jeffreys_gamma_interval(v, w) for v, w in guided_plans]
    variant_summary = {}
    for name, intervals in variants.items():  # the same plans and outcomes, other intervals (diagnostics)
        low, high = np.array(intervals).T
        variant_summary[name] = {"coverage": float(np.mean((low <= truth) & (truth <= high))),
                                 "mean_width": float(np.mean(high - low)), "upper_misses": float(np.mean(high < truth)),
                                 "lower_misses": float(np.mean(low > truth))}
    record = {"what": "coverage of the truth and CI width of crit-trials' estimate vs uniform trials, simulated operator",
              "truth": truth, "reps": args.reps, "trials": args.trials, "fit_trials": args.fit_trials,
              "fit_failures": int(fit_failed.sum()), "fit_val_metrics": fitted.val_metrics,
              "fit_seconds": fit_seconds, "model_mean_C": model_rate, "epsilon": args.epsilon, "seed": args.seed, "slip_rate": args.slip_rate,
              "arms": summary, "guided_calibrated_share": float(np.mean(calibrated_share)),
              "guided_interval_variants": variant_summary}
    atomic_write_json(args.out, record)
    print({arm: {k: round(v, 4) for k, v in s.items()} for arm, s in summary.items()}, "truth", round(truth, 4))
    print({name: {k: round(v, 4) for k, v in s.items()} for name, s in variant_summary.items()})


if __name__ == "__main__":
    main()
