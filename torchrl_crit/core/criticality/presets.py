"""The paper's criticality architectures and training settings, by name.

Every number comes from the METHOD.md table; a comment marks each choice the paper leaves open.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from torch import nn

from torchrl_crit.core.criticality.models import build_criticality_model
from torchrl_crit.core.fit import FitConfig

__all__ = ["PRESETS", "CriticalityPreset", "get_preset", "make_criticality_model"]


@dataclass(frozen=True)
class CriticalityPreset:
    """A named architecture with its input split and training settings.

    Args:
        name: registry name.
        model: architecture config accepted by :func:`build_criticality_model`.
        state_dim: leading input features that describe the state (factored once per state).
        perturbation_dim: trailing features that describe a candidate perturbation (0 for
            initial-state models, which score states only).
        fit: training settings of the paper for this domain.
        description: where the numbers come from.
    """

    name: str
    model: dict[str, Any]
    state_dim: int
    perturbation_dim: int = 0
    fit: FitConfig = field(default_factory=FitConfig)
    description: str = ""

    def __post_init__(self) -> None:
        if self.state_dim + self.perturbation_dim != self.model["in_features"]:
            raise ValueError(
                f"preset {self.name!r}: state_dim + perturbation_dim = "
                f"{self.state_dim + self.perturbation_dim} != in_features {self.model['in_features']}"
            )

    @property
    def in_features(self) -> int:
        return int(self.model["in_features"])

    def build(self) -> nn.Module:
        """A freshly initialised network of this preset."""
        return build_criticality_model(self.model)


PRESETS: dict[str, CriticalityPreset] = {
    preset.name: preset
    for preset in (
        CriticalityPreset(
            name="go2",
            model=dict(architecture="mlp", in_features=56, hidden=[256, 256], head="two_class",
                       activation="relu"),
            state_dim=52,  # 36-D robot state + 16-D heightmap
            perturbation_dim=4,  # terrain bump (cx, cy, radius, height)
            fit=FitConfig(epochs=100, batch_size=512, lr=1e-3, optimizer="adam"),
            description="Go2: 56 -> 256 -> 256 -> 2, ReLU; 100 epochs, Adam 1e-3, batch 512",
        ),
        CriticalityPreset(
            name="maniskill",
            # "5-layer residual MLP, 512 wide": read as 5 linear layers = input projection,
            # 3 single-linear Pre-LN residual blocks, 2-class head (the paper gives no more).
            model=dict(architecture="residual_mlp", in_features=51, width=512, num_blocks=3,
                       block_depth=1, head="two_class", activation="relu"),
            state_dim=48,  # 48-D obs, zero-padded across tasks
            perturbation_dim=3,  # 3-D external force
            # Training settings are not given for ManiSkill: Go2's are used.
            fit=FitConfig(epochs=100, batch_size=512, lr=1e-3, optimizer="adam"),
            description="ManiSkill: 5-layer residual MLP, 512 wide, 51-D input, 2-class",
        ),
        CriticalityPreset(
            name="libero",
            # Activation and head are not given: GELU and a 1-logit head (BCE).
            model=dict(architecture="residual_mlp", in_features=92, width=128, num_blocks=4,
                       block_depth=2, head="logit", activation="gelu", dropout=0.1),
            state_dim=92,  # initial state right-padded to 92-D (time + qpos 48 + qvel 43)
            # Training settings are not given for LIBERO: RoboTwin's recipe is used.
            fit=FitConfig(epochs=200, batch_size=256, lr=1e-3, weight_decay=1e-4,
                          optimizer="adamw", class_balanced=True),
            description="LIBERO: 4-block Pre-LN residual MLP, 128 wide, dropout 0.1, 92-D",
        ),
        CriticalityPreset(
            name="robotwin",
            model=dict(architecture="mlp", in_features=437, hidden=[512, 512, 256, 128],
                       head="logit", activation="gelu", dropout=0.15, input_layernorm=True),
            state_dim=437,
            fit=FitConfig(epochs=200, batch_size=256, lr=1e-3, weight_decay=1e-4,
                          optimizer="adamw", class_balanced=True, val_fraction=0.15),
            description=(
                "RoboTwin: LayerNorm(437) -> 512 -> 512 -> 256 -> 128 -> 1, GELU, dropout 0.15, "
                "class-balanced BCE, 200 epochs, AdamW 1e-3 wd 1e-4, batch 256"
            ),
        ),
        CriticalityPreset(
            name="pendulum",
            # not a paper domain: the ground-truth pendulum's value criticality V(s, a), measured
            # in studies/is_efficiency/README.md (SiLU for a smooth V; a logit head: V is used in absolute terms)
            model=dict(architecture="mlp", in_features=5, hidden=[64, 64], head="logit", activation="silu"),
            state_dim=3,  # theta, omega, time_left
            perturbation_dim=2,  # push, motor weakness
            fit=FitConfig(epochs=60, batch_size=256, lr=3e-3, select_by="log_loss", val_fraction=0.2),
            description="Pendulum (ground truth): 5 -> 64 -> 64 -> 1, SiLU, log-loss selection",
        ),
        CriticalityPreset(
            name="real_robot",
            model=dict(architecture="mlp", in_features=8, hidden=[32], head="logit",
                       activation="relu", dropout=0.5),
            state_dim=8,  # plate, banana, stem and opposite-end image coordinates
            fit=FitConfig(epochs=500, batch_size=16, lr=3e-3, weight_decay=6e-3,
                          optimizer="adamw", patience=80),
            description="Real robot: 8 -> 32 -> 1, ReLU, dropout 0.5, 500 epochs, lr 3e-3, "
            "wd 6e-3, batch 16, patience 80",
        ),
    )
}


def get_preset(name: str) -> CriticalityPreset:
    """The preset registered as ``name``.

    Raises:
        ValueError: for an unknown name (the message lists the known ones).
    """
    if name not in PRESETS:
        raise ValueError(f"unknown criticality preset {name!r}; known presets: {sorted(PRESETS)}")
    return PRESETS[name]


def make_criticality_model(name: str, **overrides: Any) -> nn.Module:
    """Build the network of preset ``name``, with optional architecture overrides.

    Args:
        name: a key of :data:`PRESETS` (``"go2"``, ``"maniskill"``, ``"libero"``,
            ``"robotwin"``, ``"real_robot"``, ``"pendulum"``).
        **overrides: architecture fields to change, e.g. ``in_features=60``.

    Returns:
        A freshly initialised criticality network.

    Examples:
        >>> sum(p.numel() for p in make_criticality_model("go2").parameters())
        80898
    """
    preset = get_preset(name)
    return build_criticality_model({**preset.model, **overrides})

