r"""Threshold routing as a TorchRL policy module.

.. math::

    \pi_{routed}(s) = \pi_{ft}(s) \text{ if } \max_{s'} C(s') \ge \tau \text{ else } \pi_{base}(s)

The max criticality of the current state is written by
:class:`~torchrl_crit.envs.transforms.CriticalPerturbation` when the state is observed, so it is in
the tensordict before the policy acts.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_crit.core import keys
from torchrl_crit.core.routing import route

__all__ = ["RoutedPolicy"]


class RoutedPolicy(TensorDictModuleBase):
    """Per env, act with the finetuned policy when ``max C >= tau``, else with the base policy.

    Both policies run on the whole batch (one vectorised call each) and the outputs are merged
    with ``torch.where``; ``routed_key`` records which one acted.

    Args:
        base_policy: the baseline policy module.
        finetuned_policy: the finetuned policy module (same out_keys).
        tau: routing threshold; ``0`` always routes to the finetuned policy.
        criticality_key: where ``max C`` is read (default ``"max_criticality"``).
        out_keys: entries to merge (default: the policies' out_keys).
        routed_key: where the routing decision is written (default ``"routed_to_finetuned"``).

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> base = TensorDictModule(lambda x: x * 0, in_keys=["observation"], out_keys=["action"])
        >>> fine = TensorDictModule(lambda x: x * 0 + 1, in_keys=["observation"], out_keys=["action"])
        >>> policy = RoutedPolicy(base, fine, tau=0.5)
        >>> td = policy(TensorDict({"observation": torch.ones(3, 1),
        ...                         "max_criticality": torch.tensor([0.1, 0.5, 0.9])}, [3]))
        >>> td["action"].squeeze(-1).tolist(), td["routed_to_finetuned"].tolist()
        ([0.0, 1.0, 1.0], [False, True, True])
    """

    def __init__(
        self,
        base_policy: TensorDictModuleBase,
        finetuned_policy: TensorDictModuleBase,
        *,
        tau: float,
        criticality_key: str | None = None,
        out_keys: Sequence | None = None,
        routed_key: str | None = None,
    ) -> None:
        super().__init__()
        if not 0.0 <= float(tau) <= 1.0:
            raise ValueError(f"tau must lie in [0, 1] (criticality is a probability), got {tau}")
        self.base_policy = base_policy
        self.finetuned_policy = finetuned_policy
        self.tau = float(tau)
        self.criticality_key = criticality_key if criticality_key is not None else keys.MAX_CRITICALITY
        self.routed_key = routed_key if routed_key is not None else keys.ROUTED_TO_FINETUNED
        merged = list(out_keys) if out_keys is not None else list(base_policy.out_keys)
        missing = [k for k in merged if k not in finetuned_policy.out_keys]
        if missing:
            raise ValueError(f"the finetuned policy does not write {missing}; both must share out_keys")
        self.merge_keys = merged
        self.in_keys = list(
            dict.fromkeys([self.criticality_key, *base_policy.in_keys, *finetuned_policy.in_keys])
        )
        self.out_keys = [*merged, self.routed_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the routed outputs and the routing decision into ``tensordict``."""
        criticality = tensordict.get(self.criticality_key, None)
        if criticality is None:
            raise KeyError(
                f"RoutedPolicy needs {self.criticality_key!r} in the tensordict: wrap the env with "
                "CriticalPerturbation (which writes the max criticality of each state)"
            )
        if torch.isnan(criticality).any():
            raise ValueError(
                f"RoutedPolicy read NaN in {self.criticality_key!r}: the env's CriticalPerturbation does not score "
                "in uniform mode; build it with score_uniform=True (domain.make_env(..., score_uniform=True))"
            )
        use_finetuned = route(criticality, self.tau).reshape(tensordict.batch_size)
        base_out = self.base_policy(tensordict.copy())
        fine_out = self.finetuned_policy(tensordict.copy())
        for key in self.merge_keys:
            a, b = fine_out.get(key), base_out.get(key)
            mask = use_finetuned.reshape(use_finetuned.shape + (1,) * (a.ndim - use_finetuned.ndim))
            tensordict.set(key, torch.where(mask, a, b))
        tensordict.set(self.routed_key, use_finetuned)
        return tensordict
