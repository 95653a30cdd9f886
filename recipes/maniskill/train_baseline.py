"""Train the shipped baseline of the maniskill recipe: scripted experts, BC, then DAgger, both tasks.

PPO from scratch is too slow on a CPU (~200 StackCube steps/s) and ManiSkill's motion-planning
solutions need mplib 0.1.1, whose planner segfaults on this stack, so the labels come from the
scripted experts of :mod:`torchrl_crit.domains.maniskill.experts` (functions of the current state
only, in end-effector space), turned into the policy's ``pd_joint_delta_pos`` actions by the ee
controller's own IK (:class:`~torchrl_crit.domains.maniskill.experts.JointDeltaLabeler`). Round 0
rolls each task's expert out; each DAgger round rolls the current policy out on every task (its
mode: the states the evaluated policy visits) and labels the states it visits; the actor (one
multi-task TanhNormal MLP over the padded obs + task one-hot) is refitted on everything. It is evaluated deterministically
without forces, per task.

Usage: python recipes/maniskill/train_baseline.py [--tasks StackCube-v1 PegInsertionSide-v1]
       [--episodes 100] [--dagger-rounds 4] [--epochs 100] [--hidden 256 256] [--task-heads]
       [--out recipes/maniskill/baseline_both.pt]
       python recipes/maniskill/train_baseline.py --compose StackCube-v1=recipes/maniskill/baseline.pt \
           PegInsertionSide-v1=recipes/maniskill/baseline_both.pt --out recipes/maniskill/baseline_heads.pt

``--task-heads`` trains one network per task (:class:`~torchrl_crit.domains.base.TaskHeads`, each
fitted on its own task's states only, each behind its own input standardizer). ``--compose`` builds
such an actor without training: each task's head is a trained checkpoint's whole network (one
trained on that task alone, or a shared one, which answers that task's one-hot as it did). The
shipped ``baseline_heads.pt`` of ``env=both`` is composed so: StackCube from the StackCube-only
``baseline.pt`` (below), PegInsertionSide from ``baseline_both.pt``. Its heads act exactly as their
sources did on their task (``tests/test_domain_maniskill.py``), which is what a ``--task-heads``
training would reproduce up to its seeds at the two trainings' cost (637 s + ~2,800 s).

The defaults train the shipped ``baseline_both.pt`` of ``env=both`` (3,447 s on one core beside
another job; deterministic success without forces on 50 evaluation episodes per task: StackCube
60%, PegInsertionSide 0%; the experts 96% / 100% in round 0). The one network shared by both
tasks clones StackCube worse than a StackCube-only one (DAgger rollouts 0%, 54%, 76% in rounds
2-4 against 63%, 86%, 81%): PegInsertionSide's failing 150-step episodes are most of its data.

The StackCube-only ``baseline.pt`` of ``env=stackcube``: ``--tasks StackCube-v1 --hidden 256 256
--dagger-rounds 4 --epochs 100 --eval-episodes 100 --out recipes/maniskill/baseline.pt`` (637 s; 89% of
100 evaluation episodes, 90% of 200 held-out ones in ``studies/maniskill_baselines/maniskill_baselines.py``). With the
top-down expert, DAgger rollouts must act with the policy's mode: sampled rollouts
(``--dagger-exploration random``, 3 rounds) gave 66%, 6 rounds of the mode 88%, and at 512 x 512
79%.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.domains.base import InputStandardizer, TaskHeads
from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain
from torchrl_crit.domains.maniskill.experts import JointDeltaLabeler

HERE = Path(__file__).parent
_BOTH = OmegaConf.load(HERE / "env" / "both.yaml")
#: Steps per episode and the policy's one-hot tasks: the recipe's (env/both.yaml, where the
#: deviation from ManiSkill's registered 50 / 100 steps is explained).
HORIZONS = {str(task): int(steps) for task, steps in _BOTH.horizon.items()}
ONE_HOT_TASKS = tuple(str(task) for task in _BOTH.one_hot_tasks)


def rollouts(domain: ManiSkillDomain, task: str, labeler: JointDeltaLabeler, actor, episodes: int, seed: int,
             desc: str, exploration: ExplorationType = ExplorationType.DETERMINISTIC) -> tuple[np.ndarray, np.ndarray, float]:
    """Visited observations, expert labels and success rate of ``episodes`` episodes.

    ``actor=None`` executes the expert's labels (round 0), else the actor's actions (its mode
    by default: the states the evaluated policy visits; ``RANDOM`` samples).
    """
    env = domain.make_base_env(seed=seed, task=task)
    base = env.base_env._env.maniskill_env
    obs, labels, successes = [], [], 0
    for _ in tqdm(range(episodes), desc=desc, leave=False):
        td = env.reset()
        for _ in range(domain.horizon(task)):
            label = labeler(base)
            obs.append(td["observation"].numpy().copy())
            labels.append(label)
            if actor is None:
                td.set("action", torch.as_tensor(label))
            else:
                with torch.no_grad(), set_exploration_type(exploration):
                    td = actor(td)
            td = env.step(td)
            done = bool(td["next", "done"])
            if done:
                successes += int(not bool(td["next", "terminated"]))
                break
            td = td["next"]
    env.close()
    return np.stack(obs), np.stack(labels), successes / episodes


def fit_standardizers(actor, obs: np.ndarray) -> None:
    """Fit the actor's input standardizer on ``obs``; with task heads, each head's on its own task's rows."""
    x = torch.as_tensor(obs)
    heads = next((m for m in actor.modules() if isinstance(m, TaskHeads)), None)
    if heads is None:
        next(m for m in actor.modules() if isinstance(m, InputStandardizer)).fit(x)
        return
    task = heads.task_ids(x)
    for k, head in enumerate(heads.heads):
        if bool((task == k).any()):  # a head with no task data (not trained on) keeps the identity
            next(m for m in head.modules() if isinstance(m, InputStandardizer)).fit(x[task == k])


