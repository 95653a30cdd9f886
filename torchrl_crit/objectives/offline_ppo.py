"""The paper's ManiSkill objective, offline PPO + BC + value, and its per-task weights."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_crit.objectives.returns import _value_and_return

__all__ = ["OfflinePPOLoss", "task_weights_from_failures"]


class OfflinePPOLoss(LossModule):
    r"""The paper's ManiSkill objective: offline PPO + BC anchor + value loss, with per-task weights.

    .. math::

        \mathcal{L} = \mathbb{E}\Big[w_{k(s)}\Big(-\ell^{clip}(r, A) - \lambda_{bc} \log \pi_\theta(a \mid s)
            + \lambda_v (V(s) - R)^2\Big)\Big], \quad r = \frac{\pi_\theta(a \mid s)}{\pi_{old}(a \mid s)},
        \quad A = R - V(s)

    with PPO's clipped surrogate ``l = min(r A, clip(r, 1 - eps, 1 + eps) A)``, dual-clipped for
    ``A < 0`` (``l >= c A``, Ye et al. 2020) and ``log r`` clamped to ``+-max_log_ratio``: offline,
    the BC anchor sharpens ``pi`` on the data, ``r`` can grow by many nats, and TorchRL's
    ``ClipPPOLoss`` (neither guard) then overflows. ``pi_old`` is the policy finetuning starts
    from: its ``log pi_old(a|s)`` is stored in the data once (``sample_log_prob``), so the trust
    region is around the starting policy (the paper does not say which policy it uses). ``A`` uses
    the current value network, detached. ``w_k`` weighs transitions of task ``k`` (the "dynamic
    per-task weights", e.g. :func:`task_weights_from_failures`); default 1.

    Args:
        actor_network: a TorchRL ``ProbabilisticActor``.
        value_network: a ``TensorDictModule`` writing ``state_value``.

    Keyword Args:
        clip_epsilon: PPO's clip range.
        dual_clip: ``c`` of the dual clip (> 1).
        max_log_ratio: clamp of ``log r``.
        lambda_bc: weight of the behaviour-cloning anchor.
        lambda_v: weight of the value loss.
        task_weights: ``[K]`` weights per task id (read at ``task`` per transition).
        normalize_advantage: standardise ``A`` within the batch.

    Examples:
        >>> from torch import nn
        >>> from tensordict.nn import NormalParamExtractor
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> net = TensorDictModule(nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()),
        ...                        in_keys=["observation"], out_keys=["loc", "scale"])
        >>> actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> value = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
        >>> loss = OfflinePPOLoss(actor, value, task_weights=torch.tensor([1.0, 2.0]))
        >>> td = TensorDict({"observation": torch.randn(5, 3), "action": torch.rand(5, 2) * 1.8 - 0.9,
        ...                  "value_target": torch.randn(5, 1), "task_id": torch.tensor([0, 1, 0, 1, 1])}, [5])
        >>> td["action_log_prob"] = actor.get_dist(td).log_prob(td["action"]).detach()
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss_"))
        ['loss_bc', 'loss_policy', 'loss_value']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; change them with ``loss.set_keys(...)``.

        Attributes:
            action: the action taken. Defaults to ``"action"``.
            sample_log_prob: ``log pi_old(a|s)``. Defaults to ``"action_log_prob"``.
            value: the state value. Defaults to ``"state_value"``.
            value_target: the return ``R``. Defaults to ``"value_target"``.
            task: integer task id per transition (read with ``task_weights``). Defaults to ``"task_id"``.
        """

        action: NestedKey = "action"
        sample_log_prob: NestedKey = "action_log_prob"
        value: NestedKey = "state_value"
        value_target: NestedKey = "value_target"
        task: NestedKey = "task_id"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, value_network: TensorDictModule, *,
                 clip_epsilon: float = 0.2, dual_clip: float = 3.0, max_log_ratio: float = 10.0,
                 lambda_bc: float = 1.0, lambda_v: float = 1.0, task_weights: torch.Tensor | None = None,
                 normalize_advantage: bool = True) -> None:
        super().__init__()
        if not 0 < clip_epsilon < 1:
            raise ValueError(f"clip_epsilon must lie in (0, 1), got {clip_epsilon}")
        if dual_clip <= 1 or max_log_ratio <= 0:
            raise ValueError("dual_clip must be > 1 and max_log_ratio > 0")
        if min(lambda_bc, lambda_v) < 0:
            raise ValueError("lambda_bc and lambda_v must be >= 0")
        self.actor_network = actor_network
        self.value_network = value_network
        self.clip_epsilon, self.dual_clip, self.max_log_ratio = clip_epsilon, dual_clip, max_log_ratio
        self.lambda_bc, self.lambda_v = lambda_bc, lambda_v
        self.normalize_advantage = normalize_advantage
        self.register_buffer("task_weights", None if task_weights is None else torch.as_tensor(task_weights).float())

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """The loss uses stored returns, not a value estimator: nothing to forward."""

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        keys = [k.action, k.sample_log_prob, k.value_target]
        return keys + [x for x in [*self.actor_network.in_keys, *self.value_network.in_keys] if x not in keys]

    def set_task_weights(self, weights: torch.Tensor) -> None:
        """Replace the per-task weights (e.g. each round, from the current failure rates)."""
        self.task_weights = torch.as_tensor(weights, dtype=torch.float32)

    # -- named sub-losses, each (loss, metadata) -------------------------------------------
    def sample_weights(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``w_k`` per transition (ones without task weights)."""
        n = tensordict.numel()
        if self.task_weights is None:
            return torch.ones(n), {}
        task = tensordict.get(self.tensor_keys.task).reshape(-1).long()
        if task.min() < 0 or task.max() >= self.task_weights.numel():
            raise ValueError(f"task ids {task.unique().tolist()} outside the {self.task_weights.numel()} task weights")
        return self.task_weights[task], {}

    def advantage(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``A = R - V(s)`` (no gradient), standardised in the batch when asked."""
        with torch.no_grad():
            value, target = _value_and_return(self, tensordict)
            raw = target - value
            advantage = raw
            if self.normalize_advantage and raw.numel() > 1:
                advantage = (raw - raw.mean()) / raw.std().clamp_min(1e-6)
        return advantage, {"advantage_raw": raw.mean()}

    def log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``log pi_theta(a|s)`` per transition (summed over action dims)."""
        log_prob = self.actor_network.get_dist(tensordict.copy()).log_prob(tensordict.get(self.tensor_keys.action))
        log_prob = log_prob.reshape(tensordict.numel(), -1).sum(-1)
        if not torch.isfinite(log_prob).all():
            raise ValueError("log pi(a|s) is not finite: clip the stored actions slightly inside the bounds")
        return log_prob

    def policy_loss(self, tensordict: TensorDictBase, log_prob: torch.Tensor,
                    weights: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """``-mean(w l)`` with the dual-clipped PPO surrogate ``l``."""
        advantage, meta = self.advantage(tensordict)
        old = tensordict.get(self.tensor_keys.sample_log_prob).reshape(-1).to(log_prob.dtype)
        log_ratio = (log_prob - old).clamp(-self.max_log_ratio, self.max_log_ratio)  # exp() cannot overflow
        ratio = log_ratio.exp()
        eps = self.clip_epsilon
        surrogate = torch.min(ratio * advantage, ratio.clamp(1 - eps, 1 + eps) * advantage)
        surrogate = torch.where(advantage < 0, torch.max(surrogate, self.dual_clip * advantage), surrogate)
        with torch.no_grad():
            meta.update(ratio_clip_fraction=((ratio - 1).abs() > eps).float().mean(),
                        kl_approx=(ratio - 1 - log_ratio).mean())  # E[r - 1 - log r] >= 0 estimates KL(old||new)
        return -(weights * surrogate).mean(), meta

    def bc_loss(self, log_prob: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """``-lambda_bc * mean(w log pi(a|s))``."""
        return -self.lambda_bc * (weights * log_prob).mean(), {"log_prob": log_prob.detach().mean()}

    def value_loss(self, tensordict: TensorDictBase, weights: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """``lambda_v * mean(w (V(s) - R)^2)``."""
        value, target = _value_and_return(self, tensordict)
        error = (value - target).pow(2)
        return self.lambda_v * (weights * error).mean(), {"value_mse": error.detach().mean()}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_policy``, ``loss_bc``, ``loss_value`` plus metadata entries."""
        weights, _ = self.sample_weights(tensordict)
        log_prob = self.log_prob(tensordict)
        loss_policy, meta_policy = self.policy_loss(tensordict, log_prob, weights)
        loss_bc, meta_bc = self.bc_loss(log_prob, weights)
        loss_value, meta_value = self.value_loss(tensordict, weights)
        out = {"loss_policy": loss_policy, "loss_bc": loss_bc, "loss_value": loss_value}
        for name, value in {**meta_policy, **meta_bc, **meta_value}.items():
            out[name] = torch.as_tensor(value).detach().float()
        return TensorDict(out, batch_size=[])


def task_weights_from_failures(failed: torch.Tensor, task: torch.Tensor, num_tasks: int, *,
                               floor: float = 0.1) -> torch.Tensor:
    r"""Per-task weights ``w_k = K * max(f_k, floor * f_max) / sum_j max(f_j, floor * f_max)``.

    ``f_k`` is task ``k``'s failure rate over episodes (``failed``, ``task`` per episode); weights
    average to 1 over tasks and follow where the policy fails (the paper's "dynamic per-task
    weights" give no formula: this is the documented choice). Tasks without episodes get 1.

    Examples:
        >>> task_weights_from_failures(torch.tensor([1, 0, 0, 0]), torch.tensor([0, 0, 1, 1]), 2)
        tensor([1.8182, 0.1818])
    """
    failed = torch.as_tensor(failed, dtype=torch.float64).reshape(-1)
    task = torch.as_tensor(task).long().reshape(-1)
    counts = torch.bincount(task, minlength=num_tasks).double()
    rates = torch.bincount(task, weights=failed, minlength=num_tasks) / counts.clamp_min(1)
    if rates.max() <= 0:
        return torch.ones(num_tasks)
    rates = torch.where(counts > 0, rates.clamp_min(floor * rates.max()), rates.max())
    return (num_tasks * rates / rates.sum()).float()  # mean 1 over tasks
