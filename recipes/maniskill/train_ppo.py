"""Train the maniskill recipe's multi-task policy with PPO on ManiSkill's GPU simulation, through TorchRL.

The GPU path of the baseline: ``--envs-per-task`` parallel simulations of each task in one
:class:`~torchrl_crit.domains.maniskill.batched.ManiSkillBatchedEnv` (the recipe's 50-D
observation: padded state + task one-hot; ManiSkill's normalised dense reward; success
terminates), collected by TorchRL's ``Collector``, advantages by ``GAE``, updates by
``ClipPPOLoss`` over a ``ReplayBuffer`` sampled without replacement. The actor is the recipe's own
(:meth:`ManiSkillDomain.make_actor`), by default started from the BC + DAgger clone
(``--init``), so the run finetunes rather than learns from scratch. Training stops at
``--total-frames`` or after ``--max-minutes``, whichever comes first; the policy is then
evaluated deterministically per task on ``--eval-episodes`` fresh episodes of the same simulation
and written, atomically, as a checkpoint the recipe loads (``env.baseline=<file>``; it is the
shared network of ``baseline_both.pt``, so ``env=both``, whose default actor has one network per
task, takes it with ``env.task_heads=false``).

Hyperparameters follow ManiSkill's own PPO baseline for state observations (gamma 0.8, lambda
0.9, 50 steps per env per batch, lr 3e-4, clip 0.2, target KL 0.1 stops an update early); the
defaults are sized for <= 8 minutes on one H100 (2 x 1,024 envs, 7 minutes of training, a
minute for start and evaluation). ``--sim-backend cpu --envs-per-task 1 --device cpu`` runs
the same code on a CPU at tiny scale (what CI does); it learns nothing useful there.

Usage: python recipes/maniskill/train_ppo.py [--tasks StackCube-v1 PegInsertionSide-v1]
       [--envs-per-task 1024] [--total-frames 50_000_000] [--max-minutes 7] [--init recipes/maniskill/baseline_both.pt]
       [--sim-backend gpu] [--device cuda] [--out recipes/maniskill/baseline_ppo.pt]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm.auto import tqdm
from train_baseline import (  # env/both.yaml's, read once beside this script (its folder is on sys.path)
    HORIZONS,
    ONE_HOT_TASKS,
)

from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.domains.base import InputStandardizer
from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain
from torchrl_crit.domains.maniskill.batched import ManiSkillBatchedEnv

HERE = Path(__file__).parent


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, checked (a CUDA device where asked, one env per task on the CPU backend)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(ONE_HOT_TASKS), choices=list(ONE_HOT_TASKS))
    parser.add_argument("--envs-per-task", type=int, default=1024)
    parser.add_argument("--steps-per-env", type=int, default=50, help="steps per env per collected batch")
    parser.add_argument("--total-frames", type=int, default=50_000_000, help="0: only evaluate --init")
    parser.add_argument("--max-minutes", type=float, default=7.0, help="stop training after this wall time")
    parser.add_argument("--init", type=Path, default=HERE / "baseline_both.pt",
                        help="checkpoint to start the actor from ('none': a fresh actor)")
    parser.add_argument("--hidden", type=int, nargs="+", default=None,
                        help="actor widths (default: the --init checkpoint's; 512 512 for a fresh actor)")
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--gamma", type=float, default=0.8)
    parser.add_argument("--lmbda", type=float, default=0.9)
    parser.add_argument("--clip", type=float, default=0.2)
    parser.add_argument("--epochs", type=int, default=4, help="update epochs per batch")
    parser.add_argument("--minibatches", type=int, default=32, help="minibatches per epoch")
    parser.add_argument("--target-kl", type=float, default=0.1, help="stop a batch's update above this KL")
    parser.add_argument("--eval-episodes", type=int, default=1024, help="per task")
    parser.add_argument("--sim-backend", choices=["gpu", "cpu"], default="gpu")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=HERE / "baseline_ppo.pt")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error("--device cuda but no CUDA device is visible: on a CPU run with --sim-backend cpu "
                     "--envs-per-task 1 --device cpu")
    if args.sim_backend == "cpu" and args.envs_per_task != 1:
        parser.error("ManiSkill's CPU backend runs one env per process: pass --envs-per-task 1")
    return args


def make_actor_and_value(domain: ManiSkillDomain, args: argparse.Namespace):
    """The recipe's actor (from ``--init`` unless 'none') and a fresh value net."""
    init = None if str(args.init).lower() == "none" else torch.load(args.init, weights_only=True)
    hidden = tuple(args.hidden or (init["config"]["hidden"] if init is not None else (512, 512)))
    actor = domain.make_actor(hidden, return_log_prob=True)
    if init is not None:
        actor.load_state_dict(init["actor"])
    return actor, domain.make_value(hidden), hidden, init is not None


def standardised_value(actor, value):
    """``value`` behind a copy of the actor's (fitted) input standardiser: the state mixes metres and velocities."""
    import copy

    from tensordict.nn import TensorDictModule

    standardizer = copy.deepcopy(next(m for m in actor.modules() if isinstance(m, InputStandardizer)))
    return TensorDictModule(torch.nn.Sequential(standardizer, value.module), in_keys=value.in_keys,
                            out_keys=value.out_keys)


def make_collector(env: ManiSkillBatchedEnv, actor, args: argparse.Namespace) -> Collector:
    """TorchRL's collector: ``--steps-per-env`` steps of every sub-env per batch, sampled actions."""
    return Collector(env, actor, frames_per_batch=env.batch_size.numel() * args.steps_per_env,
                             total_frames=-1, device=args.device,  # endless: the loop stops it and keeps the env
                             exploration_type=ExplorationType.RANDOM)