def compose(checkpoints: dict[str, Path]) -> tuple[object, dict]:
    """A task-heads actor whose head of each task is the whole network of that task's checkpoint.

    Args:
        checkpoints: a trained checkpoint of this script per task of the one-hot (all of them).

    Returns:
        The actor and the checkpoint's ``config`` / ``train`` records.
    """
    import hashlib

    missing = [t for t in ONE_HOT_TASKS if t not in checkpoints]
    if missing or set(checkpoints) - set(ONE_HOT_TASKS):
        raise SystemExit(f"--compose needs TASK=CHECKPOINT for exactly the one-hot tasks {list(ONE_HOT_TASKS)}; "
                         f"missing {missing}, unknown {sorted(set(checkpoints) - set(ONE_HOT_TASKS))}")
    states = {t: torch.load(path, weights_only=True) for t, path in checkpoints.items()}
    hidden = {t: tuple(state["config"]["hidden"]) for t, state in states.items()}
    if len(set(hidden.values())) != 1 or any(state["config"].get("task_heads") for state in states.values()):
        raise SystemExit(f"--compose takes single-network checkpoints of one width; got hidden {hidden} "
                         f"(task heads: {[t for t, s in states.items() if s['config'].get('task_heads')]})")
    width = next(iter(hidden.values()))
    single = ManiSkillDomain(ManiSkillConfig(tasks=ONE_HOT_TASKS))
    actor = ManiSkillDomain(ManiSkillConfig(tasks=ONE_HOT_TASKS, task_heads=True)).make_actor(width)
    heads = next(m for m in actor.modules() if isinstance(m, TaskHeads))
    for k, task in enumerate(ONE_HOT_TASKS):
        source = single.make_actor(width)
        source.load_state_dict(states[task]["actor"])
        heads.heads[k].load_state_dict(source.module[0].module[:-1].state_dict())  # all but the NormalParamExtractor
    sources = {t: {"path": str(path), "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
                   "trained_on": states[t]["config"].get("trained_on"), "train": states[t].get("train")}
               for t, path in checkpoints.items()}
    config = {"hidden": list(width), "domain": "maniskill", "tasks": list(ONE_HOT_TASKS), "task_heads": True,
              "trained_on": list(ONE_HOT_TASKS), "horizon": HORIZONS, "composed_from": sources}
    return actor, config


def fit(actor, obs: np.ndarray, labels: np.ndarray, epochs: int, nll_weight: float = 1e-2) -> float:
    """Squared error of the deterministic action + ``nll_weight`` x NLL (which sets the std).

    Pure maximum likelihood fits the arm but not the gripper's sharp open/close switch (the
    clone kept the gripper open above the cube); the squared error on the mode does.
    Returns the last batch's loss.
    """
    x = torch.as_tensor(obs)
    y = torch.as_tensor(labels).clamp(-0.999, 0.999)  # TanhNormal log-prob is -inf at +-1
    optim = torch.optim.Adam(actor.parameters(), lr=1e-3)
    loss = torch.zeros(())
    for _ in tqdm(range(epochs), desc="BC", leave=False):
        for idx in torch.randperm(len(x)).split(256):
            dist = actor.get_dist(TensorDict({"observation": x[idx]}, [len(idx)]))
            loss = (dist.deterministic_sample - y[idx]).pow(2).sum(-1).mean() - nll_weight * dist.log_prob(y[idx]).mean()
            optim.zero_grad()
            loss.backward()
            optim.step()
    return float(loss.detach())


