r"""The epsilon-mixture proposal over a finite candidate set, and drawing from it.

The proposal of METHOD.md (Stage 2) mixes a criticality-shaped distribution with the
natural distribution ``P`` so that every candidate keeps probability at least ``eps * P``:

.. math::

    q(s) = (1 - \epsilon) \frac{\kappa(C(s))}{\sum_{s'} \kappa(C(s'))} + \epsilon P(s),
    \qquad \kappa(C) \in \{C, \exp(\beta C)\}.

An optional defensive component (not in the paper) moves a share ``delta`` of the shaped mass to the
tempered natural distribution :math:`P_\tau \propto P^\tau` (``tau < 1`` flattens ``P``, so rare
candidates the criticality underrates are still drawn often; Hesterberg 1995, Owen & Zhou 2000):

.. math::

    q = (1 - \epsilon - \delta)\,\frac{\kappa(C)}{\sum \kappa(C)} + \epsilon P + \delta P_\tau .

A draw returns the chosen index beside its log step weight ``log P(s) - log q(s)``; the
episode weight ``W = prod_t w_t`` is carried as ``log W`` (products over hundreds of steps
underflow) and the cumulative-weight guard switches the rest of an episode to ``P`` once
``W`` falls below a threshold.
"""

from __future__ import annotations

import math
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

__all__ = ["KAPPAS", "validate_natural", "mixture_proposal", "inverse_cdf_sample", "ProposalDraw", "sample_proposal", "guard_active"]

#: Names of the criticality shaping functions ``kappa``: ``identity`` (``C / sum C``), ``exp``
#: (``softmax(beta C)``), ``value`` (``P V / sum P V``: the zero-variance shape when the
#: scores are failure values ``V(s, a)``; equal to ``identity`` under a uniform ``P``) and
#: ``value_excess`` (``P (V - U)_+ / sum``, ``U = E_P[V]``: the candidates that raise the failure
#: value above the state's mean; the shape for one deviation per episode, where ``P V`` would
#: spend most of ``q`` on harmless candidates whose ``V`` is the failures still to come; with an
#: ``excess_ratio`` ``rho``: ``P (V - rho U)_+``).
KAPPAS = ("identity", "exp", "value", "value_excess")


def _real_scalar(name: str, value: Any) -> float:
    """``value`` as a float: Python, numpy and one-element tensor scalars (not bools or arrays)."""
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.dtype.is_complex:
        value = value.item()
    if isinstance(value, np.generic) and value.size == 1:
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    return float(value)


def _check_epsilon(epsilon: Any) -> float:
    epsilon = _real_scalar("epsilon", epsilon)
    if not 0.0 < epsilon <= 1.0:
        raise ValueError(
            f"epsilon must lie in (0, 1] (got {epsilon!r}): eps = 0 leaves candidates with "
            "zero proposal probability and breaks unbiasedness; use eps = 1 for uniform."
        )
    return epsilon


def _check_excess_ratio(excess_ratio: Any, kappa: str) -> float:
    excess_ratio = _real_scalar("excess_ratio", excess_ratio)
    if not (math.isfinite(excess_ratio) and excess_ratio >= 1.0):
        raise ValueError(f"excess_ratio must be a finite number >= 1 (1: the plain excess V - U), got {excess_ratio}")
    if excess_ratio != 1.0 and kappa != "value_excess":
        raise ValueError(f"excess_ratio only applies to kappa='value_excess'; leave it 1.0 with {kappa!r}")
    return excess_ratio


def _check_defensive(defensive_weight: Any, defensive_temperature: Any, epsilon: float) -> tuple[float, float]:
    defensive_weight = _real_scalar("defensive_weight", defensive_weight)
    defensive_temperature = _real_scalar("defensive_temperature", defensive_temperature)
    if not 0.0 <= defensive_weight <= 1.0 - epsilon:
        raise ValueError(f"defensive_weight must lie in [0, 1 - epsilon] = [0, {1.0 - epsilon:.6g}] (the share of q "
                         f"given to P^tau; epsilon + defensive_weight <= 1), got {defensive_weight}")
    if not 0.0 < defensive_temperature <= 1.0:
        raise ValueError(f"defensive_temperature must lie in (0, 1] (P^tau: 1 is P itself, smaller flattens it; 0 "
                         f"would draw candidates outside P's support), got {defensive_temperature}")
    return defensive_weight, defensive_temperature


