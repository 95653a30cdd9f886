"""How much variance the one-deviation IS really has, from the stratified reference's one-obstacle episodes.

A sequential IS run reports the half-width its own sample shows. Where a few failures carry large
weights and are seldom drawn, the sample does not show them and the run stops early with a CI that
is too narrow. On flat ground with rare obstacles (``perturbation=flat_obstacles``) the failures
worth the weights can be audited directly: replay the stratified reference's ``K = 1`` episodes (one
obstacle from ``P(. | not flat)`` at a uniform slot, same seeds as
``studies/go2_reference/go2_stratified_reference.py``), score the obstacle's state with the value model ``V``
and compute, for each ``(eps, rho, delta, tau)``, the ratio ``r = q(obstacle) / P(obstacle)`` of the
evaluation's proposal ``q = eps P + delta P_tau + (1 - eps - delta) P (V - rho U)_+ / Z`` at the slot
(``P_tau ~ P^tau``, the defensive component) and the mean ratio ``r_flat`` of
the flat bumps. Under the one-deviation mixture such an episode is drawn ``m = (r + (H - 1) r_flat) /
H`` times as often as under ``P`` and weighs ``W = 1 / m``, so the ``K = 1`` part of the estimator has

    E_q[(W F)^2] = E_P[W F] = pi_1 E[F / m | K = 1],   relative variance = E_q[(W F)^2] / mu_1^2 - 1,

against Monte Carlo's ``1 / mu_1 - 1`` (``r_flat`` is the flat bumps' mean at the obstacle's state,
the same at every flat step: an approximation). ``n = (z / d)^2`` times the relative variance
episodes reach a relative half-width ``d``. ``K >= 2`` episodes (~5% of the rate) are left out.

Usage:
    OMP_NUM_THREADS=1 python studies/go2_evaluator/go2_is_variance_audit.py \
        --criticality studies/go2_evaluator/results/go2_flat_obstacles_value_seed3.pt --blocks 10 \
        --out studies/go2_evaluator/results/go2_flat_obstacles_variance_audit_seed3.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "go2_reference"))
import go2_stratified_reference as ref  # noqa: E402

from torchrl_crit.core import keys  # noqa: E402
from torchrl_crit.core.io import atomic_write_json  # noqa: E402
from torchrl_crit.core.proposal import mixture_proposal  # noqa: E402


class ProbedPolicy(ref.ScheduledBumpPolicy):
    """The scheduled policy that, at the obstacle's draw, records ``V`` of every candidate there."""

    def __init__(self, actor, candidates, schedule, slot: int, scorer, in_key) -> None:
        super().__init__(actor, candidates, schedule)
        self.slot, self.scorer, self.in_key, self.values = slot, scorer, in_key, None

    def __call__(self, tensordict):
        tensordict = super().__call__(tensordict)
        if int(tensordict[keys.DRAW_STEP].reshape(-1)[0]) == self.slot:
            self.values = self.scorer(tensordict[self.in_key].reshape(1, -1)).reshape(-1).double()
        return tensordict


