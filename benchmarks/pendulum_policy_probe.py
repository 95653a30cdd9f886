"""What a finetuned `env=trip` policy does by saturation streak, and which streaks decide its failure rate.

    python benchmarks/pendulum_policy_probe.py --policy RUN/checkpoints/policy_guided_r1.pt [--episodes 200000]

Prints (1) the policy's deterministic residual on a grid of ``theta x omega`` at streaks ``k = 0, 1, 4``
beside the shipped baseline's pre-tanh ``loc`` (where ``|loc|`` is large, tanh's derivative vanishes),
and (2) the exact Monte Carlo failure rate (``--episodes`` episodes, seed 123, common random numbers)
of the policy, the baseline, and hybrids that replace the policy's action at some streaks: the zero
residual (the PD alone) at ``k >= 1`` or at one ``k``, and the residual against the PD's sign at
``k = 4``. A gap between the policy and "policy at k = 0, zero at k >= 1" says the policy's
streak-dependent part is what is wrong.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from torchrl_crit.domains.pendulum import PendulumDomain, monte_carlo_outcomes
from torchrl_crit.evolve.builders import make_domain

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "pendulum"


def _actor(domain: PendulumDomain, state_dict: dict, hidden: tuple[int, ...]) -> torch.nn.Module:
    actor = domain.make_actor(hidden)
    actor.load_state_dict(state_dict)
    return actor.eval()


def _function(actor: torch.nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    def act(observation: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            params = actor.get_dist_params(TensorDict({"observation": observation.float()}, [observation.shape[0]]))
            action = actor.build_dist_from_params(params).deterministic_sample
        return action.reshape(-1).to(observation.dtype)

    return act


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", type=Path, required=True, help="a policy_<tag>.pt of an env=trip crit-evolve run")
    parser.add_argument("--episodes", type=int, default=200_000)
    args = parser.parse_args()
    env = OmegaConf.load(RECIPE / "env" / "trip.yaml")
    # the loop's own domain builder on the recipe's groups (every PendulumConfig field env=trip sets)
    domain = make_domain(env, OmegaConf.load(RECIPE / "perturbation" / "grid.yaml"),
                         OmegaConf.load(RECIPE / "criticality" / "value.yaml"))
    config = domain.config
    hidden = tuple(env.actor_hidden)
    shipped = torch.load(RECIPE / env.baseline, weights_only=True)
    baseline = _actor(domain, shipped["actor"], tuple(shipped.get("hidden", hidden)))
    policy = _actor(domain, torch.load(args.policy, weights_only=True), hidden)
    trip = config.trip_steps
    pol, base = _function(policy), _function(baseline)

    theta = torch.tensor([-0.3, -0.2, -0.15, -0.1, 0.1, 0.15, 0.2, 0.3])
    omega = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0])
    for streak in (0, 1, trip - 1):
        print(f"k = {streak}: rows theta, columns omega {omega.tolist()}: the policy's residual (the baseline's loc)")
        for t in theta:
            obs = torch.stack([t.expand(len(omega)), omega, torch.full((len(omega),), streak / trip)], -1)
            with torch.no_grad():
                loc = baseline.get_dist_params(TensorDict({"observation": obs}, [len(omega)]))["loc"].reshape(-1)
            action = pol(obs)
            print(f"  {t:+.2f}: " + "  ".join(f"{a:+.2f}({b:+.1f})" for a, b in zip(action, loc, strict=True)))

    def zero(o: torch.Tensor) -> torch.Tensor:
        return torch.zeros(o.shape[0], dtype=o.dtype)

    def against_pd(o: torch.Tensor) -> torch.Tensor:
        return -torch.sign(-config.kp * o[..., 0] - config.kd * o[..., 1])

    def by_streak(choice: dict[int, Callable], default: Callable) -> Callable[[torch.Tensor], torch.Tensor]:
        def act(o: torch.Tensor) -> torch.Tensor:
            k = torch.round(o[..., 2] * trip).long()
            out = default(o)
            for streak, fn in choice.items():
                rows = k == streak
                if rows.any():
                    out[rows] = fn(o[rows])
            return out

        return act

    rows = [("baseline", base), ("policy", pol),
            ("policy at k = 0, zero residual at k >= 1", by_streak({k: zero for k in range(1, trip)}, pol))]
    rows += [(f"policy, zero residual at k = {k} only", by_streak({k: zero}, pol)) for k in range(1, trip)]
    rows += [(f"policy, against the PD at k = {trip - 1}", by_streak({trip - 1: against_pd}, pol))]
    print(f"exact MC, {args.episodes} episodes, seed 123:")
    for name, fn in rows:
        rate = monte_carlo_outcomes(config, args.episodes, policy=fn, seed=123).float().mean().item()
        print(f"  {name:44s} {rate:.3e}")


if __name__ == "__main__":
    main()
