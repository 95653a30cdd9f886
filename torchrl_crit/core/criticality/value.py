r"""Value criticality for evaluation: the failure value ``V(s, a)``, learned from (guided) rollouts.

For per-step perturbations ``a_t ~ P`` the zero-variance proposal is built from

.. math::

    V(s, a) = P(F = 1 \mid s_t = s, a_t = a, a_{>t} \sim P), \qquad
    U(s) = \textstyle\sum_a P(a) V(s, a), \qquad q^*(a \mid s) = P(a) V(s, a) / U(s),

so that ``w_t = U(s_t) / V(s_t, a_t)`` and, with deterministic dynamics, ``W = prod_t w_t``
telescopes to ``U(s_0)`` on every failing episode (L'Ecuyer and Tuffin, approximate zero-variance
IS for Markov chains; ``../shared/docs/EVALUATION.md``). This module turns rollouts into the
training set of ``V``:

- every step ``(s_t, a_t)`` is labelled with its episode's outcome ``F``;
- a step of an episode drawn from a proposal ``q`` is weighted by the *future* likelihood
  ratio :math:`W_{>t} = \prod_{\tau > t} P(a_\tau) / q(a_\tau \mid s_\tau)`, so that the minimiser
  of the weighted BCE, :math:`E_q[W_{>t} F \mid s, a] / E_q[W_{>t} \mid s, a]`, is again
  ``V(s, a)`` (both expectations are over the future under ``q``, and ``E_q[W_{>t}] = 1``);
- no negative downsampling, so the fitted probabilities are calibrated in absolute terms.

The weights are clipped at ``exp(max_log_weight)`` (a bias toward ``P``-likely futures in return
for bounded variance); the BCE normalises by the sum of weights in every batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

__all__ = [
    "ValueTrainingSet",
    "calibration_table",
    "future_log_ratio",
    "value_training_set",
]


def future_log_ratio(step_log_weight_cumulative: torch.Tensor, episode_final_log_weight: torch.Tensor) -> torch.Tensor:
    r"""``log W_{>t} = log W_T - log W_t`` per step.

    Args:
        step_log_weight_cumulative: ``log W_t`` recorded at each step (the running weight *including*
            the step's own draw, as :class:`~torchrl_crit.envs.transforms.CriticalPerturbation` writes it).
        episode_final_log_weight: the step's episode's ``log W_T``.

    Returns:
        ``[N]`` float64: the log likelihood ratio of the draws after step ``t``.

    Examples:
        >>> future_log_ratio(torch.tensor([0.5, 0.2]), torch.tensor([0.2, 0.2]))
        tensor([-0.3000,  0.0000], dtype=torch.float64)
    """
    return episode_final_log_weight.to(torch.float64) - step_log_weight_cumulative.to(torch.float64)


class ValueTrainingSet(NamedTuple):
    """Inputs ``[N, D]``, episode-outcome labels ``[N]`` and future-ratio weights ``[N]``."""

    inputs: torch.Tensor
    labels: torch.Tensor
    weights: torch.Tensor


def value_training_set(
    inputs: torch.Tensor,
    failed_per_step: torch.Tensor,
    log_weight_cumulative: torch.Tensor | None = None,
    episode_final_log_weight: torch.Tensor | None = None,
    *,
    max_log_weight: float = 5.0,
) -> ValueTrainingSet:
    r"""The weighted BCE training set of ``V`` from recorded steps.

    .. math::

        y_t = F_{e(t)}, \qquad \omega_t = \min(W_{>t}, e^{m})

    Args:
        inputs: ``[N, D]`` criticality inputs ``[state, perturbation]`` of every step.
        failed_per_step: ``[N]`` outcome of each step's episode (0/1).
        log_weight_cumulative: ``[N]`` running ``log W_t`` (None: all episodes drawn from ``P``).
        episode_final_log_weight: ``[N]`` the episode's ``log W_T`` (with ``log_weight_cumulative``).
        max_log_weight: clip of ``log W_{>t}`` (``m``).

    Returns:
        :class:`ValueTrainingSet`.

    Raises:
        ValueError: on mismatched lengths, labels outside ``{0, 1}`` or non-finite weights.
    """
    inputs = torch.as_tensor(inputs, dtype=torch.float32)
    labels = torch.as_tensor(failed_per_step).float().reshape(-1)
    if inputs.ndim != 2 or inputs.shape[0] != labels.numel():
        raise ValueError(f"inputs must be [N, D] with one row per label; got {tuple(inputs.shape)} and {labels.numel()}")
    if not bool(((labels == 0) | (labels == 1)).all()):
        raise ValueError("failed_per_step must hold 0/1 episode outcomes")
    if (log_weight_cumulative is None) != (episode_final_log_weight is None):
        raise ValueError("pass both log_weight_cumulative and episode_final_log_weight, or neither")
    if log_weight_cumulative is None:
        return ValueTrainingSet(inputs, labels, torch.ones_like(labels))
    log_ratio = future_log_ratio(log_weight_cumulative.reshape(-1), episode_final_log_weight.reshape(-1))
    if log_ratio.numel() != labels.numel() or not bool(torch.isfinite(log_ratio).all()):
        raise ValueError("the log weights must be finite, one per step")
    weights = log_ratio.clamp_max(max_log_weight).exp().float()  # min(W_{>t}, e^m)
    return ValueTrainingSet(inputs, labels, weights)


@dataclass(frozen=True)
class CalibrationBin:
    """One bin of :func:`calibration_table`: predicted vs observed (weighted) failure frequency."""

    low: float
    high: float
    mean_predicted: float
    observed: float
    weight: float
    count: int


def calibration_table(
    labels: np.ndarray,
    probs: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    edges: np.ndarray | None = None,
) -> tuple[list[CalibrationBin], float]:
    r"""Reliability table on log-spaced bins and the ECE of the low end (``p < 0.1``).

    .. math::

        \mathrm{ECE}_{low} = \sum_{b:\, p_b < 0.1} \tfrac{n_b}{N_{low}} \,|\bar y_b - \bar p_b| / \bar p_b

    (relative error, as a rare-event proposal uses ``V`` in ratios).

    Args:
        labels: ``[N]`` 0/1.
        probs: ``[N]`` predicted failure values.
        weights: ``[N]`` sample weights (default 1).
        edges: bin edges (default ``0, 1e-6, 1e-5, ..., 0.1, 0.3, 1``).

    Returns:
        ``(bins, low_end_relative_ece)``; empty bins are left out.
    """
    labels = np.asarray(labels, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    weights = np.ones_like(probs) if weights is None else np.asarray(weights, dtype=np.float64)
    if edges is None:
        edges = np.array([0.0, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0 + 1e-9])
    which = np.clip(np.searchsorted(edges, probs, side="right") - 1, 0, len(edges) - 2)
    bins: list[CalibrationBin] = []
    low_err, low_weight = 0.0, 0.0
    for b in range(len(edges) - 1):
        mask = which == b
        total = float(weights[mask].sum())
        if not mask.any() or total <= 0:
            continue
        mean_p = float((weights[mask] * probs[mask]).sum() / total)
        observed = float((weights[mask] * labels[mask]).sum() / total)
        bins.append(CalibrationBin(float(edges[b]), float(min(edges[b + 1], 1.0)), mean_p, observed, total,
                                   int(mask.sum())))
        if edges[b + 1] <= 0.1 + 1e-12 and mean_p > 0:
            low_err += total * abs(observed - mean_p) / mean_p
            low_weight += total
    return bins, (low_err / low_weight if low_weight > 0 else math.nan)
