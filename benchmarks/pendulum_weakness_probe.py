"""Where can a pendulum baseline be weak? The exact failure rate of the linear residual with a local defect.

    python benchmarks/pendulum_weakness_probe.py [--episodes 1000000] [--push-scale 18.92] [--seed 123]

The baseline candidate of ``env=weak`` is the grid-searched linear residual ``a = clip(-10 theta -
4 omega, -1, 1)`` with a defect in one region of ``(theta, omega)``: the residual reversed
(``rev``) or switched off (``off``) there. For each region this prints the exact Monte Carlo
failure rate (common random numbers: the same ``--seed`` for all), its ratio to the defect-free
residual's, and how often the region is visited (share of all policy steps). A defect is a weakness
worth finding when it raises the rate a lot; it is one that uniform data rarely show when its
region is rarely visited.
"""

from __future__ import annotations

import argparse

import torch

from torchrl_crit.domains.pendulum import PendulumConfig, linear_residual, monte_carlo_outcomes


def _away(o: torch.Tensor) -> torch.Tensor:
    return o[..., 0] * o[..., 1] > 0  # moving away from upright


REGIONS = {
    "away, |omega| > 0.6": lambda o: _away(o) & (o[..., 1].abs() > 0.6),
    "away, |omega| > 0.8": lambda o: _away(o) & (o[..., 1].abs() > 0.8),
    "|omega| > 0.6 (env=weak's)": lambda o: o[..., 1].abs() > 0.6,
    "|omega| > 0.9": lambda o: o[..., 1].abs() > 0.9,
    "|omega| > 1.2": lambda o: o[..., 1].abs() > 1.2,
    "returning, |omega| > 0.5": lambda o: ~_away(o) & (o[..., 1].abs() > 0.5),
    "returning, |omega| > 0.8": lambda o: ~_away(o) & (o[..., 1].abs() > 0.8),
    "|theta| > 0.1, |omega| > 0.6": lambda o: (o[..., 0].abs() > 0.1) & (o[..., 1].abs() > 0.6),
    "|theta| > 0.15": lambda o: o[..., 0].abs() > 0.15,
    "|theta| > 0.2": lambda o: o[..., 0].abs() > 0.2,
    "0.25 < |theta| < 0.5, away": lambda o: _away(o) & (o[..., 0].abs() > 0.25) & (o[..., 0].abs() < 0.5),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1_000_000)
    parser.add_argument("--push-scale", type=float, default=18.92)
    parser.add_argument("--seed", type=int, default=123)
    args = parser.parse_args()
    config = PendulumConfig(push_scale=args.push_scale)
    clean = monte_carlo_outcomes(config, args.episodes, policy=linear_residual, seed=args.seed).float().mean().item()
    print(f"linear residual: {clean:.3e}\n\n| region | defect | failure rate | x the residual's | visits per step |")
    print("|---|---|---|---|---|")
    for name, region in REGIONS.items():
        for defect in ("rev", "off"):
            visits = [0]

            def policy(observation, region=region, defect=defect, visits=visits):
                inside = region(observation)
                visits[0] += int(inside.sum())
                action = linear_residual(observation)
                return torch.where(inside, -action if defect == "rev" else torch.zeros_like(action), action)

            rate = monte_carlo_outcomes(config, args.episodes, policy=policy, seed=args.seed).float().mean().item()
            cell = name.replace("|", "\\|")  # a markdown table cell
            print(f"| {cell} | {defect} | {rate:.2e} | {rate / clean:.1f} | {visits[0] / (args.episodes * config.horizon):.1e} |",
                  flush=True)


if __name__ == "__main__":
    main()
