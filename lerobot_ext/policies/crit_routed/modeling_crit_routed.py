r"""A LeRobot policy that routes each episode to the base or the finetuned policy by ``C(s0)``.

.. math::

    \pi(\cdot) = \pi_{ft} \text{ if } C(s_0) \ge \tau \text{ else } \pi_{base}, \quad
    \text{decided once per episode}

The decision is made at the first ``select_action`` after ``reset()`` (per env of a vectorised
batch) and kept for the episode. Each sub-policy keeps its own action queue and is queried on
the whole batch, so a queue never holds the other policy's actions; the outputs are merged per
env. Policy type ``crit_routed``
(:mod:`~lerobot_ext.policies.crit_routed.configuration_crit_routed`); ``save_pretrained`` writes the config, the two
sub-policies (``base/``, ``finetuned/``) and the criticality model; ``from_pretrained`` reads
them back.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from lerobot_ext.policies.crit_routed.configuration_crit_routed import CritRoutedConfig
from torchrl_crit.core.fit import load_criticality, save_criticality
from torchrl_crit.core.labels import right_pad
from torchrl_crit.core.routing import RoutingSweep, route, sweep_routing_threshold

__all__ = ["CritRoutedConfig", "CritRoutedPolicy", "tau_per_suite"]  # the config re-exported for one import

CRITICALITY_FILE = "criticality.pt"


class CritRoutedPolicy(PreTrainedPolicy):
    """Route each episode to ``base`` or ``finetuned`` by ``C(s0) >= tau``.

    Args:
        config: the routed configuration.
        base_policy: the base LeRobot policy.
        finetuned_policy: the finetuned LeRobot policy (same features).
        criticality: a torchrl-crit criticality network on the (padded) state.
    """

    config_class = CritRoutedConfig
    name = "crit_routed"

    def __init__(self, config: CritRoutedConfig, base_policy: PreTrainedPolicy | None = None,
                 finetuned_policy: PreTrainedPolicy | None = None, criticality: nn.Module | None = None,
                 **kwargs) -> None:
        if base_policy is None or finetuned_policy is None or criticality is None:
            raise ValueError("CritRoutedPolicy needs base_policy, finetuned_policy and criticality "
                             "(or use CritRoutedPolicy.from_pretrained)")
        config.base_type = config.base_type or base_policy.config.type
        config.finetuned_type = config.finetuned_type or finetuned_policy.config.type
        config.criticality_config = dict(getattr(criticality, "config", {}))
        if not config.input_features:
            config.input_features = dict(base_policy.config.input_features)
            config.output_features = dict(base_policy.config.output_features)
        super().__init__(config)
        self.config = config
        self.base = base_policy
        self.finetuned = finetuned_policy
        self.criticality = criticality.eval()
        self.use_finetuned: Tensor | None = None  # per env, for the current episode
        self.last_criticality: Tensor | None = None

    def reset(self) -> None:
        """Forget the routing decision and reset both policies' queues."""
        self.use_finetuned = None
        self.last_criticality = None
        self.base.reset()
        self.finetuned.reset()

    @torch.no_grad()
    def route(self, batch: dict[str, Tensor]) -> Tensor:
        """The per-env decision for the episode (made on the first call after ``reset``)."""
        if self.use_finetuned is None:
            if self.config.state_feature not in batch:
                raise KeyError(f"the batch has no {self.config.state_feature!r}; set state_feature in the config")
            state = batch[self.config.state_feature].float().reshape(batch[self.config.state_feature].shape[0], -1)
            if self.config.pad_to is not None:
                state = right_pad(state, self.config.pad_to)
            self.last_criticality = torch.sigmoid(self.criticality(state.to(next(self.criticality.parameters()).device)))
            self.use_finetuned = route(self.last_criticality, self.config.tau).cpu()
        return self.use_finetuned

    def _merge(self, batch: dict[str, Tensor], method: str, **kwargs) -> Tensor:
        decision = self.route(batch)
        if bool(decision.all()):
            return getattr(self.finetuned, method)(batch, **kwargs)
        if not bool(decision.any()):
            return getattr(self.base, method)(batch, **kwargs)
        fine = getattr(self.finetuned, method)(batch, **kwargs)
        base = getattr(self.base, method)(batch, **kwargs)
        mask = decision.to(fine.device).reshape(-1, *([1] * (fine.ndim - 1)))
        return torch.where(mask, fine, base)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action per env from the policy its episode is routed to."""
        return self._merge(batch, "select_action", **kwargs)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """An action chunk per env from the routed policy."""
        return self._merge(batch, "predict_action_chunk", **kwargs)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        """Training loss of the finetuned branch (the routed policy trains only that one)."""
        return self.finetuned.forward(batch)

    def get_optim_params(self) -> dict:
        return self.finetuned.get_optim_params()

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        self.config._save_pretrained(save_directory)
        self.base.save_pretrained(save_directory / "base")
        self.finetuned.save_pretrained(save_directory / "finetuned")
        save_criticality(self.criticality, save_directory / CRITICALITY_FILE, metadata={"tau": self.config.tau})

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | os.PathLike, *, config: CritRoutedConfig | None = None,
                        **kwargs) -> CritRoutedPolicy:
        """Load a routed policy saved by :meth:`save_pretrained` from a local folder."""
        from lerobot.policies.factory import get_policy_class

        path = Path(pretrained_name_or_path)
        if not path.is_dir():
            raise FileNotFoundError(f"{path} is not a local folder written by CritRoutedPolicy.save_pretrained")
        config = config or PreTrainedConfig.from_pretrained(path)
        base = get_policy_class(config.base_type).from_pretrained(path / "base")
        finetuned = get_policy_class(config.finetuned_type).from_pretrained(path / "finetuned")
        criticality, _ = load_criticality(path / CRITICALITY_FILE)
        policy = cls(config, base_policy=base, finetuned_policy=finetuned, criticality=criticality)
        policy.eval()
        return policy


def tau_per_suite(records: dict[str, dict[str, Any]], *, thresholds: Any = None) -> dict[str, RoutingSweep]:
    """Sweep ``tau`` separately for each suite from per-episode validation records.

    Args:
        records: ``{suite: {"criticality": [N], "base_failed": [N], "finetuned_failed": [N]}}``
            (optionally ``"log_weight"``) from rollouts of both policies on the same states.
        thresholds: the grid (default ``torchrl_crit.DEFAULT_THRESHOLDS``).

    Returns:
        ``{suite: RoutingSweep}``; ``sweep.tau`` goes into ``CritRoutedConfig(tau=...)``.
    """
    return {
        suite: sweep_routing_threshold(r["criticality"], r["base_failed"], r["finetuned_failed"],
                                       r.get("log_weight"), thresholds=thresholds)
        for suite, r in records.items()
    }