def _check_beta(beta: Any) -> float:
    beta = _real_scalar("beta", beta)
    if not math.isfinite(beta) or beta <= 0:
        raise ValueError(f"beta must be a finite number > 0 (the temperature of kappa='exp'), got {beta}")
    return beta


def _check_scores(scores: torch.Tensor) -> None:
    if not isinstance(scores, torch.Tensor):
        raise ValueError(f"scores must be a torch.Tensor of shape [..., K], got {type(scores)}")
    if scores.ndim == 0:
        raise ValueError("scores must have at least one dimension [..., K]; got a scalar")
    if scores.shape[-1] == 0:
        raise ValueError("scores has K = 0 candidates: the candidate set must not be empty")
    if not torch.is_floating_point(scores):
        raise ValueError(f"scores must be a floating tensor, got dtype {scores.dtype}")
    if bool(((scores >= 0) & (scores <= 1)).all()):  # one pass on the hot path (NaN fails both)
        return
    if torch.isnan(scores).any():
        raise ValueError("scores contain NaN: check the criticality model's inputs")
    if torch.isinf(scores).any():
        raise ValueError("scores contain inf: pass probabilities C(s), not unbounded values")
    raise ValueError(
        "scores must be criticality probabilities C(s) in [0, 1]; got the range "
        f"[{scores.min().item():.4g}, {scores.max().item():.4g}] (pass sigmoid(logits), not logits)"
    )


def validate_natural(natural: torch.Tensor | None, num_candidates: int) -> torch.Tensor | None:
    """Check that ``natural`` is a probability vector over ``num_candidates`` candidates.

    Args:
        natural: probabilities ``P`` over the last dim (shape ``[..., K]``), or ``None``.
        num_candidates: the number of candidates ``K``.

    Returns:
        ``natural`` as float64, or ``None`` when it was ``None`` (uniform).

    Raises:
        ValueError: if the shape, sign or normalisation of ``natural`` is wrong.
    """
    if natural is None:
        return None
    natural = torch.as_tensor(natural, dtype=torch.float64)
    if natural.ndim == 0 or natural.shape[-1] != num_candidates:
        raise ValueError(
            f"natural has shape {tuple(natural.shape)} but the scores have K = {num_candidates} "
            "candidates: natural must be a probability vector over the last dim (shape [..., K])"
        )
    if torch.isnan(natural).any() or (natural < 0).any():
        raise ValueError("natural must hold non-negative probabilities (found a negative or NaN)")
    total = natural.sum(-1)
    if not torch.allclose(total, torch.ones_like(total), atol=1e-6, rtol=0):
        raise ValueError(
            f"natural must sum to 1 over the last dim (sums range over [{total.min().item():.6g}, "
            f"{total.max().item():.6g}]): normalise it with natural / natural.sum(-1, keepdim=True)"
        )
    return natural


