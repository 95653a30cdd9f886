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
from tensordict.utils import NestedKey, unravel_key
from torchrl.modules import TanhNormal
from torchrl.objectives import LossModule
from torchrl.objectives.value.functional import reward2go

from torchrl_crit.core.proposal import _check_expectation_draws, draw_expectation_candidates

__all__ = [
    "AWRBCLoss",
    "CrashHingeRepulsion",
    "FailureCriticBCLoss",
    "OfflinePPOLoss",
    "crash_steps",
    "episode_returns",
    "monte_carlo_return",
    "task_weights_from_failures",
]


def monte_carlo_return(
    rollout: TensorDictBase,
    *,
    gamma: float,
    reward_key: NestedKey = ("next", "reward"),
    done_key: NestedKey = ("next", "done"),
    out_key: NestedKey = "value_target",
) -> TensorDictBase:
    """Write the discounted return-to-go ``R_t = sum_k gamma^k r_{t+k}`` (TorchRL's ``reward2go``).

    Args:
        rollout: ``[..., T]`` transitions with time along the last batch dim.
        gamma: discount factor.
        reward_key: per-step reward (``[..., T, 1]``).
        done_key: per-step episode end (``[..., T, 1]``).
        out_key: where ``R`` is written (``[..., T, 1]``).

    Returns:
        ``rollout`` with ``out_key`` set.
    """
    reward = rollout.get(reward_key)
    done = rollout.get(done_key).clone()
    done[..., -1, :] = True  # close every trajectory at the end of the batch
    rollout.set(out_key, reward2go(reward, done, gamma, time_dim=-2).reshape(reward.shape))
    return rollout


