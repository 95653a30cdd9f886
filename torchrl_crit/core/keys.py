"""Tensordict keys written and read by torchrl-crit: the one source of truth.

Every module that reads or writes one of these entries takes its key from here as an
overridable default (``in_keys=None -> [CRITICALITY_INPUT]``), the way TorchRL declares keys.
"""

from __future__ import annotations

#: Input vector of the criticality model (state, or ``[state, perturbation]``).
CRITICALITY_INPUT = "criticality_input"
#: Failure logit ``log C / (1 - C)`` written by :class:`~torchrl_crit.CriticalityModule`.
CRITICALITY_LOGIT = "criticality_logit"
#: Failure probability ``C(s)`` of the chosen candidate.
CRITICALITY = "criticality"
#: ``max_{s' in S} C(s')`` over all candidates of the current state (used by routing).
MAX_CRITICALITY = "max_criticality"
#: The perturbation that was applied (its coordinates in the candidate space).
PERTURBATION = "perturbation"
#: Index of the applied perturbation in the candidate set.
PERTURBATION_INDEX = "perturbation_index"
#: ``log P(s) - log q(s)`` of the step's draw.
LOG_STEP_WEIGHT = "log_step_weight"
#: Running ``log W = sum_t log w_t`` of the episode, reset at episode start.
EPISODE_LOG_WEIGHT = "episode_log_weight"
#: Index ``t`` of the state's draw in its episode (0 at reset), written by ``CriticalPerturbation``.
DRAW_STEP = "draw_step"
#: The episode's deviation slot under the one-deviation proposal (``-1``: none).
DEVIATION_STEP = "deviation_step"
#: Per-transition copy of its episode's final ``log W`` (what the replay sampler reads).
EPISODE_FINAL_LOG_WEIGHT = "episode_final_log_weight"
#: Binary outcome of an episode: 1 failure, 0 success.
FAILED = "failed"
#: Binary training label of a criticality sample.
LABEL = "label"
#: Whether the finetuned policy acted (written by the routed policy).
ROUTED_TO_FINETUNED = "routed_to_finetuned"

__all__ = [
    "CRITICALITY",
    "CRITICALITY_INPUT",
    "CRITICALITY_LOGIT",
    "DEVIATION_STEP",
    "DRAW_STEP",
    "EPISODE_FINAL_LOG_WEIGHT",
    "EPISODE_LOG_WEIGHT",
    "FAILED",
    "LABEL",
    "LOG_STEP_WEIGHT",
    "MAX_CRITICALITY",
    "PERTURBATION",
    "PERTURBATION_INDEX",
    "ROUTED_TO_FINETUNED",
]
