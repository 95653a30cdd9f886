"""Train the shipped baseline of the go2 recipe: a residual policy over the PD trot, by TorchRL PPO.

The actor (MLP [512, 256, 128], TanhNormal over 12 joint-target corrections) starts at the zero
correction, i.e. the plain PD trot; the value net is separate. PPO (``ClipPPOLoss`` + GAE)
trains it on the quick recipe's env under uniform terrain bumps (the two-stage draw keeps the
perturbation transform cheap; in uniform mode its weights are all 1), with the env's dense
reward: distance gained toward the destination per step, -1 at a failure.

Usage: python recipes/go2/train_baseline.py [--frames 40000] [--out recipes/go2/baseline.pt]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm.auto import tqdm

from torchrl_crit.config.registry import make_domain
from torchrl_crit.core.io import atomic_torch_save

HERE = Path(__file__).parent


def main() -> None:
    """Run PPO, report the deterministic failure rate before and after, write the checkpoint."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=HERE / "baseline.pt")
    parser.add_argument("--frames", type=int, default=40_000)
    parser.add_argument("--frames-per-batch", type=int, default=2_000)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--num-envs", type=int, default=4)
    args = parser.parse_args()
    start = time.perf_counter()
    torch.manual_seed(0)
    env_cfg = OmegaConf.load(HERE / "env" / "go2_quick.yaml")
    pert_cfg = OmegaConf.load(HERE / "perturbation" / "bump_grid.yaml")
    crit_cfg = OmegaConf.load(HERE / "criticality" / "go2.yaml")
    domain = make_domain(env_cfg, pert_cfg, crit_cfg)
    hidden = tuple(env_cfg.actor_hidden)
    actor, value = domain.make_actor(hidden, return_log_prob=True), domain.make_value(hidden)
    placeholder = domain.make_criticality_model().eval()
    collector = Collector(
        lambda: domain.make_env(placeholder, mode="uniform", seed=0, num_envs=args.num_envs), actor,
        frames_per_batch=args.frames_per_batch, total_frames=args.frames,
    )
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=value, average_gae=True)
    loss_fn = ClipPPOLoss(actor, value, clip_epsilon=0.2, entropy_coeff=0.0, critic_coeff=1.0,
                          normalize_advantage=True)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr, eps=1e-5)
    history = []
    for batch in tqdm(collector, total=args.frames // args.frames_per_batch, desc="PPO"):
        batch = batch.reshape(-1)
        with torch.no_grad():
            advantage(batch)
        for _ in range(args.epochs):
            for idx in torch.randperm(batch.numel()).split(250):
                out = loss_fn(batch[idx])
                loss = out["loss_objective"] + out["loss_critic"]
                optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), 1.0)
                optim.step()
        done = batch["next", "done"].reshape(-1)
        failed = batch["next", "terminated"].reshape(-1)
        history.append({"frames": len(history) * args.frames_per_batch, "episodes": int(done.sum()),
                        "failures": int(failed.sum()), "reward": float(batch["next", "reward"].mean())})
        collector.update_policy_weights_()
    collector.shutdown()
    wall = time.perf_counter() - start
    rate = evaluate(domain, actor, placeholder)
    atomic_torch_save({"actor": actor.state_dict(),
                       "config": {"hidden": list(hidden), "domain": "go2"},
                       "train": {"frames": args.frames, "wall_s": wall, "history": history,
                                 "eval_failure_rate_uniform_200": rate}}, args.out)
    print(f"baseline written to {args.out}: PPO on {args.frames} frames in {wall:.0f} s; "
          f"deterministic failure rate {rate:.3f} on 200 uniform episodes")


def evaluate(domain, actor, placeholder, episodes: int = 200) -> float:
    """Failure rate of the deterministic policy on ``episodes`` uniform episodes."""
    from torchrl_crit.data.rollouts import collect_episodes

    def factory(total):
        env = domain.make_env(placeholder, mode="uniform", seed=12_345, num_envs=4)
        return Collector(env, actor, frames_per_batch=800, total_frames=total,
                         exploration_type=ExplorationType.DETERMINISTIC)

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rec = collect_episodes(factory, episodes, domain.failed, keep_steps=False, progress=False)
    return float(rec.failed.float().mean())


if __name__ == "__main__":
    main()
