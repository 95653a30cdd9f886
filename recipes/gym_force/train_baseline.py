"""Train the shipped baseline of the gym_force recipe: a TanhNormal actor by behaviour cloning.

The expert is a fixed PD balance controller ``a = clip(k . obs)`` for InvertedPendulum-v5, run
with Gaussian action noise (std 0.3) under uniform push forces (the domain's perturbation). The
actor is fitted by maximum likelihood to the *executed* noisy actions, so its mean follows the
expert and its std (~0.3) gives the exploration that collection rounds need; deterministic
evaluation uses the mean. The result fails a few percent of 50-step episodes under uniform
20 N pushes.

Usage: python recipes/gym_force/train_baseline.py [--out recipes/gym_force/baseline.pt]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.domains.gym_force import GymForceConfig, GymForceDomain

GAINS = torch.tensor([1.0, 10.0, 1.0, 2.0])


def expert_action(obs: torch.Tensor) -> torch.Tensor:
    """The PD expert: ``clip(k . obs, -3, 3)``."""
    return (obs @ GAINS).clamp(-3, 3).unsqueeze(-1)


def main() -> None:
    """Collect expert states, fit the actor, write the checkpoint."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("baseline.pt"))
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--epochs", type=int, default=60)
    args = parser.parse_args()
    start = time.perf_counter()
    torch.manual_seed(0)
    domain = GymForceDomain(GymForceConfig())
    noisy = TensorDictModule(lambda o: (expert_action(o) + 0.3 * torch.randn(*o.shape[:-1], 1)).clamp(-2.97, 2.97),
                             in_keys=["observation"], out_keys=["action"])
    env_fn = lambda: domain.make_env(domain.make_criticality_model().eval(), mode="uniform", seed=0)  # noqa: E731
    collector = Collector(env_fn, noisy, frames_per_batch=2000, total_frames=args.frames)
    batches = list(collector)
    collector.shutdown()
    obs = torch.cat([b["observation"].reshape(-1, domain.observation_dim) for b in batches])
    target = torch.cat([b["action"].reshape(-1, 1) for b in batches])  # the executed (noisy) actions
    actor = domain.make_actor()
    optim = torch.optim.Adam(actor.parameters(), lr=3e-3)
    from tensordict import TensorDict

    for _ in range(args.epochs):
        for idx in torch.randperm(len(obs)).split(256):
            td = TensorDict({"observation": obs[idx]}, [len(idx)])
            loss = -actor.get_dist(td).log_prob(target[idx]).mean()
            optim.zero_grad()
            loss.backward()
            optim.step()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        mean = actor(TensorDict({"observation": obs[:2000]}, [2000]))["action"]
    mae = (mean - expert_action(obs[:2000])).abs().mean().item()  # mean vs the noise-free expert
    wall = time.perf_counter() - start
    atomic_torch_save({"actor": actor.state_dict(), "config": {"hidden": [64, 64], "env_id": domain.config.env_id},
                       "train": {"frames": args.frames, "epochs": args.epochs, "wall_s": wall, "mae": mae}}, args.out)
    print(f"baseline written to {args.out}: BC on {len(obs)} states, action MAE {mae:.3f}, {wall:.0f} s")


if __name__ == "__main__":
    main()