def mixture_proposal(
    scores: torch.Tensor,
    *,
    epsilon: float,
    kappa: Literal["identity", "exp"] = "identity",
    beta: float = 1.0,
    natural: torch.Tensor | None = None,
    gate_threshold: float | None = None,
    gate_ratio: float | None = None,
    excess_ratio: float = 1.0,
    defensive_weight: float = 0.0,
    defensive_temperature: float = 1.0,
) -> torch.Tensor:
    r"""Epsilon-mixture proposal ``q`` over the last dim of ``scores``.

    .. math::

        q = (1-\epsilon-\delta)\,\kappa(C)/\textstyle\sum_K \kappa(C) + \epsilon P + \delta P_\tau,
        \qquad P_\tau = P^\tau / \textstyle\sum_K P^\tau

    With ``gate_threshold`` set (ManiSkill: 0.5), rows whose ``max C <= gate_threshold`` get
    ``q = P`` (the paper's wrapper samples uniformly unless some candidate is critical). With
    ``gate_ratio`` set, rows whose ``max C <= gate_ratio * sum_a P(a) C(a)`` get ``q = P``: a step
    is decisive only where the candidates' failure values differ (EVALUATION.md's gate). Rows
    whose ``kappa`` sums to zero (all-zero scores with ``kappa="identity"``) also get ``q = P``.

    Args:
        scores: criticality ``C(s)`` in ``[0, 1]``, shape ``[..., K]``.
        epsilon: mixture weight of ``P``, in ``(0, 1]``; ``1`` gives ``q = P``.
        kappa: ``"identity"`` (``kappa(C) = C``, Go2), ``"exp"`` (``exp(beta C)``, ManiSkill) or
            ``"value"`` (``kappa(C) = P C``: the zero-variance proposal for failure values).
        beta: temperature of ``kappa="exp"`` (ManiSkill: 3.0).
        natural: natural distribution ``P`` over the last dim (default uniform ``1/K``).
        gate_threshold: if given, use ``P`` on rows where ``max C <= gate_threshold``.
        gate_ratio: if given, use ``P`` on rows where ``max C <= gate_ratio * E_P[C]``.
        excess_ratio: ``rho >= 1`` of ``kappa="value_excess"``, ``kappa = P (V - rho U)_+``: only
            candidates that raise the failure value to ``rho`` times the state's mean draw ``q``'s
            mass (``rho > 1`` keeps a learned ``V``'s noise on the common harmless candidates, each
            ``P``-weighted, from outweighing rare decisive ones).
        defensive_weight: ``delta``, the share of ``q`` given to the tempered ``P_tau`` (default 0:
            none). It keeps rare candidates that the criticality underrates drawn at ``delta P_tau``;
            ``epsilon + delta <= 1``.
        defensive_temperature: ``tau`` in ``(0, 1]`` of ``P_tau ~ P^tau`` (1: ``P`` itself; under a
            uniform ``P``, ``P_tau = P`` for every ``tau``).

    Returns:
        ``q`` as a float64 tensor of the shape of ``scores``; every entry is ``>= eps * P``.

    Raises:
        ValueError: on ``epsilon`` outside ``(0, 1]``, negative/NaN/inf scores, ``K = 0``, an
            unknown ``kappa``, or a ``natural`` of the wrong shape or not summing to 1.

    Examples:
        >>> q = mixture_proposal(torch.tensor([0.0, 0.5, 1.0, 0.5]), epsilon=0.2)
        >>> q
        tensor([0.0500, 0.2500, 0.4500, 0.2500], dtype=torch.float64)
    """
    epsilon = _check_epsilon(epsilon)
    beta = _check_beta(beta)
    excess_ratio = _check_excess_ratio(excess_ratio, kappa)
    defensive_weight, defensive_temperature = _check_defensive(defensive_weight, defensive_temperature, epsilon)
    _check_scores(scores)
    if kappa not in KAPPAS:
        raise ValueError(f"kappa must be one of {KAPPAS}, got {kappa!r}")
    num_candidates = scores.shape[-1]
    natural = validate_natural(natural, num_candidates)
    scores64 = scores.to(torch.float64)
    if natural is None:
        natural_q = torch.full_like(scores64, 1.0 / num_candidates)
    else:
        natural_q = natural.to(scores64.device).expand_as(scores64)
    use_natural = None
    if kappa == "exp":
        shaped = torch.softmax(beta * scores64, dim=-1)  # exp(beta C) / sum exp(beta C), stable
    else:
        if kappa == "value_excess":  # P (V - rho U)_+, U = sum_a P(a) V(s, a)
            mass = natural_q * (scores64 - excess_ratio * (scores64 * natural_q).sum(-1, keepdim=True)).clamp_min(0.0)
        else:
            mass = scores64 * natural_q if kappa == "value" else scores64  # P V (value) or C (identity)
        total = mass.sum(-1, keepdim=True)
        if bool((total > 0).all()):
            shaped = mass / total
        else:  # rows with all-zero scores: no criticality signal, use P
            use_natural = total.squeeze(-1) <= 0
            shaped = mass / torch.where(total > 0, total, torch.ones_like(total))
    if gate_threshold is not None:
        gated = scores64.amax(-1) <= gate_threshold
        use_natural = gated if use_natural is None else use_natural | gated
    if gate_ratio is not None:
        expected = (scores64 * natural_q).sum(-1)  # U(s) = sum_a P(a) V(s, a)
        gated = scores64.amax(-1) <= gate_ratio * expected
        use_natural = gated if use_natural is None else use_natural | gated
    q = (1.0 - epsilon - defensive_weight) * shaped + epsilon * natural_q
    if defensive_weight > 0:
        tempered = natural_q ** defensive_temperature  # P^tau (0 where P = 0: tau > 0)
        q = q + defensive_weight * tempered / tempered.sum(-1, keepdim=True)
    if use_natural is None:
        return q
    return torch.where(use_natural.unsqueeze(-1), natural_q, q)


