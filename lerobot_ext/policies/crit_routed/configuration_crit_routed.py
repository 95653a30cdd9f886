"""Configuration of the routed policy (policy type ``crit_routed``), the LeRobot way.

Importing this module registers ``crit_routed`` with LeRobot's ``PreTrainedConfig``; LeRobot's
factory then finds :class:`~lerobot_ext.policies.crit_routed.modeling_crit_routed.CritRoutedPolicy`
in the sibling ``modeling_crit_routed`` module. The ``lerobot_policy_crit_routed`` plugin
distribution (``plugins/`` in the repository) imports it, so stock LeRobot scripts
(``lerobot-eval --policy.path=<saved crit_routed>``) resolve the type.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig

__all__ = ["CritRoutedConfig"]


@PreTrainedConfig.register_subclass("crit_routed")
@dataclass
class CritRoutedConfig(PreTrainedConfig):
    """Configuration of :class:`CritRoutedPolicy`.

    Args:
        tau: routing threshold on ``C(s0)``; ``0`` always uses the finetuned policy.
        state_feature: batch entry holding the state scored at the episode's first step.
        pad_to: right-pad the state to this many features (LIBERO: 92).
        base_type: policy type of the base policy (e.g. ``"smolvla"``).
        finetuned_type: policy type of the finetuned policy.
        criticality_config: architecture of the criticality network (filled on save).
    """

    tau: float = 0.5
    state_feature: str = "observation.state"
    pad_to: int | None = None
    base_type: str = ""
    finetuned_type: str = ""
    criticality_config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 <= self.tau <= 1.0:
            raise ValueError(f"tau must lie in [0, 1], got {self.tau}")

    @property
    def observation_delta_indices(self) -> list | None:
        return None

    @property
    def action_delta_indices(self) -> list | None:
        return None

    @property
    def reward_delta_indices(self) -> list | None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=1e-5)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        """Features are those of the sub-policies; nothing to validate here."""
