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
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import torch

__all__ = [
    "KAPPAS",
    "ExpectationDraws",
    "ProposalConfig",
    "ProposalDraw",
    "draw_expectation_candidates",
    "draw_from_proposal",
    "draw_uniform_natural",
    "guard_active",
    "inverse_cdf_sample",
    "mixture_proposal",
    "sample_proposal",
    "validate_natural",
]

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


@dataclass
class ProposalConfig:
    """Settings of the criticality-guided proposal; defaults reproduce the Go2 setting.

    Args:
        epsilon: mixture weight of ``P`` in ``(0, 1]`` (Go2 and ManiSkill: 0.01; 1 = uniform).
        kappa: ``"identity"`` (Go2) or ``"exp"`` (ManiSkill).
        beta: temperature of ``kappa="exp"`` (ManiSkill: 3.0).
        gate_threshold: use ``P`` when ``max C <= gate_threshold`` (ManiSkill: 0.5; Go2: none).
        gate_ratio: use ``P`` when ``max C <= gate_ratio * E_P[C]`` (value evaluation; none in
            the paper, which has no value proposal).
        guard_threshold: cumulative-weight guard on ``W`` (ManiSkill: 1e-2; Go2: none). Leave it
            off for evaluation: under a good proposal ``W`` falls to about ``mu`` on failures.
        deviation_steps: ``None`` (the paper): every step draws from ``q``. An int ``H``: the
            one-deviation proposal (:mod:`torchrl_crit.core.deviation`): each episode draws from
            ``q`` at one step chosen uniformly among its first ``H`` draws and from ``P`` at the
            others, weighted by the mixture over that step (evaluation where a failure follows
            one rare perturbation; not in the paper; checked unbiased through the transform, see
            the module's note).
        excess_ratio: ``rho >= 1`` of ``kappa="value_excess"`` (``P (V - rho U)_+``; not in the
            paper): 1 is the plain excess.
        defensive_weight: ``delta``, the share of ``q`` drawn from the tempered ``P_tau ~ P^tau``
            (not in the paper; 0: none): rare candidates the criticality underrates keep
            ``q >= delta P_tau``, so a failure behind one of them is not weighed ``1 / eps``.
        defensive_temperature: ``tau`` in ``(0, 1]`` of ``P_tau``.

    Examples:
        >>> ProposalConfig.maniskill()
        ProposalConfig(epsilon=0.01, kappa='exp', beta=3.0, gate_threshold=0.5, guard_threshold=0.01, gate_ratio=None, deviation_steps=None, excess_ratio=1.0, defensive_weight=0.0, defensive_temperature=1.0)
    """

    epsilon: float = 0.01
    kappa: Literal["identity", "exp", "value", "value_excess"] = "identity"
    beta: float = 1.0
    gate_threshold: float | None = None
    guard_threshold: float | None = None
    gate_ratio: float | None = None
    deviation_steps: int | None = None
    excess_ratio: float = 1.0
    defensive_weight: float = 0.0
    defensive_temperature: float = 1.0

    def __post_init__(self) -> None:
        self.epsilon = _check_epsilon(self.epsilon)
        self.defensive_weight, self.defensive_temperature = _check_defensive(
            self.defensive_weight, self.defensive_temperature, self.epsilon)
        self.beta = _check_beta(self.beta)
        if self.kappa not in KAPPAS:
            raise ValueError(f"kappa must be one of {KAPPAS}, got {self.kappa!r}")
        self.excess_ratio = _check_excess_ratio(self.excess_ratio, self.kappa)
        if self.kappa != "exp" and self.beta != 1.0:
            raise ValueError(f"beta only applies to kappa='exp'; leave beta=1.0 with {self.kappa!r}")
        if self.gate_ratio is not None and not (math.isfinite(self.gate_ratio) and self.gate_ratio >= 1.0):
            raise ValueError(
                f"gate_ratio must be a finite number >= 1 (max V / E_P[V] is never below 1), got {self.gate_ratio}"
            )
        if self.guard_threshold is not None and not 0.0 < self.guard_threshold <= 1.0:
            raise ValueError(f"guard_threshold must lie in (0, 1], got {self.guard_threshold}")
        if self.deviation_steps is not None:
            if isinstance(self.deviation_steps, bool) or not isinstance(self.deviation_steps, int) \
                    or self.deviation_steps < 1:
                raise ValueError(f"deviation_steps must be an int >= 1 (the draws the one deviation is chosen "
                                 f"among, e.g. the horizon) or None, got {self.deviation_steps!r}")
            if self.guard_threshold is not None:
                raise ValueError("guard_threshold reads the product weight of per-step draws; the one-deviation "
                                 "proposal (deviation_steps) has no such product: set guard_threshold=None")

    @classmethod
    def go2(cls) -> ProposalConfig:
        """The Go2 setting: ``kappa(C) = C``, ``eps = 0.01``."""
        return cls(epsilon=0.01, kappa="identity")

    @classmethod
    def maniskill(cls) -> ProposalConfig:
        """The ManiSkill wrapper: softmax(3 C), eps 0.01, gate 0.5, guard 1e-2."""
        return cls(epsilon=0.01, kappa="exp", beta=3.0, gate_threshold=0.5, guard_threshold=1e-2)

    @classmethod
    def value(cls, *, epsilon: float = 0.05, gate_ratio: float | None = 2.0) -> ProposalConfig:
        """Evaluation with failure values ``V(s, a)``: ``q = (1 - eps) P V / U + eps P``, gated.

        The defaults (eps 0.05, gate 2) are the ground-truth pendulum's measured choice
        (``benchmarks/is_efficiency.py``); no guard (see ``guard_threshold``).
        """
        return cls(epsilon=epsilon, kappa="value", gate_ratio=gate_ratio)

    @classmethod
    def one_deviation(cls, steps: int, *, epsilon: float = 0.05, gate_ratio: float | None = None,
                      excess_ratio: float = 1.0, defensive_weight: float = 0.0,
                      defensive_temperature: float = 1.0) -> ProposalConfig:
        """One deviation per episode among its first ``steps`` draws, shaped ``P (V - rho U)_+`` (eps 0.05, no gate)."""
        return cls(epsilon=epsilon, kappa="value_excess", gate_ratio=gate_ratio, deviation_steps=steps,
                   excess_ratio=excess_ratio, defensive_weight=defensive_weight,
                   defensive_temperature=defensive_temperature)

    @classmethod
    def uniform(cls) -> ProposalConfig:
        """``eps = 1``: ``q = P``, for unbiased evaluation and the random-control arm."""
        return cls(epsilon=1.0)

    def proposal(
        self,
        scores: torch.Tensor,
        *,
        natural: torch.Tensor | None = None,
        episode_log_weight: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``q`` for ``scores`` (see :func:`mixture_proposal`), ``P`` where the guard is active.

        Args:
            scores: criticality ``C(s)``, shape ``[..., K]``.
            natural: ``P`` over the last dim (default uniform).
            episode_log_weight: running ``log W`` per row (shape ``[...]``) for the guard.

        Returns:
            ``q`` (float64, shape of ``scores``).
        """
        q = mixture_proposal(
            scores,
            epsilon=self.epsilon,
            kappa=self.kappa,
            beta=self.beta,
            natural=natural,
            gate_threshold=self.gate_threshold,
            gate_ratio=self.gate_ratio,
            excess_ratio=self.excess_ratio,
            defensive_weight=self.defensive_weight,
            defensive_temperature=self.defensive_temperature,
        )
        if episode_log_weight is None or self.guard_threshold is None:
            return q
        tripped = guard_active(episode_log_weight.to(q.device), self.guard_threshold)
        if tripped.shape != q.shape[:-1]:
            raise ValueError(
                f"episode_log_weight has shape {tuple(tripped.shape)}, expected the scores' "
                f"leading shape {tuple(q.shape[:-1])}"
            )
        natural_q = (
            torch.full_like(q, 1.0 / q.shape[-1])
            if natural is None
            else validate_natural(natural, q.shape[-1]).to(q.device).expand_as(q)
        )
        return torch.where(tripped.unsqueeze(-1), natural_q, q)


def draw_from_proposal(
    scores: torch.Tensor,
    config: ProposalConfig,
    *,
    natural: torch.Tensor | None = None,
    episode_log_weight: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[ProposalDraw, torch.Tensor]:
    r"""Build ``q`` from ``scores``, draw one candidate per row and update ``log W``.

    .. math::

        \log W_t = \log W_{t-1} + \log P(i_t) - \log q_t(i_t)

    Args:
        scores: criticality ``C(s)``, shape ``[..., K]``.
        config: the proposal settings.
        natural: ``P`` (default uniform).
        episode_log_weight: running ``log W`` per row before this step (default zeros).
        generator: seeded generator for the draw.

    Returns:
        ``(draw, new_episode_log_weight)``.
    """
    if episode_log_weight is None:
        episode_log_weight = torch.zeros(scores.shape[:-1], dtype=torch.float64)
    episode_log_weight = episode_log_weight.to(torch.float64)
    q = config.proposal(scores, natural=natural, episode_log_weight=episode_log_weight)
    draw = sample_proposal(q, natural=natural, generator=generator)
    return draw, episode_log_weight.to(draw.log_step_weight.device) + draw.log_step_weight


def draw_uniform_natural(
    scores: torch.Tensor,
    config: ProposalConfig,
    *,
    episode_log_weight: torch.Tensor,
    generator: torch.Generator | None = None,
) -> ProposalDraw:
    r"""One draw per row from :meth:`ProposalConfig.proposal` with uniform ``P``, fused.

    The same distribution and weights as ``sample_proposal(config.proposal(...))`` in a few
    vector ops (the per-step hot path of :class:`~torchrl_crit.envs.transforms.CriticalPerturbation`):
    rows where the gate, the guard or an all-zero score switch to ``P`` get ``eps = 1``, and

    .. math::

        F_k = (1 - \epsilon_r)\,\textstyle\sum_{j \le k} \hat\kappa_j + \epsilon_r\, k / K, \qquad
        \log w = -\log K - \log q_i

    Args:
        scores: ``[N, K]`` criticality (validated like :func:`mixture_proposal`).
        config: proposal settings.
        episode_log_weight: ``[N]`` running ``log W`` (for the guard).
        generator: seeded generator.

    Returns:
        :class:`ProposalDraw` of shape ``[N]``.
    """
    _check_scores(scores)
    scores64 = scores.to(torch.float64).reshape(-1, scores.shape[-1])
    rows, num_candidates = scores64.shape
    if config.kappa == "exp":
        shaped = torch.softmax(config.beta * scores64, dim=-1)
        to_natural = torch.zeros(rows, dtype=torch.bool)
    else:  # identity and value coincide under a uniform P; value_excess: (C - rho mean C)_+
        mass = ((scores64 - config.excess_ratio * scores64.mean(-1, keepdim=True)).clamp_min(0.0)
                if config.kappa == "value_excess"
                else scores64)
        total = mass.sum(-1, keepdim=True)
        to_natural = total.squeeze(-1) <= 0
        shaped = mass / total.clamp_min(torch.finfo(torch.float64).tiny)
    if config.gate_threshold is not None:
        to_natural = to_natural | (scores64.amax(-1) <= config.gate_threshold)
    if config.gate_ratio is not None:
        to_natural = to_natural | (scores64.amax(-1) <= config.gate_ratio * scores64.mean(-1))  # E_P[C], P uniform
    if config.guard_threshold is not None:
        to_natural = to_natural | guard_active(episode_log_weight.reshape(-1).to(torch.float64), config.guard_threshold)
    # uniform P: P_tau = P for every tau, so q = (1 - eps - delta) shaped + (eps + delta) P
    eps = torch.full((rows,), config.epsilon + config.defensive_weight,
                     dtype=torch.float64).masked_fill(to_natural, 1.0).unsqueeze(-1)
    ramp = torch.arange(1, num_candidates + 1, dtype=torch.float64) / num_candidates  # cumulative P
    cdf = (1.0 - eps) * shaped.cumsum(-1) + eps * ramp
    index = inverse_cdf_sample(cdf, generator=generator).squeeze(-1)
    q_index = (1.0 - eps.squeeze(-1)) * shaped.gather(-1, index[:, None]).squeeze(-1) + eps.squeeze(-1) / num_candidates
    return ProposalDraw(index, -math.log(num_candidates) - q_index.log())  # log w = log P - log q


class ExpectationDraws(NamedTuple):
    """Candidates drawn to estimate an expectation under ``P`` (:func:`draw_expectation_candidates`).

    Attributes:
        index: ``[N, m]`` candidate indices.
        weight: ``[N, m]`` their likelihood ratios ``P(x) / q(x)`` (float32; ones where ``q = P``).
    """

    index: torch.Tensor
    weight: torch.Tensor


def _check_expectation_draws(samples: Any, uniform_share: Any, *, samples_name: str = "samples",
                             share_name: str = "uniform_share") -> None:
    """Raise ``ValueError`` unless ``samples`` is a whole number >= 1 and ``uniform_share`` lies in ``[0, 1)``."""
    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise ValueError(f"{samples_name} must be a whole number >= 1 (None: the exact sum over all candidates), "
                         f"got {samples!r}")
    if not 0.0 <= float(uniform_share) < 1.0:
        raise ValueError(f"{share_name} must be in [0, 1) (0: draw from P itself), got {uniform_share!r}")


def draw_expectation_candidates(natural: torch.Tensor, rows: int, samples: int, *, uniform_share: float = 0.0,
                                generator: torch.Generator | None = None) -> ExpectationDraws:
    r"""``m`` candidates per row from ``q = (1 - rho) P + rho / K``, weighted to estimate ``E_P[f]`` without bias.

    .. math::

        \hat U = \frac1m \sum_{j=1}^m \frac{P(x_j)}{q(x_j)}\, f(x_j), \quad x_j \sim q, \qquad
        \mathbb{E}_q[\hat U] = \textstyle\sum_x P(x) f(x).

    ``rho = 0`` draws from ``P`` itself (weights 1). A uniform share keeps candidates that ``P``
    makes rare but that carry most of ``f`` (Go2's tall bumps: 0.1% of ``P``) in every handful of
    draws; each weight is then at most ``1 / (1 - rho)``. Costs ``m`` instead of ``K`` evaluations of
    ``f`` per row (Go2: 10^4 candidates).

    Args:
        natural: ``[K]`` probabilities ``P`` (summing to 1).
        rows: ``N``, the number of independent estimates.
        samples: ``m >= 1`` draws per row.

    Keyword Args:
        uniform_share: ``rho`` in ``[0, 1)``.
        generator: seeds the draws.

    Returns:
        :class:`ExpectationDraws` of shape ``[N, m]``.

    Examples:
        >>> natural = torch.tensor([0.999, 0.001])
        >>> draws = draw_expectation_candidates(natural, 4, 3, uniform_share=0.5, generator=torch.Generator().manual_seed(0))
        >>> draws.index.shape
        torch.Size([4, 3])
        >>> bool(torch.allclose(draws.weight, (natural / (0.5 * natural + 0.5 / 2))[draws.index]))  # P / q
        True
    """
    _check_expectation_draws(samples, uniform_share)
    natural = natural.to(torch.float32)
    proposal = natural if uniform_share == 0.0 else (1 - uniform_share) * natural + uniform_share / natural.numel()
    index = torch.multinomial(proposal, rows * int(samples), replacement=True, generator=generator).reshape(rows, -1)
    weight = (natural / proposal)[index]  # w = P(x) / q(x): 1 where q = P
    return ExpectationDraws(index, weight)
