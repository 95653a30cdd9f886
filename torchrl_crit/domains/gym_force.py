"""Push-force domains on gymnasium MuJoCo envs (InvertedPendulum, Hopper, ...).

A domain knows its simulator: the env, the perturbation space and how a perturbation acts, the
failure rule, the criticality input and the labeling rule. Here a 3-D external force from a
Cartesian grid over ``[-1, 1]^3`` is applied to one body every step (``force_scale`` newtons per
unit), episodes last ``horizon`` steps, and an episode fails when the env terminates before the
horizon (the pole falls, the hopper falls). The criticality input is ``[observation, force]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from torchrl_crit.core.criticality.models import CriticalityMLP
from torchrl_crit.core.labels import LastKLabeling
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.two_stage import CellPartition
from torchrl_crit.domains.base import PerturbationDomain

__all__ = ["GymForceConfig", "GymForceDomain"]


@dataclass
class GymForceConfig:
    """Settings of a push-force domain (defaults: InvertedPendulum with a 2-3% failing PD policy).

    Args:
        env_id: gymnasium MuJoCo env id.
        body: the pushed body.
        force_scale: newtons per unit of the ``[-1, 1]^3`` grid.
        points_per_dim: grid points per axis (11 -> 1,331 candidates, the paper's ManiSkill grid).
        horizon: policy steps per episode; reaching it is a success.
        last_k: failed episodes label their last ``k`` steps positive.
        negative_keep: share of negative steps kept for training the criticality model.
        cells_per_dim: two-stage partition of the grid (None: single-stage proposal).
    """

    env_id: str = "InvertedPendulum-v5"
    body: str = "pole"
    force_scale: float = 20.0
    points_per_dim: int = 11
    horizon: int = 50
    last_k: int = 5
    negative_keep: float = 0.2
    cells_per_dim: int | None = None

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.points_per_dim < 1 or self.force_scale < 0:
            raise ValueError("horizon and points_per_dim must be >= 1 and force_scale >= 0")
        if self.cells_per_dim is not None and self.points_per_dim % self.cells_per_dim:
            raise ValueError("cells_per_dim must divide points_per_dim")


class GymForceDomain(PerturbationDomain):
    """Env factories, failure rule, criticality input and labels of a push-force domain.

    Args:
        config: the domain settings.

    Examples:
        >>> domain = GymForceDomain(GymForceConfig(points_per_dim=5))
        >>> domain.space.num_candidates, domain.criticality_input_dim
        (125, 7)
    """

    def __init__(self, config: GymForceConfig | None = None) -> None:
        self.config = config or GymForceConfig()
        self.space = PerturbationSpace.grid(self.config.points_per_dim, dims=3)
        self.partition = (
            CellPartition.from_grid(self.space, self.config.cells_per_dim)
            if self.config.cells_per_dim is not None else None
        )
        import gymnasium as gym

        probe = gym.make(self.config.env_id)
        self.observation_dim = int(probe.observation_space.shape[0])
        self.action_low = torch.as_tensor(probe.action_space.low, dtype=torch.float32)
        self.action_high = torch.as_tensor(probe.action_space.high, dtype=torch.float32)
        probe.close()
        self.labeling = LastKLabeling(last_k=self.config.last_k, negative_keep=self.config.negative_keep,
                                      full_length=None)

    @property
    def criticality_input_dim(self) -> int:
        return self.observation_dim + self.space.dim

    def make_criticality_model(self, hidden: tuple[int, ...] | None = (64, 64)) -> nn.Module:
        """A fresh criticality MLP on ``[observation, force]`` with a 2-class head."""
        return CriticalityMLP(self.criticality_input_dim, tuple(hidden or (64, 64)), head="two_class")

    def make_base_env(self, seed: int = 0) -> Any:
        """One env: float32 observations, the horizon, and the force applier."""
        from torchrl.envs import DoubleToFloat, GymEnv, StepCounter, TransformedEnv

        from torchrl_crit.envs.appliers import MujocoBodyForce
        from torchrl_crit.envs.transforms import ApplyPerturbation

        env = TransformedEnv(GymEnv(self.config.env_id), DoubleToFloat())
        env.append_transform(StepCounter(max_steps=self.config.horizon))
        env.append_transform(ApplyPerturbation(MujocoBodyForce(self.config.body, scale=self.config.force_scale),
                                               self.space))
        env.set_seed(seed)
        return env
