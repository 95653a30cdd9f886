r"""A batched TorchRL env over ManiSkill3's own parallel simulation, for on-policy training (PPO).

The recipe's env (:meth:`ManiSkillDomain.make_base_env`) is one CPU simulation per sub-env behind
gymnasium wrappers, right for perturbation studies and far too slow to train from (~200 steps/s).
:class:`ManiSkillBatchedEnv` instead drives ``num_envs`` parallel simulations of each task in one
ManiSkill env (``sim_backend="gpu"``: thousands per GPU; ``"cpu"``: ManiSkill allows one) and
concatenates the tasks along the batch, with the recipe's observation layout (the state padded to
48-D, then the task one-hot), so that a policy trained here loads into the recipe unchanged.

Episode ends follow ManiSkill's training convention, not the recipe's: success *terminates*
(no value after it), the horizon *truncates*. Done sub-envs are reset through the
``"_reset"`` mask TorchRL's collectors and rollouts pass (``reset(options={"env_idx": ...})``).
The reward is ManiSkill's ``normalized_dense`` reward.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_crit.domains.maniskill.domain import PADDED_OBS_DIM, pad_observation

__all__ = ["ManiSkillBatchedEnv"]


class ManiSkillBatchedEnv(EnvBase):
    """``envs_per_task`` parallel simulations of each task as one TorchRL env of batch ``[len(tasks) * envs_per_task]``.

    Args:
        tasks: the tasks to simulate, each ``envs_per_task`` times (in this order along the batch).
        envs_per_task: parallel simulations per task (1 on the CPU backend).
        one_hot_tasks: the tasks of the policy's one-hot, in its order (default: ``tasks``).
        horizon: steps before truncation, one value or one per task.
        sim_backend: ``"gpu"`` or ``"cpu"``.
        device: where the tensordicts live (the simulation's tensors are moved there).

    Examples:
        On a CUDA machine (a doctest would start SAPIEN in the test process, so this is not one)::

            env = ManiSkillBatchedEnv(["StackCube-v1", "PegInsertionSide-v1"], 1024, horizon=80, device="cuda")
            env.rollout(3)["next", "observation"].shape  # torch.Size([2048, 3, 50])
    """

    def __init__(self, tasks: Sequence[str], envs_per_task: int, *, one_hot_tasks: Sequence[str] | None = None,
                 horizon: int | dict[str, int] = 80, sim_backend: str = "gpu",
                 device: str | torch.device = "cpu") -> None:
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers the tasks)

        tasks, one_hot = list(tasks), list(one_hot_tasks if one_hot_tasks is not None else tasks)
        if not tasks or envs_per_task < 1:
            raise ValueError("ManiSkillBatchedEnv needs at least one task and envs_per_task >= 1")
        if sim_backend == "cpu" and envs_per_task != 1:
            raise ValueError(f"ManiSkill's CPU backend simulates one env per process; got envs_per_task="
                             f"{envs_per_task} (use sim_backend='gpu' for parallel envs)")
        missing = [t for t in tasks if t not in one_hot]
        if missing:
            raise ValueError(f"tasks {missing} are not among one_hot_tasks {one_hot}")
        horizons = {t: int(horizon[t] if isinstance(horizon, dict) else horizon) for t in tasks}
        total = len(tasks) * envs_per_task
        super().__init__(device=device, batch_size=torch.Size([total]))
        self.tasks, self.one_hot_tasks, self.envs_per_task = tasks, one_hot, int(envs_per_task)
        self._envs = [gym.make(t, num_envs=envs_per_task, obs_mode="state", control_mode="pd_joint_delta_pos",
                               sim_backend=sim_backend, reward_mode="normalized_dense", render_mode=None,
                               max_episode_steps=horizons[t]).unwrapped for t in tasks]
        self._horizon = torch.tensor([horizons[t] for t in tasks for _ in range(envs_per_task)], device=self.device)
        self._steps = torch.zeros(total, dtype=torch.long, device=self.device)
        self._seed: int | None = None
        obs_dim = PADDED_OBS_DIM + len(one_hot)
        self.observation_spec = Composite(observation=Unbounded((total, obs_dim), device=self.device),
                                          shape=(total,), device=self.device)
        self.action_spec = Bounded(-1.0, 1.0, (total, 8), device=self.device)
        self.reward_spec = Unbounded((total, 1), device=self.device)
        self.done_spec = Composite(
            {key: Categorical(2, (total, 1), dtype=torch.bool, device=self.device)
             for key in ("done", "terminated", "truncated")}, shape=(total,), device=self.device)
        self._observation = torch.zeros(total, obs_dim, device=self.device)

    def task_slice(self, index: int) -> slice:
        """The batch positions of ``tasks[index]``'s sub-envs."""
        return slice(index * self.envs_per_task, (index + 1) * self.envs_per_task)

    def _pad(self, index: int, state: torch.Tensor) -> torch.Tensor:
        return pad_observation(state.to(self.device, torch.float32), self.one_hot_tasks.index(self.tasks[index]),
                               len(self.one_hot_tasks))

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None or self._seed is not None:  # the first reset after set_seed resets (and seeds) every sub-env
            mask = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        mask = mask.reshape(-1).to(self.device)
        for index, env in enumerate(self._envs):
            part = self.task_slice(index)
            env_idx = mask[part].nonzero().reshape(-1)
            if env_idx.numel() == 0:
                continue
            if self._seed is not None:
                state, _ = env.reset(seed=self._seed + index)
            else:
                state, _ = env.reset(options={"env_idx": env_idx.to(env.device)})
            self._observation[part] = torch.where(mask[part, None], self._pad(index, state), self._observation[part])
        self._seed = None
        self._steps[mask] = 0
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return TensorDict({"observation": self._observation.clone(), "done": false, "terminated": false.clone(),
                           "truncated": false.clone()}, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        rewards, successes = [], []
        for index, env in enumerate(self._envs):
            part = self.task_slice(index)
            state, reward, _, _, info = env.step(action[part].to(env.device))
            self._observation[part] = self._pad(index, state)
            rewards.append(torch.as_tensor(reward, dtype=torch.float32).reshape(-1).to(self.device))
            successes.append(torch.as_tensor(info["success"]).reshape(-1).to(self.device, torch.bool))
        self._steps += 1
        terminated = torch.cat(successes)[:, None]  # success ends the episode (ManiSkill's training convention)
        truncated = (self._steps >= self._horizon)[:, None] & ~terminated
        return TensorDict({"observation": self._observation.clone(), "reward": torch.cat(rewards)[:, None],
                           "done": terminated | truncated, "terminated": terminated, "truncated": truncated},
                          batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self._seed = None if seed is None else int(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the ManiSkill envs."""
        for env in getattr(self, "_envs", []):
            env.close()
        self._envs = []
        super().close(raise_if_closed=raise_if_closed)
