"""What every per-step perturbation domain shares: policy/value factories, the perturbed env, outcome.

A concrete domain sets :attr:`PerturbationDomain.space`, :attr:`observation_dim`,
:attr:`action_low` / :attr:`action_high`, :attr:`labeling` and :attr:`partition`, and implements
:meth:`make_base_env` (one sub-env with its :class:`~torchrl_crit.envs.transforms.ApplyPerturbation`)
and :meth:`make_criticality_model`. The criticality state is read from :attr:`crit_state_keys`
(``["observation"]`` unless the domain observes more, e.g. Go2's heightmap).
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Callable, Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from torch import nn

from torchrl_crit.core import keys
from torchrl_crit.core.labels import LastKLabeling
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.two_stage import CellPartition

__all__ = ["SUB_ENV_SEED_STRIDE", "InputStandardizer", "PerturbationDomain", "TaskHeads", "criticality_inputs",
           "sub_env_seed"]

#: Sub-env ``i`` of a batched env seeded ``s`` is seeded ``s + SUB_ENV_SEED_STRIDE * i`` (sub-env 0: ``s``),
#: so that its resets draw their own initial states (a prime, apart from the run's seed offsets).
SUB_ENV_SEED_STRIDE = 100_003


def sub_env_seed(seed: int, index: int) -> int:
    """The seed of sub-env ``index`` of a batched env seeded ``seed`` (see :data:`SUB_ENV_SEED_STRIDE`).

    Examples:
        >>> sub_env_seed(7, 0), sub_env_seed(7, 2)
        (7, 200013)
    """
    return int(seed) + SUB_ENV_SEED_STRIDE * int(index)


class InputStandardizer(nn.Module):
    r"""``(x - loc) / scale`` with buffers, the identity until :meth:`fit`; saved in the state dict.

    Examples:
        >>> layer = InputStandardizer(2).fit(torch.tensor([[0.0, 1.0], [2.0, 1.0]]))
        >>> layer(torch.tensor([[1.0, 1.0]]))
        tensor([[0., 0.]])
    """

    def __init__(self, dim: int, *, min_scale: float = 1e-3) -> None:
        super().__init__()
        self.min_scale = min_scale
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))

    @torch.no_grad()
    def fit(self, inputs: torch.Tensor) -> InputStandardizer:
        """Set ``loc`` / ``scale`` to the per-feature mean and std (floored at ``min_scale``)."""
        inputs = torch.as_tensor(inputs, dtype=torch.float32).reshape(-1, self.loc.numel())
        self.loc.copy_(inputs.mean(0))
        self.scale.copy_(inputs.std(0, unbiased=False).clamp_min(self.min_scale))
        return self

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return (inputs - self.loc) / self.scale


class TaskHeads(nn.Module):
    r"""One network per task, each row answered by the head of its task (the input's trailing one-hot).

    .. math::

        f(x) = f_{k(x)}(x), \qquad k(x) = \arg\max_k x_{D-K+k}

    A multi-task policy whose tasks share no parameters: each head is fitted (and finetuned) on its
    own task's rows only, so a task with long failing episodes cannot crowd another out of a shared
    network. Every head runs on the whole batch; the rows are then gathered (``K`` small).

    Args:
        heads: ``K`` modules ``[..., D] -> [..., M]``, in the one-hot's order.

    Examples:
        >>> heads = TaskHeads([nn.Linear(3, 1), nn.Linear(3, 1)])
        >>> x = torch.tensor([[5.0, 1.0, 0.0], [5.0, 0.0, 1.0]])
        >>> torch.equal(heads(x)[1], heads.heads[1](x[1]))
        True
    """

    def __init__(self, heads: Sequence[nn.Module]) -> None:
        super().__init__()
        if len(heads) < 2:
            raise ValueError(f"TaskHeads needs one head per task, at least 2 (got {len(heads)}): use the head itself")
        self.heads = nn.ModuleList(heads)

    @property
    def num_tasks(self) -> int:
        return len(self.heads)

    def task_ids(self, inputs: torch.Tensor) -> torch.Tensor:
        """The task of each row, ``[..., D] -> [...]``: the argmax of its trailing ``K`` entries."""
        return inputs[..., -self.num_tasks:].argmax(-1)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        outputs = torch.stack([head(inputs) for head in self.heads], dim=-2)  # [..., K, M]
        index = self.task_ids(inputs)[..., None, None].expand(*outputs.shape[:-2], 1, outputs.shape[-1])
        return outputs.gather(-2, index).squeeze(-2)


class PerturbationDomain(abc.ABC):
    """Base of the per-step domains (:class:`GymForceDomain`, :class:`Go2Domain`, ...)."""

    space: PerturbationSpace
    partition: CellPartition | None = None
    labeling: LastKLabeling
    observation_dim: int
    action_low: torch.Tensor
    action_high: torch.Tensor
    crit_state_keys: tuple[str, ...] = ("observation",)
    #: scale mapping of the actor's ``NormalParamExtractor`` (TorchRL's name).
    actor_scale_mapping: str = "biased_softplus_1.0"
    #: multiplier on the actor's last-layer initial weights (small: start near the zero action).
    actor_init_gain: float = 1.0
    #: standardise the actor's input with fitted buffers (:class:`InputStandardizer`).
    actor_input_standardizer: bool = False
    parallel: bool = False
    #: the actor has one network per task (:class:`TaskHeads`; a multi-task domain's setting).
    task_heads: bool = False

    @property
    def action_dim(self) -> int:
        return int(self.action_low.numel())

    @property
    def num_tasks(self) -> int:
        """Tasks of a multi-task policy (1 for single-task domains)."""
        return 1

    def task_ids(self, observation: torch.Tensor) -> torch.Tensor:
        """The task index of each observation ``[..., D] -> [...]`` (all 0 for single-task domains)."""
        return torch.zeros(observation.shape[:-1], dtype=torch.long)

    @property
    def task_names(self) -> tuple[str, ...]:
        """The name of each task index of :meth:`task_ids`."""
        return tuple(f"task{i}" for i in range(self.num_tasks))

    # -- to implement ---------------------------------------------------------------------
    @abc.abstractmethod
    def make_base_env(self, seed: int = 0) -> Any:
        """One sub-env whose last transform is ``ApplyPerturbation``."""

    @abc.abstractmethod
    def make_criticality_model(self, hidden: tuple[int, ...] | None = None) -> nn.Module:
        """A fresh criticality model on ``[crit_state, perturbation]``."""

    # -- shared ---------------------------------------------------------------------------
    def make_actor(self, hidden: tuple[int, ...] = (64, 64), *, return_log_prob: bool = False) -> Any:
        """A TanhNormal ``ProbabilisticActor`` over the action bounds (the finetuned policy).

        ``return_log_prob=True`` writes ``"action_log_prob"`` too (for PPO's importance ratio).
        """
        from tensordict.nn import NormalParamExtractor, TensorDictModule
        from torchrl.modules import ProbabilisticActor, TanhNormal

        net = nn.Sequential(*self.actor_layers(hidden), NormalParamExtractor(scale_mapping=self.actor_scale_mapping))
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        return ProbabilisticActor(
            module, in_keys=["loc", "scale"], distribution_class=TanhNormal,
            distribution_kwargs={"low": self.action_low, "high": self.action_high},
            return_log_prob=return_log_prob,
        )

    def actor_layers(self, hidden: tuple[int, ...] = (64, 64)) -> list[nn.Module]:
        """The actor's layers ``observation -> [loc, scale]`` before its ``NormalParamExtractor``: an MLP
        behind an :class:`InputStandardizer` where :attr:`actor_input_standardizer` (a list, so that the
        actor's state-dict keys stay those of its shipped checkpoints).
        """
        from torchrl.modules import MLP

        mlp = MLP(in_features=self.observation_dim, out_features=2 * self.action_dim, num_cells=list(hidden),
                  activation_class=nn.Tanh)
        if self.actor_init_gain != 1.0:
            with torch.no_grad():
                mlp[-1].weight.mul_(self.actor_init_gain)
                mlp[-1].bias.zero_()
        return [InputStandardizer(self.observation_dim), mlp] if self.actor_input_standardizer else [mlp]

    def make_value(self, hidden: tuple[int, ...] = (64, 64)) -> Any:
        """A state-value network ``V(s)`` writing ``"state_value"``."""
        from tensordict.nn import TensorDictModule
        from torchrl.modules import MLP

        return TensorDictModule(MLP(in_features=self.observation_dim, out_features=1, num_cells=list(hidden),
                                    activation_class=nn.Tanh), in_keys=["observation"], out_keys=["state_value"])

    def make_env(
        self,
        criticality: nn.Module,
        *,
        mode: Literal["guided", "uniform"] = "guided",
        proposal: ProposalConfig | None = None,
        seed: int = 0,
        num_envs: int = 1,
        score_uniform: bool = False,
    ) -> Any:
        """The perturbed env: ``num_envs`` sub-envs (``SerialEnv``, or ``ParallelEnv`` when
        :attr:`parallel`) under one ``CriticalPerturbation`` that scores them in one batch.

        ``score_uniform=True`` scores in uniform mode too (for a policy that reads
        ``max_criticality``, e.g. a :class:`~torchrl_crit.RoutedPolicy`); otherwise a uniform-mode
        env never runs the criticality model.
        """
        from torchrl.envs import TransformedEnv

        from torchrl_crit.envs.transforms import CriticalPerturbation

        env = TransformedEnv(self.make_batched_env(seed, num_envs), CriticalPerturbation(
            self.space, criticality, proposal=proposal or ProposalConfig(), mode=mode, seed=seed,
            partition=self.partition, in_keys=list(self.crit_state_keys), score_uniform=score_uniform))
        if num_envs > 1:
            env.set_seed(seed)
        return env

    def make_batched_env(self, seed: int, num_envs: int) -> Any:
        """``num_envs`` sub-envs as one env: ``SerialEnv`` (or ``ParallelEnv``
        when :attr:`parallel`) of :meth:`sub_env_factories`; one env as it is. Natively batched
        domains override this.
        """
        from torchrl.envs import ParallelEnv, SerialEnv

        factories = self.sub_env_factories(num_envs, seed)
        if num_envs == 1:
            return factories[0]()
        return (ParallelEnv if self.parallel else SerialEnv)(num_envs, factories)

    def sub_env_factories(self, num_envs: int, seed: int) -> list[Callable[[], Any]]:
        """One factory per sub-env, each with its own seed (:func:`sub_env_seed`; multi-task domains cycle tasks).

        (Until 2026-12-18 every sub-env got ``seed``: the sub-envs of a batch reset to the same
        initial state, so a batch's episodes shared it.)
        """
        return [functools.partial(self.make_base_env, sub_env_seed(seed, i)) for i in range(num_envs)]

    def failed(self, episode: TensorDictBase) -> bool:
        """Failure rule: the env terminated (failures are terminal; success and time-outs truncate)."""
        return bool(episode["next", "terminated"].any())

    def exact_outcomes(self, policy: Any, episodes: int, *, seed: int, criticality: nn.Module | None = None,
                       progress: bool = False) -> torch.Tensor:
        """``[episodes]`` failure outcomes of a large plain Monte Carlo outside TorchRL (the truth).

        Only domains with a cheap simulator of their own implement it (the pendulum); the loop
        asks for it when ``eval.exact_episodes > 0``. ``criticality`` gives the ``max C`` a
        :class:`~torchrl_crit.modules.RoutedPolicy` reads. Episodes must depend on ``seed``
        only (common random numbers across policies).
        """
        raise NotImplementedError(f"{type(self).__name__} has no exact Monte Carlo: set eval.exact_episodes=0")

    def criticality_inputs(self, steps: TensorDictBase) -> torch.Tensor:
        """``[crit_state, perturbation]`` of every stored step."""
        return criticality_inputs(steps, self.crit_state_keys)


def criticality_inputs(steps: TensorDictBase, state_keys: Sequence[str]) -> torch.Tensor:
    """``[crit_state, perturbation]`` of every stored step ``[N]``: the ``state_keys`` entries, flattened."""
    parts = [steps[key].float().reshape(steps.shape[0], -1) for key in state_keys]
    return torch.cat([*parts, steps[keys.PERTURBATION].float()], -1)
