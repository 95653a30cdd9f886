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

The alternative needs no likelihood ratio at all: the one-step (Bellman) identity

.. math::

    V(s_t, a_t) = E[\,U(s_{t+1}) \mid s_t, a_t\,], \qquad U(s) = \textstyle\sum_a P(a) V(s, a),

with ``V = 1`` on a failing step and ``0`` on a surviving last step, holds whatever distribution
drew ``a_t`` and the later perturbations, because the sum over the next perturbation is taken
under ``P`` exactly. Fitted value iteration (:func:`fit_value_by_bootstrapping`) regresses ``V``
on the targets ``U_\theta(s_{t+1})`` of its own current estimate, so steps of stressed-proxy and
guided episodes are used as they are, unweighted; only their coverage of the state space matters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from torchrl_crit.core.criticality.scoring import score_candidates_naive
from torchrl_crit.core.fit import FitConfig
from torchrl_crit.core.proposal import ProposalConfig, draw_expectation_candidates

__all__ = [
    "BootstrapTransitions",
    "ValueFitConfig",
    "ValueTrainingSet",
    "bootstrapped_value_targets",
    "calibration_table",
    "fit_value_by_bootstrapping",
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


class BootstrapTransitions(NamedTuple):
    """Steps for :func:`fit_value_by_bootstrapping`.

    Attributes:
        inputs: ``[N, S + D]`` criticality inputs ``[s_t, a_t]``.
        next_states: ``[N, S]`` criticality state ``s_{t+1}`` (any value where the step ends its episode).
        failed: ``[N]`` bool, the step is a failure (target 1).
        ended: ``[N]`` bool, the step ends its episode (failure or last step; target 1 / 0).
    """

    inputs: torch.Tensor
    next_states: torch.Tensor
    failed: torch.Tensor
    ended: torch.Tensor


@torch.no_grad()
def bootstrapped_value_targets(model: nn.Module, candidates: torch.Tensor, natural: torch.Tensor,
                               transitions: BootstrapTransitions, *, max_rows: int = 1 << 20,
                               candidate_samples: int | None = None,
                               generator: torch.Generator | None = None) -> torch.Tensor:
    r"""``y_t = 1[fail_t]`` where the step ends its episode, else ``U(s_{t+1}) = sum_a P(a) sigmoid(f([s_{t+1}, a]))``.

    With ``candidate_samples = m`` the expectation is estimated from ``m`` perturbations drawn
    from ``P`` per step, :math:`\hat U(s') = \frac1m \sum_{j} V(s', a_j)`, ``a_j ~ P`` (unbiased:
    ``E[\hat U] = U``; the BCE gradient is linear in the target, so the fitted value iteration's
    expected update is the exact one). For large candidate sets (Go2: 10^4) where scoring every
    candidate for every step of every sweep does not fit the budget.

    Args:
        model: the value network on ``[state, perturbation]`` (logit head).
        candidates: ``[K, D]`` perturbations.
        natural: ``[K]`` their natural probabilities ``P``.
        transitions: the steps.
        max_rows: ``[state, perturbation]`` rows per network call (bounds the memory).
        candidate_samples: ``m`` draws from ``P`` per step (``None``: the exact sum over all ``K``).
        generator: seeds the draws.

    Returns:
        ``[N]`` float32 targets in ``[0, 1]``.
    """
    if candidate_samples is not None and candidate_samples < 1:
        raise ValueError(f"candidate_samples must be >= 1 (or None for the exact sum), got {candidate_samples}")
    candidates = candidates.float()
    natural = natural.to(torch.float32)
    targets = transitions.failed.float().clone()
    todo = torch.nonzero(~transitions.ended).reshape(-1)
    if candidate_samples is None:
        per_call = max(1, max_rows // candidates.shape[0])
        for start in range(0, todo.numel(), per_call):
            rows = todo[start:start + per_call]
            values = torch.sigmoid(score_candidates_naive(model, transitions.next_states[rows].float(), candidates))
            targets[rows] = values @ natural  # U(s_{t+1}) = sum_a P(a) V(s_{t+1}, a)
        return targets
    per_call = max(1, max_rows // candidate_samples)
    for start in range(0, todo.numel(), per_call):
        rows = todo[start:start + per_call]
        drawn = draw_expectation_candidates(natural, rows.numel(), candidate_samples, generator=generator).index.reshape(-1)
        states = transitions.next_states[rows].float().repeat_interleave(candidate_samples, 0)
        logits = model(torch.cat([states, candidates[drawn]], -1)).reshape(rows.numel(), candidate_samples)
        targets[rows] = torch.sigmoid(logits).mean(-1)  # U(s') ~ (1/m) sum_j V(s', a_j), a_j ~ P
    return targets


def fit_value_by_bootstrapping(model: nn.Module, candidates: torch.Tensor, natural: torch.Tensor,
                               transitions: BootstrapTransitions, *, iterations: int = 40, epochs: int = 2,
                               batch_size: int = 512, lr: float = 3e-3, seed: int = 0,
                               candidate_samples: int | None = None,
                               progress: bool = False) -> list[dict[str, float]]:
    r"""Fitted value iteration for ``V``: ``iterations`` x (targets from the current model, ``epochs`` of BCE).

    .. math::

        \theta_{k+1} = \arg\min_\theta \sum_t \mathrm{BCE}(f_\theta(s_t, a_t), y^{(k)}_t), \qquad
        y^{(k)}_t = 1[\text{fail}_t] \text{ (episode ends at } t) \text{ else } U_{\theta_k}(s_{t+1})

    Each iteration carries the failure information one step further back in time, so
    ``iterations`` should reach the horizon. The targets are unbiased for ``V`` under any
    behaviour distribution of the perturbations (see the module docstring); the fit is trained in
    place (the last iterate is kept).

    Args:
        model: value network (logit head), trained in place.
        candidates: ``[K, D]`` perturbations.
        natural: ``[K]`` their natural probabilities ``P``.
        transitions: the steps of every collected episode.
        iterations: target refreshes (each one step further back in time).
        epochs: BCE epochs per refresh.
        batch_size: minibatch rows.
        lr: Adam learning rate (kept across refreshes).
        seed: seeds the minibatch order (and the draws of ``candidate_samples``).
        candidate_samples: estimate each target's expectation under ``P`` from this many draws
            (see :func:`bootstrapped_value_targets`; ``None``: the exact sum over all candidates).
        progress: a tqdm bar over iterations.

    Returns:
        Per iteration: mean target, mean BCE of the last epoch.

    Raises:
        ValueError: on inconsistent shapes or no failing step.
    """
    n = transitions.inputs.shape[0]
    if not (transitions.next_states.shape[0] == transitions.failed.numel() == transitions.ended.numel() == n):
        raise ValueError("inputs, next_states, failed and ended must have one row per step")
    if not bool(transitions.failed.any()):
        raise ValueError("no failing step in the transitions: V = 0 everywhere would be fitted; "
                         "collect under a stressed natural distribution first")
    if bool((transitions.failed & ~transitions.ended).any()):
        raise ValueError("a failing step must end its episode (ended = True where failed)")
    generator = torch.Generator().manual_seed(seed)
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    loss_fn = nn.BCEWithLogitsLoss()
    inputs = transitions.inputs.float()
    history = []
    for _ in tqdm(range(iterations), desc="value iteration", disable=not progress, leave=False):
        model.eval()
        targets = bootstrapped_value_targets(model, candidates, natural, transitions,
                                             candidate_samples=candidate_samples, generator=generator)
        model.train()
        total = 0.0
        for _ in range(epochs):
            order = torch.randperm(n, generator=generator)
            total = 0.0
            for start in range(0, n, batch_size):
                rows = order[start:start + batch_size]
                loss = loss_fn(model(inputs[rows]).reshape(-1), targets[rows])
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                total += loss.item() * rows.numel()
        history.append({"mean_target": float(targets.mean()), "bce": total / n})
    model.eval()
    return history


@dataclass
class ValueFitConfig:
    r"""The budget and settings of :func:`fit_value_criticality` (defaults: the pendulum's, measured).

    Args:
        proxy_episodes: episodes of the stressed proxy round.
        proxy_temperature: ``P' \propto P^T`` (``T < 1`` flattens ``P``: rare perturbations common).
        proxy_tilt: ``P' \propto P^T e^{\lambda |a| / \max |a|}``: favours large perturbations
            (what stresses a uniform ``P``, the accumulating regime; 0: none).
        proxy_linear_tilt: per-dimension tilts ``\lambda_d`` of ``P'`` on the signed coordinate,
            ``e^{\sum_d \lambda_d a_d / \max_k |a_{kd}|}`` (None: none): stresses a direction of one
            dimension (e.g. a bump close ahead, a wide bump).
        proxy_abs_tilt: per-dimension tilts ``\nu_d`` on the magnitude,
            ``e^{\sum_d \nu_d |a_d| / \max_k |a_{kd}|}`` (None: none): both extremes of one
            dimension (e.g. deep holes and high bumps).
        rounds: guided collect -> refit rounds.
        round_episodes: episodes per guided round.
        max_log_weight: clip of the future log likelihood ratio in the labels' weights.
        proposal: the value proposal of the guided rounds (and of the evaluation).
        fit: BCE settings (epochs per refit; the epoch kept has the best validation log loss).
        targets: ``"outcome"`` (episode outcomes, future-ratio weights) or ``"bootstrap"``
            (fitted value iteration on all rounds, proxy included, unweighted: targets
            ``U(s_{t+1})`` under ``P``).
        bootstrap_iterations: value-iteration sweeps per refit (``"bootstrap"``; reach the horizon).
        bootstrap_epochs: BCE epochs per sweep.
        candidate_samples: per step, estimate the target's expectation under ``P`` from this many
            draws instead of summing over every candidate (``None``: exact; large candidate sets).
    """

    proxy_episodes: int = 200
    proxy_temperature: float = 0.5
    proxy_tilt: float = 0.0
    proxy_linear_tilt: list[float] | None = None
    proxy_abs_tilt: list[float] | None = None
    rounds: int = 2
    round_episodes: int = 200
    max_log_weight: float = 5.0
    proposal: ProposalConfig = field(default_factory=ProposalConfig.value)
    fit: FitConfig = field(default_factory=lambda: FitConfig(
        epochs=60, batch_size=256, lr=3e-3, select_by="log_loss", val_fraction=0.2, progress=False))
    targets: str = "bootstrap"  # measured: relative variance 0.7 vs 39 per episode at 1e-2 (studies/is_efficiency/README.md)
    bootstrap_iterations: int = 40
    bootstrap_epochs: int = 2
    candidate_samples: int | None = None

    def __post_init__(self) -> None:
        if self.proxy_episodes < 1 or self.rounds < 0 or (self.rounds and self.round_episodes < 1):
            raise ValueError("proxy_episodes must be >= 1, rounds >= 0 and round_episodes >= 1")
        if not math.isfinite(self.proxy_tilt) or self.proxy_tilt < 0:
            raise ValueError(f"proxy_tilt must be a finite number >= 0, got {self.proxy_tilt}")
        for name in ("proxy_linear_tilt", "proxy_abs_tilt"):
            tilts = getattr(self, name)
            if tilts is not None:
                tilts = [float(t) for t in tilts]
                if not tilts or not all(math.isfinite(t) for t in tilts):
                    raise ValueError(f"{name} must be a non-empty list of finite numbers (one per perturbation "
                                     f"dimension) or None, got {getattr(self, name)}")
                setattr(self, name, tilts)
        if not 0.0 < self.proxy_temperature <= 1.0:
            raise ValueError(f"proxy_temperature must lie in (0, 1], got {self.proxy_temperature}")
        if self.targets not in ("outcome", "bootstrap"):
            raise ValueError(f"targets must be 'outcome' or 'bootstrap', got {self.targets!r}")
        if self.candidate_samples is not None and self.candidate_samples < 1:
            raise ValueError(f"candidate_samples must be >= 1 or None, got {self.candidate_samples}")
        if self.fit.select_by != "log_loss":
            raise ValueError("a value model is used in absolute terms: fit.select_by must be 'log_loss'")

    @property
    def budget(self) -> int:
        """Episodes spent fitting: ``proxy_episodes + rounds * round_episodes``."""
        return self.proxy_episodes + self.rounds * self.round_episodes
