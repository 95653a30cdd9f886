r"""Drawing candidates: from a proposal config, uniformly under ``P``, and unbiased draws of an expectation under ``P``."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch

from torchrl_crit.core.proposal.config import ProposalConfig
from torchrl_crit.core.proposal.mixture import (
    ProposalDraw,
    _check_scores,
    guard_active,
    inverse_cdf_sample,
    sample_proposal,
)

__all__ = ["draw_from_proposal", "draw_uniform_natural", "ExpectationDraws", "draw_expectation_candidates"]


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
