r"""The pendulum as a per-step perturbation domain (:class:`PendulumDomain`)."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from torchrl_crit.core.labels import LastKLabeling
from torchrl_crit.domains.base import PerturbationDomain
from torchrl_crit.domains.pendulum.dynamics import TIME_LEFT, PendulumConfig, pendulum_natural
from torchrl_crit.domains.pendulum.env import PendulumEnv, PendulumPush
from torchrl_crit.domains.pendulum.exact import monte_carlo_outcomes
from torchrl_crit.domains.pendulum.policy import ResidualPolicyNet

__all__ = ["PendulumDomain"]

class PendulumDomain(PerturbationDomain):
    """The ground-truth pendulum as a per-step perturbation domain (batched, one TorchRL env).

    Args:
        config: the pendulum settings.
        last_k: positives per failed episode of the finetuning criticality's labels.
        negative_keep: kept share of negative steps in those labels.

    Examples:
        >>> domain = PendulumDomain()
        >>> domain.space.num_candidates, domain.criticality_input_dim
        (121, 5)
    """

    crit_state_keys = ("observation", TIME_LEFT)
    #: the finetuned actor starts at the zero residual: the baseline is the PD controller alone
    actor_init_gain = 0.0

    def __init__(self, config: PendulumConfig | None = None, *, last_k: int = 5, negative_keep: float = 1.0) -> None:
        self.config = config or PendulumConfig()
        self.space = pendulum_natural(self.config)
        self.observation_dim = self.config.observation_dim
        self.action_low = torch.tensor([-1.0])
        self.action_high = torch.tensor([1.0])
        self.labeling = LastKLabeling(last_k=last_k, negative_keep=negative_keep, full_length=None)

    @property
    def criticality_input_dim(self) -> int:
        return self.observation_dim + 1 + self.space.dim

    def make_criticality_model(self, hidden: tuple[int, ...] | None = None) -> nn.Module:
        """The ``pendulum`` preset on ``[observation, time_left, push, weakness]`` (``hidden`` overrides its widths)."""
        from torchrl_crit.core.criticality.presets import make_criticality_model

        overrides: dict[str, Any] = {"hidden": list(hidden)} if hidden else {}
        return make_criticality_model("pendulum", in_features=self.criticality_input_dim, **overrides)

    def make_base_env(self, seed: int = 0, num_envs: int = 1) -> Any:
        """``num_envs`` pendulums in one env, with :class:`ApplyPerturbation` as last transform."""
        from torchrl.envs import TransformedEnv

        from torchrl_crit.envs.transforms import ApplyPerturbation

        return TransformedEnv(PendulumEnv(self.config, num_envs, seed=seed), ApplyPerturbation(PendulumPush(), self.space))

    def make_baseline_policy(self, net: nn.Module | None = None) -> Any:
        """The baseline as a TorchRL policy: the PD controller plus ``net``'s residual (zero by default)."""
        from tensordict.nn import TensorDictModule

        return TensorDictModule(net if net is not None else ResidualPolicyNet(observation_dim=self.observation_dim),
                                in_keys=["observation"],
                                out_keys=["action"])

    def make_batched_env(self, seed: int, num_envs: int) -> Any:
        """The natively batched pendulum (:meth:`make_base_env`): no ``SerialEnv`` around it."""
        return self.make_base_env(seed, num_envs)

    def exact_outcomes(self, policy: Any, episodes: int, *, seed: int, criticality: nn.Module | None = None,
                       progress: bool = False) -> torch.Tensor:
        """Per-episode outcomes of :func:`monte_carlo_outcomes` (seconds for ``10^6`` episodes)."""
        return monte_carlo_outcomes(self.config, episodes, policy=policy, criticality=criticality, seed=seed,
                                    progress=progress)