def _value_and_return(loss: LossModule, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """``V(s)`` from the loss's value network and the stored return ``R``, both flat ``[N]``."""
    value = loss.value_network(tensordict.copy()).get(loss.tensor_keys.value).reshape(-1)
    return value, tensordict.get(loss.tensor_keys.value_target).reshape(-1).to(value.dtype)


def episode_returns(episode_id: torch.Tensor, reward: torch.Tensor, gamma: float) -> torch.Tensor:
    """Discounted return-to-go per step of flat, time-ordered episodes (an episode ends where the id changes).

    :func:`monte_carlo_return` on a ``[N]`` batch whose ``done`` marks each episode's last step.

    Args:
        episode_id: ``[N]`` episode id of every step.
        reward: ``[N]`` per-step reward.
        gamma: discount factor.

    Returns:
        ``[N]`` returns-to-go.

    Examples:
        >>> episode_returns(torch.tensor([0, 0, 1]), torch.tensor([0.0, -1.0, -1.0]), 0.5).tolist()
        [-0.5, -1.0, -1.0]
    """
    last = torch.ones_like(episode_id, dtype=torch.bool)
    last[:-1] = episode_id[1:] != episode_id[:-1]
    steps = TensorDict({("next", "reward"): reward.unsqueeze(-1), ("next", "done"): last.unsqueeze(-1)},
                       [episode_id.numel()])
    return monte_carlo_return(steps, gamma=gamma)["value_target"].reshape(-1)


def crash_steps(episode_id: torch.Tensor, terminated: torch.Tensor, k: int) -> torch.Tensor:
    """Flag the last ``k`` transitions of every failed episode (those that led to the crash).

    Args:
        episode_id: episode id of every transition of time-ordered episodes, ``[N]``.
        terminated: the per-transition failure flag, ``[N]`` (any dtype; non-zero is a failure).
        k: transitions flagged per failure (``k <= 0``: none).

    Returns:
        ``[N]`` bool, the ``crash`` key :class:`AWRBCLoss` reads with ``filter_crashes``.

    Examples:
        >>> crash_steps(torch.tensor([0, 0, 0, 1, 1]), torch.tensor([0, 0, 1, 0, 0]), 2).tolist()
        [False, True, True, False, False]
    """
    crash = torch.zeros(episode_id.numel(), dtype=torch.bool)
    if k <= 0:
        return crash
    for end in torch.nonzero(terminated.reshape(-1) > 0).reshape(-1).tolist():
        start = end
        while start > 0 and end - start + 1 < k and episode_id[start - 1] == episode_id[end]:
            start -= 1
        crash[start:end + 1] = True
    return crash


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


class CrashHingeRepulsion:
    r"""Auxiliary term that pushes the policy's action away from actions that led to crashes.

    .. math::

        \mathcal{L}_{aux} = \frac{1}{N}\sum_{i} c_i\,
            \max\big(0,\ m - \lVert \bar a_\theta(s_i) - a_i \rVert_2\big)^2

    over a batch of ``N`` transitions, ``c_i = 1`` for a crash transition (the last steps of a
    failed episode), ``\bar a_\theta`` the policy's deterministic action and ``m`` the margin:
    the policy is repelled from a crash action until it is ``m`` away, then left alone.

    Args:
        actor: the policy (a TorchRL ``ProbabilisticActor``).
        margin: the hinge margin ``m`` in action units.
        crash_key: bool flag of crash transitions.
        action_key: the action taken.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> from tensordict.nn import NormalParamExtractor
        >>> net = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 4), NormalParamExtractor()),
        ...                        in_keys=["observation"], out_keys=["loc", "scale"])
        >>> actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> td = TensorDict({"observation": torch.zeros(5, 3), "action": torch.zeros(5, 2),
        ...                  "crash": torch.tensor([True, False, False, False, False])}, [5])
        >>> loss, meta = CrashHingeRepulsion(actor, margin=0.5)(td)
        >>> loss.shape, int(meta["crashes"])
        (torch.Size([]), 1)
    """

    def __init__(self, actor: TensorDictModule, *, margin: float = 0.5, crash_key: NestedKey = "crash",
                 action_key: NestedKey = "action") -> None:
        if margin <= 0:
            raise ValueError(f"margin must be > 0, got {margin}")
        self.actor, self.margin, self.crash_key, self.action_key = actor, margin, crash_key, action_key

    def __call__(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``(loss, {"crashes": count, "crash_distance": mean distance})``."""
        crash = tensordict.get(self.crash_key).reshape(-1)
        dist = self.actor.get_dist(tensordict.copy())
        mean_action = dist.deterministic_sample.reshape(crash.numel(), -1)
        taken = tensordict.get(self.action_key).reshape(crash.numel(), -1).to(mean_action.dtype)
        distance = (mean_action - taken).norm(dim=-1)
        hinge = torch.relu(self.margin - distance).pow(2) * crash.to(distance.dtype)
        count = crash.sum()
        crash_distance = (distance * crash).sum() / count.clamp_min(1)
        return hinge.mean(), {"crashes": count, "crash_distance": crash_distance.detach()}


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


class _InvertingGradient(torch.autograd.Function):
    r"""Value: the policy's scaled action ``a``; gradient to the pre-tanh ``loc``: the action's, inverted at the bounds.

    .. math::

        \frac{\partial \mathcal{L}}{\partial\, \mathrm{loc}} = \frac{\partial \mathcal{L}}{\partial a} \cdot
        \begin{cases} (1 - a) / 2 & \text{descent raises } a\ (\partial \mathcal{L} / \partial a < 0) \\
                       (1 + a) / 2 & \text{otherwise} \end{cases}

    instead of ``(1 - a^2)``, tanh's own derivative, which vanishes in both directions where
    ``|loc|`` is large (Hausknecht and Stone 2016, "Deep Reinforcement Learning in Parameterized
    Action Space", inverting gradients): a policy saturated at a bound is moved away from it at
    full rate and never pushed past it.
    """

    @staticmethod
    def forward(ctx, loc: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(action)
        return action.clone()

    @staticmethod
    def backward(ctx, grad_action: torch.Tensor) -> tuple[torch.Tensor, None]:
        (action,) = ctx.saved_tensors
        room = torch.where(grad_action < 0, 1 - action, 1 + action) / 2  # share of the range left in descent's direction
        return grad_action * room, None


class FailureCriticBCLoss(LossModule):
    r"""Deterministic policy gradient through a fitted failure critic, with a BC anchor (TD3+BC-style).

    The critic is the failure probability of a step *given its perturbation*,

    .. math::

        Q(s, x, a) = P(F = 1 \mid s_t = s, x_t = x, a_t = a;\ x_{>t} \sim P,\ a_{>t} = \bar\pi(s_{>t})),

    fitted by bootstrapping (fitted Q iteration against a hard-updated target network ``Q'``)

    .. math::

        \mathcal{L}_Q = \mathrm{BCE}\big(Q(s_t, x_t, a_t),\ y_t\big), \qquad
        y_t = 1[\text{fail}_t] \text{ if the step ends its episode, else }
        \textstyle\sum_{x'} P(x')\, Q'(s_{t+1}, x', \bar\pi(s_{t+1})),

    and the policy minimises the failure probability of its own deterministic action ``\bar\pi``
    near the policy finetuning starts from:

    .. math::

        \mathcal{L}_\pi = \lambda_q \frac{\mathbb{E}_s[U(s, \bar\pi(s))]}{\mathrm{sg}\,\mathbb{E}_s[U(s, \bar\pi(s))]}
            + \lambda_{bc}\, \mathbb{E}_s \lVert \bar\pi(s) - \bar\pi_0(s) \rVert^2, \qquad
        U(s, a) = \textstyle\sum_x P(x)\, Q(s, x, a).

    Because the sum over the next perturbation is taken under ``P`` exactly and ``x_t`` is an
    input, ``y_t`` is unbiased for ``Q`` whatever proposal drew the perturbations: guided episodes
    are used unweighted (no likelihood ratio), and their many failures are what the critic
    learns from. The normalisation by ``E[U]`` (TD3+BC's ``alpha / E|Q|``, Fujimoto and Gu 2021)
    makes the policy step independent of how rare failures are; states with a large ``U``
    dominate it (the critical states). Actions enter ``Q`` scaled to ``[-1, 1]``.

    Args:
        actor_network: a TorchRL ``ProbabilisticActor`` (its ``deterministic_sample`` is ``\bar\pi``).
        qvalue_network: ``[state, perturbation, action] -> logit`` (an ``nn.Module`` on tensors).
        candidates: ``[K, D]`` perturbations.
        natural: ``[K]`` their natural probabilities ``P``.

    Keyword Args:
        action_low / action_high: the action bounds (for the ``[-1, 1]`` scaling).
        state_keys: entries forming the critic's state, flattened in order.
        lambda_q: weight of the normalised failure term.
        lambda_bc: weight of the anchor to the starting policy's action.
        log_failure: minimise ``E[log U]`` instead (every state's relative reduction alike).
        normalize: divide the failure term by ``sg(E[U])`` (scale-free, TD3+BC's); ``False``
            keeps ``E[U]``, whose step shrinks with the evidence of failure (measured on the
            pendulum: the normalised step turns a critic fitted on a few failures' noise into a
            much worse policy, benchmarks/README.md).
        inverting_gradients: pass the policy term's action gradient to a TanhNormal actor's
            ``loc`` by inverting gradients (Hausknecht and Stone 2016) instead of through tanh,
            whose derivative vanishes where the starting policy saturates (``|loc| ~ 5`` puts it
            at ``1e-4``): there the policy cannot move, and a shared feature that moves other
            states drags the saturated ones along (measured on ``env=trip``, benchmarks/README.md).
        candidate_samples: estimate ``U`` from this many candidates per state, drawn from
            ``q = (1 - rho) P + rho / K`` and weighted ``P / q``
            (:func:`~torchrl_crit.core.proposal.draw_expectation_candidates`: unbiased for ``U``;
            the critic's BCE gradient is linear in its target, so its expected step is the exact
            one) instead of the exact sum over all ``K``; ``None``: the exact sum. For candidate
            sets too large to score per state (Go2: 10^4 bumps, 36 s per step exactly).
        candidate_uniform_share: ``rho``, the share of the draws spread uniformly over the
            candidates (keeps the rare ones ``P`` gives little mass in every handful of draws).

    Examples:
        >>> from torch import nn
        >>> from tensordict.nn import NormalParamExtractor
        >>> from torchrl.modules import ProbabilisticActor, TanhNormal
        >>> net = TensorDictModule(nn.Sequential(nn.Linear(2, 2), NormalParamExtractor()),
        ...                        in_keys=["observation"], out_keys=["loc", "scale"])
        >>> actor = ProbabilisticActor(net, in_keys=["loc", "scale"], distribution_class=TanhNormal)
        >>> loss = FailureCriticBCLoss(actor, nn.Linear(2 + 1 + 1, 1), torch.tensor([[0.0], [1.0]]),
        ...                            torch.tensor([0.9, 0.1]), action_low=-1.0, action_high=1.0)
        >>> td = TensorDict({"observation": torch.randn(4, 2), "action": torch.zeros(4, 1),
        ...                  "perturbation": torch.zeros(4, 1), "start_action": torch.zeros(4, 1),
        ...                  ("next", "observation"): torch.randn(4, 2),
        ...                  ("next", "terminated"): torch.zeros(4, 1, dtype=torch.bool),
        ...                  ("next", "done"): torch.zeros(4, 1, dtype=torch.bool)}, [4])
        >>> sorted(k for k in loss(td).keys() if k.startswith("loss_"))
        ['loss_policy', 'loss_qvalue']
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads; change them with ``loss.set_keys(...)``.

        Attributes:
            action: the action taken. Defaults to ``"action"``.
            perturbation: the step's perturbation. Defaults to ``"perturbation"``.
            start_action: the starting policy's deterministic action (the anchor). Defaults to ``"start_action"``.
            terminated: the failure flag of the step. Defaults to ``("next", "terminated")``.
            done: the step ends its episode. Defaults to ``("next", "done")``.
        """

        action: NestedKey = "action"
        perturbation: NestedKey = "perturbation"
        start_action: NestedKey = "start_action"
        terminated: NestedKey = ("next", "terminated")
        done: NestedKey = ("next", "done")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, actor_network: TensorDictModule, qvalue_network: torch.nn.Module, candidates: torch.Tensor,
                 natural: torch.Tensor, *, action_low: torch.Tensor | float, action_high: torch.Tensor | float,
                 state_keys: tuple[NestedKey, ...] = ("observation",), lambda_q: float = 1.0,
                 lambda_bc: float = 1.0, log_failure: bool = False, normalize: bool = True,
                 inverting_gradients: bool = False, candidate_samples: int | None = None,
                 candidate_uniform_share: float = 0.5) -> None:
        super().__init__()
        if min(lambda_q, lambda_bc) < 0:
            raise ValueError("lambda_q and lambda_bc must be >= 0")
        _check_expectation_draws(1 if candidate_samples is None else candidate_samples, candidate_uniform_share,
                                 samples_name="candidate_samples", share_name="candidate_uniform_share")
        self.candidate_samples = None if candidate_samples is None else int(candidate_samples)
        self.candidate_uniform_share = float(candidate_uniform_share)
        candidates = torch.as_tensor(candidates, dtype=torch.float32)
        natural = torch.as_tensor(natural, dtype=torch.float32).reshape(-1)
        if candidates.ndim != 2 or candidates.shape[0] != natural.numel():
            raise ValueError(f"candidates must be [K, D] with one natural probability each, got "
                             f"{tuple(candidates.shape)} and {natural.numel()} probabilities")
        self.actor_network = actor_network
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        self.register_buffer("candidates", candidates)
        self.register_buffer("natural", natural / natural.sum())
        self.register_buffer("action_low", torch.as_tensor(action_low, dtype=torch.float32).reshape(-1))
        self.register_buffer("action_high", torch.as_tensor(action_high, dtype=torch.float32).reshape(-1))
        self.state_keys = tuple(state_keys)
        self.lambda_q, self.lambda_bc = lambda_q, lambda_bc
        self.log_failure, self.normalize = log_failure, normalize
        self.inverting_gradients = inverting_gradients
        distribution = getattr(getattr(actor_network, "module", [None])[-1], "distribution_class", None)
        if inverting_gradients and distribution is not TanhNormal:
            raise ValueError("inverting_gradients=True reads the pre-tanh 'loc' of a TanhNormal ProbabilisticActor, got "
                             f"distribution {distribution}; use inverting_gradients=False")

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """The critic's targets are built in :meth:`qvalue_loss`: nothing to forward."""

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        states = [*self.state_keys, *(unravel_key(("next", s)) for s in self.state_keys)]
        return [k.action, k.perturbation, k.start_action, k.terminated, k.done, *states]

    # -- helpers ----------------------------------------------------------------------------
    def _state(self, tensordict: TensorDictBase, prefix: tuple[str, ...] = ()) -> torch.Tensor:
        n = tensordict.numel()
        keys = [unravel_key((*prefix, s)) for s in self.state_keys]
        return torch.cat([tensordict.get(key).float().reshape(n, -1) for key in keys], -1)

    def _scaled(self, action: torch.Tensor) -> torch.Tensor:
        return 2 * (action - self.action_low) / (self.action_high - self.action_low) - 1  # bounds -> [-1, 1]

    def _policy_action(self, tensordict: TensorDictBase, prefix: tuple[str, ...] = (),
                       inverting: bool = False) -> torch.Tensor:
        """The actor's deterministic action, scaled to [-1, 1], at the (``next``) observation entries.

        ``inverting``: its gradient reaches the actor's ``loc`` by :class:`_InvertingGradient`.
        """
        source = tensordict.get(prefix[0]) if prefix else tensordict
        obs = source.select(*self.actor_network.in_keys, strict=False)
        params = self.actor_network.get_dist_params(obs.copy())
        action = self._scaled(self.actor_network.build_dist_from_params(params).deterministic_sample
                              .reshape(tensordict.numel(), -1))
        if not inverting:
            return action
        loc = params.get("loc").reshape(action.shape)
        return _InvertingGradient.apply(loc, action.detach())

    def _logits(self, params: TensorDictBase, state: torch.Tensor, perturbation: torch.Tensor,
                action: torch.Tensor) -> torch.Tensor:
        with params.to_module(self.qvalue_network, preserve_module_state=False):
            return self.qvalue_network(torch.cat([state, perturbation, action], -1)).squeeze(-1)

    def failure_value(self, params: TensorDictBase, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``U(s, a) = sum_x P(x) sigmoid(Q(s, x, a))`` for ``[N]`` states and actions.

        Where ``candidate_samples`` is set, estimated from that many weighted draws per state.
        """
        n, k = state.shape[0], self.candidates.shape[0]
        if self.candidate_samples is None:
            logits = self._logits(params, state.repeat_interleave(k, 0), self.candidates.repeat(n, 1),
                                  action.repeat_interleave(k, 0)).reshape(n, k)
            return torch.sigmoid(logits) @ self.natural  # U = sum_x P(x) Q(s, x, a)
        m = self.candidate_samples
        draws = draw_expectation_candidates(self.natural, n, m, uniform_share=self.candidate_uniform_share)
        logits = self._logits(params, state.repeat_interleave(m, 0), self.candidates[draws.index.reshape(-1)],
                              action.repeat_interleave(m, 0)).reshape(n, m)
        return (torch.sigmoid(logits) * draws.weight).mean(-1)  # U ~ (1/m) sum_j P/q(x_j) Q(s, x_j, a), x_j ~ q

    # -- named sub-losses, each (loss, metadata) -------------------------------------------
    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """BCE of ``Q(s_t, x_t, a_t)`` against the bootstrapped target ``y_t``."""
        k = self.tensor_keys
        failed = tensordict.get(k.terminated).reshape(-1).float()
        ended = tensordict.get(k.done).reshape(-1)
        with torch.no_grad():
            target = failed.clone()
            rows = torch.nonzero(~ended).reshape(-1)
            if rows.numel():
                nxt = tensordict[rows]
                target[rows] = self.failure_value(self.target_qvalue_network_params, self._state(nxt, ("next",)),
                                                  self._policy_action(nxt, ("next",)))
        logits = self._logits(self.qvalue_network_params, self._state(tensordict),
                              tensordict.get(k.perturbation).float().reshape(tensordict.numel(), -1),
                              self._scaled(tensordict.get(k.action).float().reshape(tensordict.numel(), -1)))
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logits, target)
        return loss, {"target_mean": target.mean(), "failures": failed.sum()}

    def policy_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``lambda_q E[U(s, pi(s))] / sg(E[U]) + lambda_bc E||pi(s) - pi_0(s)||^2`` (critic frozen)."""
        action = self._policy_action(tensordict, inverting=self.inverting_gradients)
        value = self.failure_value(self.qvalue_network_params.detach(), self._state(tensordict), action)
        anchor = self._scaled(tensordict.get(self.tensor_keys.start_action).float().reshape(action.shape))
        deviation = (action - anchor).pow(2).sum(-1)
        if self.log_failure:  # every state's relative reduction counts alike
            failure_term = value.clamp_min(1e-12).log().mean()
        elif self.normalize:
            failure_term = value.mean() / value.mean().detach().clamp_min(1e-12)
        else:  # the step grows with the evidence of failure: no data, no move
            failure_term = value.mean()
        loss = self.lambda_q * failure_term + self.lambda_bc * deviation.mean()
        return loss, {"failure_value": value.detach().mean(), "deviation": deviation.detach().mean()}

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_qvalue`` and ``loss_policy`` plus metadata entries."""
        loss_q, meta_q = self.qvalue_loss(tensordict)
        loss_policy, meta_policy = self.policy_loss(tensordict)
        out = {"loss_qvalue": loss_q, "loss_policy": loss_policy}
        for name, value in {**meta_q, **meta_policy}.items():
            out[name] = torch.as_tensor(value).detach().float()
        return TensorDict(out, batch_size=[])
