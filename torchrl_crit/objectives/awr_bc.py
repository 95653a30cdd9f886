r"""The paper's offline finetuning objectives: advantage-weighted BC + value (Go2), offline PPO (ManiSkill).

.. math::

    \mathcal{L}(\theta) = -\mathbb{E}_q\big[(\lambda_{aw}\,\omega(A) + \lambda_{bc})
        \log \pi_\theta(a \mid s)\big] + \lambda_v\,\mathbb{E}_q\big[(V(s) - R)^2\big]
        + \lambda_{aux} \mathcal{L}_{aux},
    \qquad \omega(A)_i = N \frac{\exp(A_i / \beta)}{\sum_j \exp(A_j / \beta)}

with ``A = R - V(s)`` (value detached) and ``R`` the Monte-Carlo return. The paper calls this
"AWAC + BC", but no Q function is learned: the advantage comes from returns and a state value,
which is AWR's estimator (Peng et al. 2019, "Advantage-Weighted Regression"), hence
:class:`AWRBCLoss`; AWAC (Nair et al. 2020) would learn ``Q(s, a)``. ``omega`` is the
exponentiated advantage normalised over the batch; the factor ``N`` makes its batch mean 1, so ``lambda_aw`` and
``lambda_bc`` weigh the two terms on the same scale and ``beta -> inf`` gives
``-(lambda_aw + lambda_bc) E[log pi]``, plain BC. Transitions are drawn by episode weight
(:class:`~torchrl_crit.data.samplers.EpisodeWeightSampler`); the loss itself is unweighted.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_crit.objectives.returns import _value_and_return

__all__ = ["AWRBCLoss"]


class AWRBCLoss(LossModule):
    """Advantage-weighted (AWR-style) BC + value loss (the paper's "AWAC + BC"), with an optional auxiliary term.

    Args:
        actor_network: a TorchRL ``ProbabilisticActor`` (e.g. TanhNormal) with ``get_dist``.
        value_network: a ``TensorDictModule`` writing the state value (key ``value``).

    Keyword Args:
        lambda_aw: weight of the advantage-weighted term.
        lambda_bc: weight of the behaviour-cloning anchor (the trust region).
        lambda_v: weight of the value loss.
        lambda_aux: weight of the auxiliary term.
        beta: temperature of ``exp(A / beta)``; larger is closer to plain BC.
        aux_loss: ``fn(tensordict) -> (loss, metadata)`` for a domain term (e.g. crash hinge).
        max_weight: optional cap on ``omega`` (after normalisation).

    Examples:
        >>> from torch import nn
        >>> from tensordict.nn import NormalParamExtractor
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> net = TensorDictModule(nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()),
        ...                        in_keys=["observation"], out_keys=["loc", "scale"])
        >>> actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> value = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
        >>> loss = AWRBCLoss(actor, value, beta=1.0)
        >>> td = TensorDict({"observation": torch.randn(5, 3), "action": torch.rand(5, 2) * 1.8 - 0.9,
        ...                  "value_target": torch.randn(5, 1)}, [5])
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss_"))
        ['loss_aux', 'loss_policy', 'loss_value']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; change them with ``loss.set_keys(...)``.

        Attributes:
            action: the action taken. Defaults to ``"action"``.
            value: the state value written by the value network. Defaults to ``"state_value"``.
            value_target: the return ``R``. Defaults to ``"value_target"``.
            crash: bool flag of transitions that led to a crash (read with ``filter_crashes``).
                Defaults to ``"crash"``.
        """

        action: NestedKey = "action"
        value: NestedKey = "state_value"
        value_target: NestedKey = "value_target"
        crash: NestedKey = "crash"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        lambda_aw: float = 1.0,
        lambda_bc: float = 1.0,
        lambda_v: float = 1.0,
        lambda_aux: float = 0.0,
        beta: float = 1.0,
        aux_loss: Callable[[TensorDictBase], tuple[torch.Tensor, dict]] | None = None,
        max_weight: float | None = None,
        filter_crashes: bool = False,
    ) -> None:
        super().__init__()
        if beta <= 0:
            raise ValueError(f"beta must be > 0, got {beta}")
        if min(lambda_aw, lambda_bc, lambda_v, lambda_aux) < 0:
            raise ValueError("lambda_aw, lambda_bc, lambda_v and lambda_aux must be >= 0")
        if lambda_aux > 0 and aux_loss is None:
            raise ValueError("lambda_aux > 0 needs an aux_loss function")
        self.actor_network = actor_network
        self.value_network = value_network
        self.lambda_aw, self.lambda_bc, self.lambda_v, self.lambda_aux = lambda_aw, lambda_bc, lambda_v, lambda_aux
        self.beta = beta
        self.aux_loss = aux_loss
        self.max_weight = max_weight
        self.filter_crashes = filter_crashes

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """The loss uses stored returns, not a value estimator: nothing to forward."""

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [self.tensor_keys.action, self.tensor_keys.value_target]
        keys += [k for k in self.actor_network.in_keys if k not in keys]
        keys += [k for k in self.value_network.in_keys if k not in keys]
        return keys

    # -- named sub-losses, each (loss, metadata) -------------------------------------------
    def advantage_weights(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``omega = N softmax(A / beta)`` with ``A = R - V(s)`` (no gradient)."""
        with torch.no_grad():
            value, target = _value_and_return(self, tensordict)
            advantage = target - value
            weights = advantage.numel() * torch.softmax(advantage / self.beta, 0)  # N exp(A/b)/sum exp(A/b)
            if self.max_weight is not None:
                weights = weights.clamp_max(self.max_weight)
        meta = {"advantage": advantage.mean(), "weight_max": weights.max(), "weight_min": weights.min()}
        return weights, meta

    def policy_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``-mean((lambda_aw * omega + lambda_bc) * log pi(a|s))``."""
        weights, meta = self.advantage_weights(tensordict)
        dist = self.actor_network.get_dist(tensordict.copy())
        log_prob = dist.log_prob(tensordict.get(self.tensor_keys.action))
        if log_prob.ndim > tensordict.ndim:  # per-dimension log densities: sum over the action dims
            log_prob = log_prob.reshape(*tensordict.batch_size, -1).sum(-1)
        log_prob = log_prob.reshape(-1)
        if not torch.isfinite(log_prob).all():
            raise ValueError(
                "log pi(a|s) is not finite: check the stored actions for NaN and for values "
                "outside the distribution's support (clip them slightly inside the bounds)"
            )
        coefficient = self.lambda_aw * weights + self.lambda_bc
        if self.filter_crashes:  # Filter-BC: crash transitions are never imitated
            coefficient = coefficient * (~tensordict.get(self.tensor_keys.crash).reshape(-1)).to(coefficient.dtype)
        loss = -(coefficient * log_prob).mean()
        return loss, {**meta, "log_prob": log_prob.detach().mean()}

    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``lambda_v * mean((V(s) - R)^2)``."""
        value, target = _value_and_return(self, tensordict)
        error = (value - target).pow(2).mean()
        return self.lambda_v * error, {"value_mse": error.detach()}

    def auxiliary_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``lambda_aux * L_aux`` from the ``aux_loss`` function (0 without one)."""
        if self.aux_loss is None:
            return torch.zeros(()), {}
        loss, meta = self.aux_loss(tensordict)
        return self.lambda_aux * loss, meta

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """All terms as ``loss_policy``, ``loss_value``, ``loss_aux`` plus metadata entries."""
        loss_policy, meta_policy = self.policy_loss(tensordict)
        loss_value, meta_value = self.value_loss(tensordict)
        loss_aux, meta_aux = self.auxiliary_loss(tensordict)
        out = {"loss_policy": loss_policy, "loss_value": loss_value, "loss_aux": loss_aux}
        for name, value in {**meta_policy, **meta_value, **meta_aux}.items():
            out[name] = torch.as_tensor(value).detach()
        return TensorDict(out, batch_size=[])
