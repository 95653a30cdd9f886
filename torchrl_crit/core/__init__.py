"""The environment-free core of torchrl-crit: pure torch + tensordict, no simulator, no LeRobot.

proposal (q and draws), deviation (one deviation per episode), weights (log W), criticality (models, presets, scoring), labels,
fit (training), estimate (failure rates), routing (threshold sweep), io (atomic writes).
"""

from torchrl_crit.core import keys
from torchrl_crit.core.criticality import (
    PRESETS,
    CandidateScorer,
    CriticalityMLP,
    CriticalityModule,
    CriticalityPreset,
    ResidualCriticalityMLP,
    build_criticality_model,
    get_preset,
    make_criticality_model,
    score_candidates_naive,
)
from torchrl_crit.core.criticality.value import (
    ValueTrainingSet,
    calibration_table,
    future_log_ratio,
    value_training_set,
)
from torchrl_crit.core.deviation import (
    draw_deviation_slots,
    one_deviation_log_weight,
    sample_one_deviation,
)
from torchrl_crit.core.draw import PerturbationDraw, PerturbationSampler
from torchrl_crit.core.estimate import (
    FailureRateEstimate,
    PairedComparison,
    SequentialFailureRate,
    failure_rate,
    gamma_midp_interval,
    paired_outcomes,
    rate_ratio_interval,
)
from torchrl_crit.core.fit import (
    FitConfig,
    FitResult,
    criticality_metrics,
    expected_calibration_error,
    fit_criticality,
    load_criticality,
    predict_proba,
    save_criticality,
)
from torchrl_crit.core.labels import (
    LabeledSteps,
    LastKLabeling,
    episode_failed,
    label_episode_outcome,
    label_initial_states,
    label_last_k,
    right_pad,
)
from torchrl_crit.core.proposal import (
    KAPPAS,
    ProposalConfig,
    ProposalDraw,
    draw_from_proposal,
    guard_active,
    mixture_proposal,
    sample_proposal,
    validate_natural,
)
from torchrl_crit.core.routing import (
    DEFAULT_THRESHOLDS,
    RoutingSweep,
    best_threshold,
    route,
    sweep_routing_threshold,
)
from torchrl_crit.core.space import PerturbationSpace, cartesian_grid
from torchrl_crit.core.two_stage import CellPartition, TwoStageDraw, TwoStageProposal
from torchrl_crit.core.weights import (
    accumulate_log_weight,
    effective_sample_size,
    episode_log_weights,
    frame_probabilities,
    normalized_weights,
)

__all__ = [
    "DEFAULT_THRESHOLDS",
    "KAPPAS",
    "PRESETS",
    "CandidateScorer",
    "CellPartition",
    "CriticalityMLP",
    "CriticalityModule",
    "CriticalityPreset",
    "FailureRateEstimate",
    "FitConfig",
    "FitResult",
    "LabeledSteps",
    "LastKLabeling",
    "PairedComparison",
    "PerturbationSpace",
    "ProposalConfig",
    "PerturbationDraw",
    "PerturbationSampler",
    "ProposalDraw",
    "ResidualCriticalityMLP",
    "RoutingSweep",
    "SequentialFailureRate",
    "ValueTrainingSet",
    "TwoStageDraw",
    "TwoStageProposal",
    "accumulate_log_weight",
    "build_criticality_model",
    "calibration_table",
    "cartesian_grid",
    "criticality_metrics",
    "draw_deviation_slots",
    "draw_from_proposal",
    "effective_sample_size",
    "episode_log_weights",
    "frame_probabilities",
    "expected_calibration_error",
    "failure_rate",
    "fit_criticality",
    "future_log_ratio",
    "gamma_midp_interval",
    "get_preset",
    "guard_active",
    "keys",
    "episode_failed",
    "label_episode_outcome",
    "label_initial_states",
    "label_last_k",
    "load_criticality",
    "make_criticality_model",
    "mixture_proposal",
    "normalized_weights",
    "one_deviation_log_weight",
    "paired_outcomes",
    "rate_ratio_interval",
    "predict_proba",
    "right_pad",
    "best_threshold",
    "route",
    "sample_one_deviation",
    "sample_proposal",
    "save_criticality",
    "score_candidates_naive",
    "sweep_routing_threshold",
    "validate_natural",
    "value_training_set",
]