def inverse_cdf_sample(
    cdf: torch.Tensor, num_samples: int = 1, *, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Draw ``num_samples`` indices per row from row-wise cumulative weights ``cdf`` ``[N, K]``.

    ``P(index = k) = (cdf_k - cdf_{k-1}) / cdf_K``: the rows need not be normalised, and entries
    of zero mass are never drawn.

    Returns:
        ``[N, num_samples]`` int64 indices.
    """
    uniform = torch.rand(cdf.shape[0], num_samples, dtype=torch.float64, generator=generator)
    return torch.searchsorted(cdf, uniform * cdf[:, -1:], right=True).clamp_max_(cdf.shape[-1] - 1)


class ProposalDraw(NamedTuple):
    """One draw per row: the candidate index and ``log w = log P - log q`` of the draw."""

    index: torch.Tensor
    log_step_weight: torch.Tensor


def sample_proposal(
    q: torch.Tensor,
    *,
    natural: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    num_samples: int | None = None,
) -> ProposalDraw:
    r"""Draw one candidate per row of ``q`` and return it with its log step weight.

    .. math::

        i \sim q, \qquad \log w = \log P(i) - \log q(i)

    Args:
        q: proposal probabilities, shape ``[..., K]`` (e.g. from :func:`mixture_proposal`).
        natural: natural distribution ``P`` (default uniform ``1/K``).
        generator: a seeded :class:`torch.Generator` for reproducible draws.
        num_samples: if given, draw this many i.i.d. candidates per row (outputs gain a
            trailing dim of that size) instead of one.

    Returns:
        :class:`ProposalDraw` with ``index`` (int64, shape ``[...]``, or ``[..., num_samples]``)
        and ``log_step_weight`` (float64, same shape).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> draw = sample_proposal(torch.tensor([[0.0, 1.0]]), generator=g)
        >>> draw.index, draw.log_step_weight
        (tensor([1]), tensor([-0.6931], dtype=torch.float64))
    """
    if q.ndim == 0 or q.shape[-1] == 0:
        raise ValueError(f"q must have shape [..., K] with K > 0, got {tuple(q.shape)}")
    num_candidates = q.shape[-1]
    natural = validate_natural(natural, num_candidates)
    q64 = q.to(torch.float64)
    flat_q = q64.reshape(-1, num_candidates)
    draws = 1 if num_samples is None else int(num_samples)
    index = inverse_cdf_sample(flat_q.cumsum(-1), draws, generator=generator)  # P(k) = q_k
    index = index.reshape(*q.shape[:-1], draws)  # [..., draws]
    log_q = torch.gather(q64, -1, index).log()
    if natural is None:
        log_p = torch.full_like(log_q, -math.log(num_candidates))
    else:
        natural = natural.to(q.device).expand(q.shape)
        log_p = torch.gather(natural, -1, index).log()
    log_step_weight = log_p - log_q  # log w = log P(i) - log q(i)
    if num_samples is None:
        return ProposalDraw(index.squeeze(-1), log_step_weight.squeeze(-1))
    return ProposalDraw(index, log_step_weight)


def guard_active(episode_log_weight: torch.Tensor, guard_threshold: float | None) -> torch.Tensor:
    """Whether the cumulative-weight guard has switched an episode to ``P``.

    The guard trips once ``W < threshold``, i.e. ``log W < log(threshold)``; after it every
    draw is from ``P`` so ``w = 1`` and ``log W`` stays put: the guard is sticky by construction.

    Args:
        episode_log_weight: running ``log W`` per episode, shape ``[...]``.
        guard_threshold: ``W`` threshold (paper: ``1e-2``), or ``None`` for no guard.

    Returns:
        A bool tensor of the shape of ``episode_log_weight``.
    """
    if guard_threshold is None:
        return torch.zeros_like(episode_log_weight, dtype=torch.bool)
    return episode_log_weight < math.log(guard_threshold)
