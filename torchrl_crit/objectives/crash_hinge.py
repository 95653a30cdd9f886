"""The crash hinge-repulsion term: an auxiliary loss that moves the policy away from crash actions."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey

__all__ = ["CrashHingeRepulsion"]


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