def evaluate(domain: ManiSkillDomain, actor, task: str, episodes: int, seed: int = 10_000) -> float:
    """Success rate of the deterministic policy, no forces."""
    env = domain.make_base_env(seed=seed, task=task)
    successes = 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(10_000, actor)
            successes += int(not td["next", "terminated"].any())
    env.close()
    return successes / episodes


def main() -> None:
    """Expert data, then BC + DAgger rounds, evaluation, checkpoint."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=HERE / "baseline_both.pt")
    parser.add_argument("--tasks", nargs="+", default=list(HORIZONS), choices=list(HORIZONS))
    parser.add_argument("--episodes", type=int, default=100, help="expert episodes, then episodes per DAgger round, per task")
    parser.add_argument("--dagger-rounds", type=int, default=4)
    parser.add_argument("--epochs", type=int, default=100, help="BC epochs per round (the actor is refitted, not re-initialised)")
    parser.add_argument("--eval-episodes", type=int, default=50, help="per task")
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    parser.add_argument("--dagger-exploration", choices=["deterministic", "random"], default="deterministic",
                        help="act with the policy's mode (default) or sample in DAgger rollouts")
    parser.add_argument("--task-heads", action="store_true", help="one network per task (TaskHeads)")
    parser.add_argument("--compose", nargs="+", metavar="TASK=CHECKPOINT", default=None,
                        help="no training: a task-heads actor from one trained checkpoint per one-hot task")
    args = parser.parse_args()
    start = time.perf_counter()
    if args.compose is not None:
        pairs = [item.split("=", 1) for item in args.compose]
        if any(len(pair) != 2 for pair in pairs):
            raise SystemExit(f"--compose takes TASK=CHECKPOINT items, got {args.compose}")
        actor, config = compose({task: Path(path) for task, path in pairs})
        atomic_torch_save({"actor": actor.state_dict(), "config": config,
                           "train": {"composed": True, "wall_s": time.perf_counter() - start}}, args.out)
        print(f"task-heads baseline written to {args.out}: " + ", ".join(f"{t} <- {p}" for t, p in pairs))
        return
    torch.manual_seed(0)
    # the one-hot always spans both tasks, whichever are trained on
    domain = ManiSkillDomain(ManiSkillConfig(tasks=ONE_HOT_TASKS, force_scale=0.0, horizon=HORIZONS,
                                             task_heads=args.task_heads))
    labelers = {task: JointDeltaLabeler(task) for task in args.tasks}

    exploration = ExplorationType[args.dagger_exploration.upper()]

    def collect(actor, seed: int, desc: str) -> tuple[list[np.ndarray], list[np.ndarray], dict[str, float]]:
        parts = [rollouts(domain, task, labelers[task], actor, args.episodes, seed=seed, desc=f"{desc} {task}",
                          exploration=exploration)
                 for task in args.tasks]
        return [p[0] for p in parts], [p[1] for p in parts], {t: p[2] for t, p in zip(args.tasks, parts, strict=True)}

    obs_parts, label_parts, expert_success = collect(None, 0, "expert")
    obs, labels = np.concatenate(obs_parts), np.concatenate(label_parts)
    actor = domain.make_actor(tuple(args.hidden))
    fit_standardizers(actor, obs)
    history = [{"round": 0, "transitions": len(obs), "rollout_success": expert_success,
                "loss": fit(actor, obs, labels, args.epochs)}]
    print(history[-1], flush=True)
    for rnd in range(1, args.dagger_rounds + 1):
        obs_parts, label_parts, success = collect(actor, rnd, f"DAgger {rnd}")
        obs, labels = np.concatenate([obs, *obs_parts]), np.concatenate([labels, *label_parts])
        history.append({"round": rnd, "transitions": len(obs), "rollout_success": success,
                        "loss": fit(actor, obs, labels, args.epochs)})
        print(history[-1], flush=True)
    success = {task: evaluate(domain, actor, task, args.eval_episodes) for task in args.tasks}
    wall = time.perf_counter() - start
    atomic_torch_save({
        "actor": actor.state_dict(),
        "config": {"hidden": list(args.hidden), "domain": "maniskill", "tasks": list(domain.config.tasks),
                   "task_heads": args.task_heads, "trained_on": list(args.tasks),
                   "horizon": {t: HORIZONS[t] for t in args.tasks}},
        "train": {"history": history, "wall_s": wall, "eval_success_no_force": success,
                  "eval_episodes": args.eval_episodes},
    }, args.out)
    print(f"baseline written to {args.out}: expert success {expert_success}, {args.dagger_rounds} DAgger "
          f"rounds, {len(obs)} labelled states, {wall:.0f} s; deterministic success without forces {success}")


if __name__ == "__main__":
    main()
