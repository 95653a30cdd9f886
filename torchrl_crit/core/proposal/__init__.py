r"""The epsilon-mixture proposal over a finite candidate set, its settings, and drawing from it.

- :mod:`~torchrl_crit.core.proposal.mixture`: ``q = (1 - eps) kappa(C) / sum kappa(C) + eps P`` (with
  its defensive share), sampling from it and the cumulative-weight guard;
- :mod:`~torchrl_crit.core.proposal.config`: :class:`ProposalConfig`, the validated settings;
- :mod:`~torchrl_crit.core.proposal.draws`: draws from a config, uniform draws under ``P`` and
  unbiased draws of an expectation under ``P``.
"""

from torchrl_crit.core.proposal.config import ProposalConfig
from torchrl_crit.core.proposal.draws import (
    ExpectationDraws,
    draw_expectation_candidates,
    draw_from_proposal,
    draw_uniform_natural,
)
from torchrl_crit.core.proposal.mixture import (
    KAPPAS,
    ProposalDraw,
    guard_active,
    inverse_cdf_sample,
    mixture_proposal,
    sample_proposal,
    validate_natural,
)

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
