"""Write the shipped baselines of the pendulum recipe: the PD controller alone, or one with a local weakness.

The pendulum's env applies ``u = clip(-kp theta - kd omega + residual_scale * action)``: the
policy is the residual.

- ``--kind pd`` (``baseline.pt``, the default): the stabilising PD controller by itself, so nothing
  is trained: the TanhNormal actor of ``PendulumDomain.make_actor`` starts with a zero last layer
  (``actor_init_gain = 0``), whose deterministic action is 0. Its weakness is global (its gains
  are too low everywhere), so uniform data fix it as well as guided data (studies/evolve_effect/README.md).
- ``--kind fast_reversed`` (``weak_baseline.pt``, ``env=weak``): a residual that is right almost
  everywhere and wrong where only the rarer pushes lead: the best linear residual
  ``a = clip(-10 theta - 4 omega, -1, 1)`` (grid-searched), reversed once ``|omega| > fast_omega``
  (a smooth switch over 0.03 rad/s). The actor learns it by regression of its deterministic
  action on states around the upright position (its exploration scale held at the zero-residual
  actor's, so collection explores alike). A policy that undoes the reversal fails ~10x less.
- ``--kind trip_unaware`` (``trip_baseline.pt``, ``env=trip``): the best linear residual on a
  motor with an overcurrent protection (``trip_steps`` 5, push 15), blind to the saturation streak
  it observes: it holds the torque at the limit through a long recovery and trips (1.18e-3, nearly
  all trips); easing off for the step before a trip fails ~30x less (3.8e-5).

The script prints the exact Monte Carlo failure rate of what it wrote (10^6 episodes, seed 123)
at ``--push-scale``.

Usage: python recipes/pendulum/train_baseline.py [--kind pd|fast_reversed|trip_unaware] [--out PATH]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.domains.pendulum import (
    PendulumConfig,
    PendulumDomain,
    linear_residual,
    monte_carlo_failure_rate,
)

HERE = Path(__file__).parent
OUT = {"pd": HERE / "baseline.pt", "fast_reversed": HERE / "weak_baseline.pt", "trip_unaware": HERE / "trip_baseline.pt"}


def fast_reversed_residual(observation: torch.Tensor, fast_omega: float) -> torch.Tensor:
    """:func:`linear_residual`, its sign flipped where ``|omega| > fast_omega`` (smoothly over 0.03 rad/s)."""
    switch = torch.sigmoid((observation[..., 1].abs() - fast_omega) / 0.03)
    return linear_residual(observation) * (1.0 - 2.0 * switch)  # +1 below the threshold, -1 above


def fit_residual(actor: torch.nn.Module, target, config: PendulumConfig, *, steps: int = 4000, batch: int = 4096) -> float:
    """Regress the actor's deterministic action on ``target`` (exploration scale kept); the last mean squared error.

    Where ``config`` has a trip, the observations carry the saturation streak ``k / trip_steps``, ``k``
    uniform over ``0 .. trip_steps - 1`` (the values an episode that has not tripped can show).
    """
    params = actor.module[0]  # the TensorDictModule writing loc and scale
    trip_steps = config.trip_steps
    with torch.no_grad():
        scale0 = params(TensorDict({"observation": torch.zeros(1, config.observation_dim)}, [1]))["scale"]
    optim = torch.optim.Adam(actor.parameters(), lr=3e-3)
    for step in range(steps):
        half = batch // 2  # half near upright (where episodes live), half over the whole box
        theta = torch.cat([0.15 * torch.randn(half), torch.empty(half).uniform_(-0.9, 0.9)])
        omega = torch.cat([0.8 * torch.randn(half), torch.empty(half).uniform_(-3.0, 3.0)])
        observation = torch.stack([theta, omega], -1)
        if trip_steps:
            streak = torch.randint(0, trip_steps, (batch,)).float() / trip_steps
            observation = torch.cat([observation, streak[:, None]], -1)
        out = params(TensorDict({"observation": observation}, [batch]))
        action = actor.get_dist(out).deterministic_sample.reshape(-1)
        action_error = (action - target(observation)).pow(2).mean()
        loss = action_error + (out["scale"] - scale0).pow(2).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
        if step == 3 * steps // 4:  # the last quarter at a third of the rate
            for group in optim.param_groups:
                group["lr"] = 1e-3
    return action_error.item()


def main() -> None:
    """Build (and for a weak baseline, fit) the actor, check it, write the checkpoint."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kind", choices=tuple(OUT), default="pd")
    parser.add_argument("--out", type=Path, default=None, help="default: baseline.pt / weak_baseline.pt beside this")
    parser.add_argument("--hidden", type=int, nargs="+", default=[32, 32])
    parser.add_argument("--fast-omega", type=float, default=0.6, help="|omega| beyond which the weak residual flips")
    parser.add_argument("--push-scale", type=float, default=None,
                        help="for the printed exact failure rate (default: 18.92; trip_unaware: 15)")
    args = parser.parse_args()
    out = args.out or OUT[args.kind]
    # trip_unaware: env=trip's settings, read from its recipe option (recipes/pendulum/env/trip.yaml)
    trip = OmegaConf.load(HERE / "env" / "trip.yaml") if args.kind == "trip_unaware" else None
    trip_steps = int(trip.trip_steps) if trip is not None else 0
    push_scale = args.push_scale or (float(trip.push_scale) if trip is not None else 18.92)
    config = PendulumConfig(push_scale=push_scale, trip_steps=trip_steps)
    torch.manual_seed(0)
    actor = PendulumDomain(config).make_actor(tuple(args.hidden))
    if args.kind == "pd":
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = actor(TensorDict({"observation": torch.randn(64, 2)}, [64]))["action"]
        if action.abs().max() > 1e-6:
            raise RuntimeError(f"the baseline's residual is not zero (max {action.abs().max():.2e})")
        what = "the PD controller (zero residual)"
    elif args.kind == "fast_reversed":
        error = fit_residual(actor, lambda obs: fast_reversed_residual(obs, args.fast_omega), config)
        what = f"the linear residual reversed beyond |omega| {args.fast_omega} (regression MSE {error:.1e})"
    else:
        error = fit_residual(actor, linear_residual, config)
        what = f"the linear residual, blind to the saturation streak (trip_steps {trip_steps}; regression MSE {error:.1e})"
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        failures, episodes = monte_carlo_failure_rate(config, 1_000_000, policy=actor, seed=123)
    atomic_torch_save({"actor": actor.state_dict(), "hidden": list(args.hidden)}, out)
    print(f"wrote {out}: {what}; exact failure rate at push {push_scale}: {failures / episodes:.3e}")


if __name__ == "__main__":
    main()
