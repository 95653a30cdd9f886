"""Criticality models ``C_phi(s) = P(failure | s)``: networks, presets, candidate scoring."""

from torchrl_crit.core.criticality.models import (
    CriticalityMLP,
    ResidualCriticalityMLP,
    build_criticality_model,
)
from torchrl_crit.core.criticality.module import CriticalityModule
from torchrl_crit.core.criticality.presets import (
    PRESETS,
    CriticalityPreset,
    get_preset,
    make_criticality_model,
)
from torchrl_crit.core.criticality.scoring import CandidateScorer, score_candidates_naive

__all__ = [
    "PRESETS",
    "CandidateScorer",
    "CriticalityMLP",
    "CriticalityModule",
    "CriticalityPreset",
    "ResidualCriticalityMLP",
    "build_criticality_model",
    "get_preset",
    "make_criticality_model",
    "score_candidates_naive",
]
