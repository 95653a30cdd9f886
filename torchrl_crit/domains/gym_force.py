"""Push-force domains on gymnasium MuJoCo envs (InvertedPendulum, Hopper, ...).

A domain knows its simulator: the env, the perturbation space and how a perturbation acts, the
failure rule, the criticality input and the labeling rule. Here a 3-D external force from a
Cartesian grid over ``[-1, 1]^3`` is applied to one body every step (``force_scale`` newtons per
unit), episodes last ``horizon`` steps, and an episode fails when the env terminates before the
horizon (the pole falls, the hopper falls). The criticality input is ``[observation, force]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_crit.core.criticality.models import CriticalityMLP
from torchrl_crit.core.labels import LastKLabeling
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.two_stage import CellPartition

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


class GymForceDomain:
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
        self.action_dim = int(probe.action_space.shape[0])
        probe.close()
        self.labeling = LastKLabeling(last_k=self.config.last_k, negative_keep=self.config.negative_keep,
                                      full_length=None)

    @property
    def criticality_input_dim(self) -> int:
        return self.observation_dim + self.space.dim

    def make_criticality_model(self, hidden: tuple[int, ...] = (64, 64)) -> nn.Module:
        """A fresh criticality MLP on ``[observation, force]`` with a 2-class head."""
        return CriticalityMLP(self.criticality_input_dim, hidden, head="two_class")

    def make_actor(self, hidden: tuple[int, ...] = (64, 64)) -> Any:
        """A TanhNormal ``ProbabilisticActor`` over the env's action bounds (the finetuned policy)."""
        import gymnasium as gym
        from tensordict.nn import NormalParamExtractor, TensorDictModule
        from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

        space = gym.make(self.config.env_id).action_space
        net = nn.Sequential(MLP(in_features=self.observation_dim, out_features=2 * self.action_dim,
                                num_cells=list(hidden), activation_class=nn.Tanh), NormalParamExtractor())
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        return ProbabilisticActor(
            module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
            distribution_kwargs={"low": torch.as_tensor(space.low), "high": torch.as_tensor(space.high)},
            return_log_prob=False,
        )

    def make_value(self, hidden: tuple[int, ...] = (64, 64)) -> Any:
        """A state-value network ``V(s)`` writing ``"state_value"``."""
        from tensordict.nn import TensorDictModule
        from torchrl.modules import MLP

        return TensorDictModule(MLP(in_features=self.observation_dim, out_features=1, num_cells=list(hidden),
                                    activation_class=nn.Tanh), in_keys=["observation"], out_keys=["state_value"])

    def make_base_env(self, seed: int = 0) -> Any:
        """One env: float32 observations, the horizon, and the force applier."""
        from torchrl.envs import DoubleToFloat, GymEnv, StepCounter, TransformedEnv

        from torchrl_crit.appliers import MujocoBodyForce
        from torchrl_crit.transforms import ApplyPerturbation

        env = TransformedEnv(GymEnv(self.config.env_id), DoubleToFloat())
        env.append_transform(StepCounter(max_steps=self.config.horizon))
        env.append_transform(ApplyPerturbation(MujocoBodyForce(self.config.body, scale=self.config.force_scale),
                                               self.space))
        env.set_seed(seed)
        return env

    def make_env(
        self,
        criticality: nn.Module,
        *,
        mode: Literal["guided", "uniform"] = "guided",
        proposal: ProposalConfig | None = None,
        seed: int = 0,
        num_envs: int = 1,
    ) -> Any:
        """The perturbed env: ``num_envs`` sub-envs (``SerialEnv``) under one ``CriticalPerturbation``."""
        from torchrl.envs import SerialEnv, TransformedEnv

        from torchrl_crit.transforms import CriticalPerturbation

        base = self.make_base_env(seed) if num_envs == 1 else SerialEnv(
            num_envs, lambda: self.make_base_env(seed))
        env = TransformedEnv(base, CriticalPerturbation(
            self.space, criticality, proposal=proposal or ProposalConfig.maniskill(), mode=mode, seed=seed,
            partition=self.partition))
        if num_envs > 1:
            env.set_seed(seed)
        return env

    def failed(self, episode: TensorDictBase) -> bool:
        """Failure rule: the env terminated before the horizon."""
        return bool(episode["next", "terminated"].any())

    def criticality_inputs(self, steps: TensorDictBase) -> torch.Tensor:
        """``[observation, perturbation]`` of every stored step."""
        return torch.cat([steps["observation"].float(), steps["perturbation"].float()], -1)
