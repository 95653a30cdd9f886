"""Train the shipped baseline of the maniskill recipe: a scripted expert, BC, then DAgger.

PPO from scratch is too slow on a CPU (~200 StackCube steps/s), and ManiSkill's motion-planning
solutions need mplib 0.1.1, whose planner segfaults on this stack (Python 3.12, numpy 2). The
labels therefore come from a scripted end-effector expert (:func:`stack_cube_expert`, a function
of the current state only: go above cube A, descend, close, carry above cube B, descend, open).
Its ``pd_ee_delta_pos`` action is turned into the ``pd_joint_delta_pos`` action of the policy by
the end-effector controller's own IK: a twin env in ``pd_ee_delta_pos`` mode is set to the same
state, takes the expert's action, and its joint target gives the label
``clip((q_target - q) / 0.1, -1, 1)`` (the delta controller's range is +-0.1 rad; the expert moves
at most 3 cm per step so that the target stays within it); the gripper action is shared by both
modes. Round 0 rolls the expert itself out; each DAgger round rolls the current policy out (with
its exploration noise) and labels the states it visits, and the actor (one multi-task TanhNormal
MLP over padded obs + task one-hot) is refitted on everything by maximum likelihood. It is
evaluated deterministically without forces. PegInsertionSide has no scripted expert yet.

Usage: python recipes/maniskill/train_baseline.py [--episodes 100] [--dagger-rounds 3] [--out recipes/maniskill/baseline.pt]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.domains.base import InputStandardizer
from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain

HERE = Path(__file__).parent


def _smooth(x: float, width: float) -> float:
    """0 at ``x = 0``, 1 for ``x >= width``, smoothstep between: a continuous expert is easier to clone."""
    t = min(max(x / width, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


def stack_cube_expert(base) -> np.ndarray:
    """``pd_ee_delta_pos`` action of the scripted StackCube expert, from the state of ``base`` alone.

    Continuous in the state wherever it can be: the approach height over a cube falls smoothly
    with the horizontal distance to it (no switch between "go above" and "descend"), so that a
    cloned policy does not hover at the switch.
    """
    tcp, cube_a, cube_b = (x.pose.p[0].cpu().numpy() for x in (base.agent.tcp, base.cubeA, base.cubeB))
    grasped = bool(base.agent.is_grasping(base.cubeA)[0])
    a_to_b = float(np.linalg.norm(cube_a[:2] - cube_b[:2]))
    on_b = a_to_b < 0.01 and abs(cube_a[2] - cube_b[2] - 0.04) < 0.006
    if on_b:  # release on top of cube B and back off upward
        target, grip = (tcp + [0, 0, 0.03]) if not grasped else tcp, 1.0
    elif grasped:  # carry over B at a height that falls to the stacking height as A comes over B
        target = cube_b + [0, 0, 0.045 + 0.05 * _smooth(a_to_b, 0.04)]
        target[:2] = tcp[:2] + (cube_b[:2] - cube_a[:2])
        grip = -1.0
    else:  # approach A: height falls with the horizontal distance; close once at the cube
        horizontal = float(np.linalg.norm(tcp[:2] - cube_a[:2]))
        target = cube_a + [0, 0, 0.08 * _smooth(horizontal, 0.03)]
        grip = -1.0 if horizontal < 0.01 and tcp[2] - cube_a[2] < 0.01 else 1.0
    step = np.clip((target - tcp) / 0.1 * 1.5, -0.3, 0.3)
    norm = float(np.linalg.norm(step))
    if 1e-9 < norm < 0.1 and np.linalg.norm(target - tcp) > 0.003:
        step = step * (0.1 / norm)  # at least 1 cm per step until 3 mm away: no creeping a clone can stall in
    return np.concatenate([step, [grip]]).astype(np.float32)


EXPERTS = {"StackCube-v1": stack_cube_expert}


class Labeler:
    """The expert's ``pd_joint_delta_pos`` label at any state, through a ``pd_ee_delta_pos`` twin env."""

    def __init__(self, task: str) -> None:
        import mani_skill.envs  # noqa: F401

        if task not in EXPERTS:
            raise ValueError(f"no scripted expert for {task}; experts exist for {sorted(EXPERTS)}")
        self.expert = EXPERTS[task]
        self.twin = gym.make(task, obs_mode="state", control_mode="pd_ee_delta_pos", sim_backend="cpu")
        self.twin.reset(seed=0)

    def __call__(self, base) -> np.ndarray:
        """The label at the current state of ``base`` (any control mode)."""
        twin = self.twin.unwrapped
        twin.set_state_dict(base.get_state_dict())
        ee_action = self.expert(twin)
        q = twin.agent.robot.get_qpos()[0, :7].cpu().numpy()
        self.twin.step(ee_action)  # the controller runs its IK from this state (the twin's step is discarded)
        target = twin.agent.controller.controllers["arm"]._target_qpos[0, :7].cpu().numpy()
        return np.concatenate([np.clip((target - q) / 0.1, -1, 1), ee_action[3:4]]).astype(np.float32)


