r"""The pendulum as a TorchRL env (``batch_size [N]``, one tensor op per step) and its perturbation applier."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_crit.domains.pendulum.dynamics import (
    TIME_LEFT,
    PendulumConfig,
    _advance_streak,
    _initial_state,
    _observation,
    pendulum_step,
)

__all__ = ["PendulumPush", "PendulumEnv"]

class PendulumPush:
    """Applier of the pendulum: hands the step's ``[push, weakness]`` to :class:`PendulumEnv`."""

    def apply(self, env: Any, tensordict: TensorDictBase, perturbation: torch.Tensor) -> TensorDictBase:
        env.perturbation = perturbation.reshape(*env.batch_size, 2).to(torch.float32)
        return tensordict

    def clear(self, env: Any) -> None:
        env.perturbation = torch.zeros(*env.batch_size, 2)


class PendulumEnv(EnvBase):
    """``num_envs`` pendulums in one TorchRL env (``batch_size [N]``); partial resets by ``"_reset"``.

    Observations: ``"observation"`` ``[N, 2]`` (theta, omega; ``[N, 3]`` with the saturation streak
    ``/ trip_steps`` where the motor can trip) and ``"time_left"`` ``[N, 1]`` (share of the horizon
    left). The action is the residual torque in ``[-1, 1]``. Failure (``|theta| > fail_angle``, or
    ``trip_steps`` saturated steps in a row) terminates; the horizon truncates. Reward:
    ``1 - (theta / fail)^2``.

    Examples:
        >>> env = PendulumEnv(PendulumConfig(), num_envs=4)
        >>> env.rollout(3)["next", "observation"].shape
        torch.Size([4, 3, 2])
    """

    def __init__(self, config: PendulumConfig | None = None, num_envs: int = 1, *, seed: int = 0) -> None:
        super().__init__(batch_size=torch.Size([num_envs]), device="cpu")
        self.config = config or PendulumConfig()
        n = num_envs
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, self.config.observation_dim), dtype=torch.float32),
            time_left=Bounded(low=0.0, high=1.0, shape=(n, 1), dtype=torch.float32),
            shape=(n,),
        )
        self.action_spec = Bounded(low=-1.0, high=1.0, shape=(n, 1), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        self.done_spec = Composite(
            {name: Categorical(2, shape=(n, 1), dtype=torch.bool) for name in ("done", "terminated", "truncated")},
            shape=(n,),
        )
        self.state = torch.zeros(n, 2)
        self.steps = torch.zeros(n, dtype=torch.long)
        self.streak = torch.zeros(n, dtype=torch.long)
        self.perturbation = torch.zeros(n, 2)
        self._set_seed(seed)

    def _observe(self) -> dict[str, torch.Tensor]:
        time_left = (self.config.horizon - self.steps).float().div(self.config.horizon).unsqueeze(-1)
        observation = _observation(self.state[:, 0], self.state[:, 1], self.streak, self.config)
        return {"observation": observation, TIME_LEFT: time_left}

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        n = self.batch_size[0]
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(n, dtype=torch.bool) if mask is None else mask.reshape(n)
        fresh = _initial_state(n, self.config, self.generator)
        self.state = torch.where(mask[:, None], fresh, self.state)
        self.steps = torch.where(mask, torch.zeros_like(self.steps), self.steps)
        self.streak = torch.where(mask, torch.zeros_like(self.streak), self.streak)
        done = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict({**self._observe(), "done": done, "terminated": done.clone(),
                           "truncated": done.clone()}, batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(-1).clamp(-1.0, 1.0)
        theta, omega, saturated = pendulum_step(self.state[:, 0], self.state[:, 1], action, self.perturbation,
                                                self.config, return_saturated=True)
        self.state = torch.stack([theta, omega], -1)
        self.steps = self.steps + 1
        self.streak, tripped = _advance_streak(self.streak, saturated, self.config)
        terminated = ((theta.abs() > self.config.fail_angle) | tripped).unsqueeze(-1)
        truncated = (self.steps >= self.config.horizon).unsqueeze(-1) & ~terminated
        reward = (1.0 - (theta / self.config.fail_angle) ** 2).unsqueeze(-1)
        return TensorDict({**self._observe(), "reward": reward, "done": terminated | truncated,
                           "terminated": terminated, "truncated": truncated}, batch_size=self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        self.generator = torch.Generator().manual_seed(int(seed or 0))