def train(env: ManiSkillBatchedEnv, actor, value, args: argparse.Namespace, start: float) -> list[dict]:
    """PPO until ``--total-frames`` or ``--max-minutes``; the history of every batch."""
    collector = make_collector(env, actor, args)
    advantage = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=value, average_gae=True)
    loss_module = ClipPPOLoss(actor, value, clip_epsilon=args.clip, entropy_coeff=0.0, critic_coeff=0.5,
                              normalize_advantage=True)
    optim = torch.optim.Adam(loss_module.parameters(), lr=args.lr)
    frames_per_batch = collector.frames_per_batch
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames_per_batch, device=args.device),
                          sampler=SamplerWithoutReplacement(), batch_size=max(1, frames_per_batch // args.minibatches))
    history = []
    progress = tqdm(total=args.total_frames, desc="PPO frames", unit="frame")
    for batch in collector:
        with torch.no_grad():
            advantage(batch)
        buffer.empty()
        buffer.extend(batch.reshape(-1))
        kl_stop = False
        for _ in range(args.epochs):
            for minibatch in buffer:
                losses = loss_module(minibatch)
                loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), 0.5)
                optim.step()
                kl_stop = float(losses.get("kl_approx", torch.zeros(()))) > args.target_kl
                if kl_stop:
                    break
            if kl_stop:
                break
        collector.update_policy_weights_()
        ends = batch["next", "done"]
        history.append({"frames": progress.n + batch.numel(),
                        "episodes_ended": int(ends.sum()),
                        "success_share": float(batch["next", "terminated"].sum() / ends.sum().clamp_min(1)),
                        "reward_mean": float(batch["next", "reward"].mean()), "loss": float(loss.detach()),
                        "wall_s": round(time.perf_counter() - start, 1)})
        progress.update(batch.numel())
        progress.set_postfix(success=f"{history[-1]['success_share']:.2f}")
        if progress.n >= args.total_frames or time.perf_counter() - start > 60 * args.max_minutes:
            break
    progress.close()
    collector.shutdown(close_env=False)  # the evaluation reuses the simulation (one GPU sim per process)
    return history


def evaluate(env: ManiSkillBatchedEnv, actor, episodes: int, seed: int) -> dict[str, float]:
    """Deterministic success per task: the first episode of every sub-env, repeated until ``episodes``."""
    successes = {task: [] for task in env.tasks}
    horizon = max(HORIZONS[task] for task in env.tasks)
    rounds = -(-episodes // env.envs_per_task)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for rnd in range(rounds):
            env.set_seed(seed + rnd)
            td = env.rollout(horizon, actor, break_when_any_done=False)
            done, terminated = td["next", "done"].squeeze(-1), td["next", "terminated"].squeeze(-1)
            first = done.int().argmax(-1)  # the first episode's end (every env ends by the horizon)
            success = terminated.gather(-1, first[:, None]).squeeze(-1) & done.any(-1)
            for index, task in enumerate(env.tasks):
                successes[task].append(success[env.task_slice(index)].cpu())
    return {task: float(torch.cat(values)[:episodes].float().mean()) for task, values in successes.items()}


def main(argv: list[str] | None = None) -> dict:
    """Env, actor and value, PPO, evaluation, checkpoint; returns what it saves."""
    args = parse_args(argv)
    start = time.perf_counter()
    torch.manual_seed(args.seed)
    domain = ManiSkillDomain(ManiSkillConfig(tasks=ONE_HOT_TASKS, horizon=HORIZONS))
    env = ManiSkillBatchedEnv(args.tasks, args.envs_per_task, one_hot_tasks=ONE_HOT_TASKS, horizon=HORIZONS,
                              sim_backend=args.sim_backend, device=args.device)
    env.set_seed(args.seed)
    actor, value, hidden, from_init = make_actor_and_value(domain, args)
    actor, value = actor.to(args.device), value.to(args.device)
    if not from_init:  # a fresh actor's input standardiser is fitted on a random rollout
        states = env.rollout(args.steps_per_env, break_when_any_done=False)["observation"].reshape(-1, env.observation_spec["observation"].shape[-1])
        next(m for m in actor.modules() if isinstance(m, InputStandardizer)).fit(states)
    value = standardised_value(actor, value).to(args.device)  # after the fit: it copies the statistics
    history = train(env, actor, value, args, start) if args.total_frames > 0 else []
    train_s = time.perf_counter() - start
    success = evaluate(env, actor, args.eval_episodes, seed=args.seed + 10_000)
    env.close()
    wall = time.perf_counter() - start
    result = {"actor": {k: v.cpu() for k, v in actor.state_dict().items()},
              "config": {"hidden": list(hidden), "domain": "maniskill", "tasks": list(ONE_HOT_TASKS),
                         "trained_on": list(args.tasks), "horizon": {t: HORIZONS[t] for t in args.tasks}},
              "train": {"algorithm": "ppo", "init": str(args.init), "sim_backend": args.sim_backend,
                        "envs_per_task": args.envs_per_task, "history": history, "train_s": train_s, "wall_s": wall,
                        "eval_success_no_force": success, "eval_episodes": args.eval_episodes}}
    atomic_torch_save(result, args.out)
    print(f"PPO policy written to {args.out}: {history[-1]['frames'] if history else 0} frames, {train_s:.0f} s "
          f"training, {wall:.0f} s in all; deterministic success without forces ({args.sim_backend} sim) {success}")
    return result


if __name__ == "__main__":
    main()