def rollouts(domain: ManiSkillDomain, task: str, labeler: Labeler, actor, episodes: int, seed: int,
             desc: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Visited observations, expert labels and success rate of ``episodes`` episodes.

    ``actor=None`` executes the expert's labels (round 0), else the actor's sampled actions.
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
                with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                    td = actor(td)
            td = env.step(td)
            done = bool(td["next", "done"])
            if done:
                successes += int(not bool(td["next", "terminated"]))
                break
            td = td["next"]
    env.close()
    return np.stack(obs), np.stack(labels), successes / episodes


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
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=HERE / "baseline.pt")
    parser.add_argument("--task", default="StackCube-v1")
    parser.add_argument("--episodes", type=int, default=100, help="expert episodes, then episodes per DAgger round")
    parser.add_argument("--dagger-rounds", type=int, default=3)
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--horizon", type=int, default=80, help="steps per episode (the recipe's env.horizon)")
    parser.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    args = parser.parse_args()
    start = time.perf_counter()
    torch.manual_seed(0)
    domain = ManiSkillDomain(ManiSkillConfig(force_scale=0.0, horizon=args.horizon))  # one-hot spans both tasks
    labeler = Labeler(args.task)
    obs, labels, expert_success = rollouts(domain, args.task, labeler, None, args.episodes, seed=0, desc="expert")
    actor = domain.make_actor(tuple(args.hidden))
    next(m for m in actor.modules() if isinstance(m, InputStandardizer)).fit(torch.as_tensor(obs))
    history = [{"round": 0, "transitions": len(obs), "rollout_success": expert_success,
                "loss": fit(actor, obs, labels, args.epochs)}]
    for rnd in range(1, args.dagger_rounds + 1):
        more_obs, more_labels, success = rollouts(domain, args.task, labeler, actor, args.episodes, seed=rnd,
                                                  desc=f"DAgger {rnd}")
        obs, labels = np.concatenate([obs, more_obs]), np.concatenate([labels, more_labels])
        history.append({"round": rnd, "transitions": len(obs), "rollout_success": success,
                        "loss": fit(actor, obs, labels, args.epochs)})
        print(history[-1], flush=True)
    success = evaluate(domain, actor, args.task, args.eval_episodes)
    wall = time.perf_counter() - start
    atomic_torch_save({
        "actor": actor.state_dict(),
        "config": {"hidden": list(args.hidden), "domain": "maniskill", "tasks": list(domain.config.tasks),
                   "trained_on": [args.task], "horizon": args.horizon},
        "train": {"history": history, "wall_s": wall, "eval_success_no_force": success,
                  "eval_episodes": args.eval_episodes},
    }, args.out)
    print(f"baseline written to {args.out}: expert success {expert_success:.2f}, {args.dagger_rounds} DAgger "
          f"rounds, {len(obs)} labelled states, {wall:.0f} s; deterministic success without forces {success:.2f}")


if __name__ == "__main__":
    main()