def ratios(values: torch.Tensor, natural: torch.Tensor, obstacle: int, flats: torch.Tensor, *, eps: float,
           rho: float, delta: float = 0.0, tau: float = 1.0) -> tuple[float, float]:
    """``q / P`` at the obstacle and ``q``'s mean ratio over the flat bumps, for the evaluation's proposal
    ``q = eps P + delta P_tau + (1 - eps - delta) P (V - rho U)_+ / Z`` (:func:`tc.mixture_proposal`)."""
    q = mixture_proposal(values[None], epsilon=eps, kappa="value_excess", natural=natural, excess_ratio=rho,
                         defensive_weight=delta, defensive_temperature=tau)[0]
    return float(q[obstacle] / natural[obstacle]), float(q[flats].sum() / natural[flats].sum())


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--perturbation", default="flat_obstacles")
    parser.add_argument("--criticality", type=Path, required=True, help="a value model (crit-eval --save-criticality)")
    parser.add_argument("--blocks", type=int, default=10, help="K = 1 blocks of the reference to replay (100 episodes each)")
    parser.add_argument("--block", type=int, default=100, help="episodes per block, as the reference's")
    parser.add_argument("--seed", type=int, default=0, help="the reference's --seed")
    parser.add_argument("--epsilons", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.3, 0.5])
    parser.add_argument("--rhos", type=float, nargs="+", default=[1.0, 1.5, 2.0, 3.0])
    parser.add_argument("--defensive-weights", type=float, nargs="+", default=[0.0],
                        help="delta: q's share drawn from P^tau (evaluation.proposal.defensive_weight)")
    parser.add_argument("--defensive-temperatures", type=float, nargs="+", default=[0.1],
                        help="tau of P^tau (evaluation.proposal.defensive_temperature)")
    parser.add_argument("--half-width", type=float, default=0.2)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    from scipy import stats
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_crit.core.criticality.scoring import CandidateScorer
    from torchrl_crit.core.fit import load_criticality

    torch.set_num_threads(1)
    settings = ref.recipe_settings(args.perturbation, [])
    domain, actor = ref.make_domain_and_baseline(settings)
    split = ref.flat_split(domain.space)
    horizon = domain.env_config.max_steps
    scorer = CandidateScorer(load_criticality(args.criticality)[0], domain.space.candidates)
    settings_grid = {f"{eps}/{rho}/{delta}/{tau}": (eps, rho, delta, tau)  # tau only matters where delta > 0
                     for delta in args.defensive_weights
                     for tau in (args.defensive_temperatures if delta > 0 else [1.0])
                     for eps in args.epsilons for rho in args.rhos}
    natural = domain.space.natural_probs().double()
    episodes = []
    bar = tqdm(total=args.blocks * args.block, desc="K = 1 episodes", disable=args.no_progress)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for block in range(args.blocks):
            seed = ref.block_seed(args.seed, 1, block)  # the reference's stratum-1 seeds
            torch.manual_seed(seed)
            env = ref.uniform_env(domain, seed)
            rng = np.random.default_rng(seed)
            for _ in range(args.block):
                schedule = ref.draw_schedule(rng, split, horizon, 1)
                slot = int(np.flatnonzero(domain.space.candidates[schedule, 3].abs().numpy() > 1e-6)[0])
                policy = ProbedPolicy(actor, domain.space.candidates, schedule, slot, scorer, domain.crit_state_keys[0])
                data = env.rollout(horizon, policy, break_when_any_done=True)
                row = {"slot": slot, "obstacle": schedule[slot], "failed": int(data["next", "terminated"][-1].item()),
                       "steps": int(data.numel())}
                if policy.values is not None:  # the episode reached its obstacle
                    row["ratios"] = {key: ratios(policy.values, natural, schedule[slot], split["flats"], eps=eps,
                                                 rho=rho, delta=delta, tau=tau) for key, (eps, rho, delta, tau)
                                     in settings_grid.items()}
                episodes.append(row)
                bar.update()
            env.close()
    bar.close()
    failed = np.array([e["failed"] for e in episodes], dtype=np.float64)
    reached = [e for e in episodes if "ratios" in e]
    if any(e["failed"] for e in episodes if "ratios" not in e):
        raise SystemExit("an episode failed before its obstacle: the K = 1 audit does not hold for this regime")
    if failed.sum() == 0:
        raise SystemExit(f"no failure among the {len(episodes)} K = 1 episodes: replay more --blocks")
    pi_1 = float(stats.binom.pmf(1, horizon, split["p_obstacle"]))
    h_1 = float(failed.mean())
    mu_1 = pi_1 * h_1
    z = float(stats.norm.ppf(0.975))
    f = np.array([e["failed"] for e in reached], dtype=np.float64)
    table = []
    for key, (eps, rho, delta, tau) in settings_grid.items():
        at_obstacle, flat = np.array([e["ratios"][key] for e in reached]).T
        m = (at_obstacle + (horizon - 1) * flat) / horizon  # q / P of the whole episode
        second = pi_1 * float((f / m).sum()) / len(episodes)  # E_q[(W F)^2] = E_P[W F], W = 1 / m
        relative_variance = second / mu_1**2 - 1.0
        table.append({"epsilon": eps, "excess_ratio": rho, "defensive_weight": delta,
                      "defensive_temperature": tau, "relative_variance": relative_variance,
                      "episodes_to_half_width": (z / args.half_width) ** 2 * relative_variance,
                      "failure_share_undersampled": float((f * (m < 1)).sum() / max(f.sum(), 1)),
                      "failure_share_m_below_10": float((f * (m < 10)).sum() / max(f.sum(), 1))})
    out = {"command": "studies/go2_evaluator/go2_is_variance_audit.py " + " ".join(argv or sys.argv[1:]),
           "code_version": ref.code_version(), "criticality": str(args.criticality), "episodes": len(episodes),
           "failures": int(failed.sum()), "h_1": h_1, "pi_1": pi_1, "mu_1": mu_1,
           "monte_carlo_relative_variance": 1.0 / mu_1 - 1.0,
           "monte_carlo_episodes_to_half_width": (z / args.half_width) ** 2 * (1.0 / mu_1 - 1.0),
           "table": table}
    atomic_write_json(args.out, out)
    for row in table:
        print(f"eps {row['epsilon']:<5} rho {row['excess_ratio']:<4} delta {row['defensive_weight']:<4} "
              f"tau {row['defensive_temperature']:<4} relative variance {row['relative_variance']:7.1f} "
              f"(Monte Carlo {out['monte_carlo_relative_variance']:.0f}); episodes to +-{args.half_width:.0%} "
              f"{row['episodes_to_half_width']:7.0f}; failures drawn less often than under P "
              f"{row['failure_share_undersampled']:.1%}")
    return out


if __name__ == "__main__":
    main()
