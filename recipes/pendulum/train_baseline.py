"""Write the shipped baseline of the pendulum recipe: the PD controller alone (zero residual).

The pendulum's env applies ``u = clip(-kp theta - kd omega + residual_scale * action)``: the
policy is the residual. The baseline is the stabilising PD controller by itself, so nothing is
trained: the TanhNormal actor of ``PendulumDomain.make_actor`` starts with a zero last layer
(``actor_init_gain = 0``), whose deterministic action is 0. The script checks that and writes it;
its failure rate is ``monte_carlo_failure_rate`` of the recipe's push scale (the truth).

Usage: python recipes/pendulum/train_baseline.py [--out recipes/pendulum/baseline.pt]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.domains.pendulum import PendulumDomain


def main() -> None:
    """Build the zero-residual actor, check its action, write the checkpoint."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("baseline.pt"))
    parser.add_argument("--hidden", type=int, nargs="+", default=[32, 32])
    args = parser.parse_args()
    torch.manual_seed(0)
    actor = PendulumDomain().make_actor(tuple(args.hidden))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(TensorDict({"observation": torch.randn(64, 2)}, [64]))["action"]
    if action.abs().max() > 1e-6:
        raise RuntimeError(f"the baseline's residual is not zero (max {action.abs().max():.2e})")
    atomic_torch_save({"actor": actor.state_dict(), "hidden": list(args.hidden)}, args.out)
    print(f"wrote {args.out}: the PD controller (zero residual)")


if __name__ == "__main__":
    main()
