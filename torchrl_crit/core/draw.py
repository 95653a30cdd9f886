r"""One perturbation per state: score the candidates, draw from the proposal, weigh the draw.

.. math::

    i_t \sim q_t = (1 - \epsilon)\, \kappa(C(s_t, \cdot)) / \textstyle\sum \kappa + \epsilon P,
    \qquad \log w_t = \log P(i_t) - \log q_t(i_t), \qquad \log W_t = \log W_{t-1} + \log w_t

:class:`PerturbationSampler` holds what the draw needs (the candidate set and ``P``, the scorer,
an optional cell partition) and picks the path: no model (``i ~ P``, nothing scored), the fused
draw for a uniform ``P``, the general flat draw, or the two-stage draw over cells
(:class:`~torchrl_crit.core.two_stage.TwoStageProposal`). Every path returns a
:class:`PerturbationDraw`. :class:`~torchrl_crit.envs.transforms.CriticalPerturbation` is the TorchRL
face of this sampler.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from torchrl_crit.core.criticality.scoring import CandidateScorer
from torchrl_crit.core.deviation import one_deviation_log_weight, sample_one_deviation
from torchrl_crit.core.proposal import (
    ProposalConfig,
    draw_uniform_natural,
    sample_proposal,
)
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.two_stage import CellPartition, TwoStageProposal

__all__ = ["PerturbationDraw", "PerturbationSampler"]


class PerturbationDraw(NamedTuple):
    """One draw per row (``N`` rows).

    Attributes:
        perturbation: the drawn candidate's value, ``[N, D]``.
        perturbation_index: its index in the candidate set, ``[N]`` int64 (``-1``: no draw).
        criticality: its score ``C(s, a_i)``, ``[N]`` float32 (NaN when not scored).
        max_criticality: ``max_a C(s, a)`` (two-stage: a lower bound), ``[N]`` float32.
        log_step_weight: ``log w = log P(i) - log q(i)``, ``[N]`` float64.
        episode_log_weight: ``log W`` after this draw, ``[N]`` float64.
    """

    perturbation: torch.Tensor
    perturbation_index: torch.Tensor
    criticality: torch.Tensor
    max_criticality: torch.Tensor
    log_step_weight: torch.Tensor
    episode_log_weight: torch.Tensor

    def where(self, mask: torch.Tensor, other: PerturbationDraw) -> PerturbationDraw:
        """Row-wise ``self`` where ``mask`` ``[N]`` is true, else ``other``."""
        return PerturbationDraw(*(
            torch.where(mask.reshape(mask.shape + (1,) * (mine.ndim - mask.ndim)), mine, theirs)
            for mine, theirs in zip(self, other, strict=True)
        ))


class PerturbationSampler:
    """Draw a perturbation for each state from the proposal of a criticality scorer.

    Args:
        space: the candidate set and its natural distribution ``P``.
        scorer: a :class:`~torchrl_crit.core.criticality.scoring.CandidateScorer`, a criticality
            network on ``[state, perturbation]`` (a scorer over ``space`` is built from it), or
            ``None`` (draws from ``P`` only; criticality outputs 0).
        partition: draw with the two-stage proposal over these cells instead of scoring every
            candidate; ``max_criticality`` is then the larger of the stage-1 maximum over the cell
            representatives and the maximum over the chosen cell.
        cell_epsilon: stage-1 floor of the two-stage proposal in guided draws (default: the
            proposal's ``epsilon``).

    Examples:
        >>> from torchrl_crit.core.criticality.models import CriticalityMLP
        >>> space = PerturbationSpace.grid(3, dims=1)
        >>> sampler = PerturbationSampler(space, CriticalityMLP(2 + 1, (8,)))
        >>> draw = sampler.draw(torch.zeros(4, 2), ProposalConfig(epsilon=0.1),
        ...                     generator=torch.Generator().manual_seed(0))
        >>> draw.perturbation.shape, draw.episode_log_weight.dtype
        (torch.Size([4, 1]), torch.float64)
    """

    def __init__(self, space: PerturbationSpace, scorer: CandidateScorer | nn.Module | None, *,
                 partition: CellPartition | None = None, cell_epsilon: float | None = None) -> None:
        if scorer is not None and not isinstance(scorer, CandidateScorer):
            scorer = CandidateScorer(scorer, space.candidates)
        if scorer is not None and scorer.num_candidates != space.num_candidates:
            raise ValueError(f"the scorer holds {scorer.num_candidates} candidates, the space {space.num_candidates}")
        self.space = space
        self.scorer = scorer
        self.partition = partition
        self.cell_epsilon = cell_epsilon
        self._natural = space.natural  # None = uniform (the fused draw; no per-step validation of P)
        self._natural_cdf = space.natural_probs().cumsum(0)  # for draws without a model
        self.rep_scorer = (CandidateScorer(scorer.model, partition.representatives_for(space.candidates))
                           if partition is not None and scorer is not None else None)
        self._two_stage: dict[bool, TwoStageProposal] = {}
        self._cell_of = partition.cell_of() if partition is not None else None

    @property
    def state_dim(self) -> int | None:
        """Width of the criticality state the scorer reads (``None`` without a model)."""
        return self.scorer.state_dim if self.scorer is not None else None

    def draw(self, state: torch.Tensor | None, proposal: ProposalConfig, *, rows: int | None = None,
             episode_log_weight: torch.Tensor | None = None, generator: torch.Generator | None = None,
             guided: bool = True) -> PerturbationDraw:
        """One draw per row of ``state``.

        Args:
            state: criticality states ``[N, S]`` (may be ``None`` without a model; give ``rows``).
            proposal: the proposal settings (``ProposalConfig.uniform()`` draws from ``P``).

        Keyword Args:
            rows: ``N`` when ``state`` is ``None``.
            episode_log_weight: ``log W`` before this draw, ``[N]`` (default zeros).
            generator: seeded generator (default: torch's global RNG).
            guided: whether ``proposal`` is the guided one (two-stage: applies ``cell_epsilon``).

        Returns:
            A :class:`PerturbationDraw`.
        """
        if self.scorer is None:  # no model: i ~ P, nothing to score
            return self.draw_natural(None, rows=state.shape[0] if state is not None else rows,
                                     episode_log_weight=episode_log_weight, generator=generator)
        rows = state.shape[0]
        device = state.device
        prior = (torch.zeros(rows, dtype=torch.float64, device=device) if episode_log_weight is None
                 else episode_log_weight.reshape(-1).to(torch.float64))
        if self.partition is not None:
            out = self._two_stage_proposal(proposal, guided).draw(self.rep_scorer, self.scorer, state,
                                                                  episode_log_weight=prior, generator=generator)
            return PerturbationDraw(self.space.candidates[out.index], out.index, out.criticality,
                                    torch.maximum(out.max_criticality_stage1, out.max_criticality_cell),
                                    out.log_step_weight, prior + out.log_step_weight)
        scores = self.scorer(state)  # [N, K] float32
        if self._natural is None:  # uniform P: the fused draw (same q and weights, fewer ops)
            sample = draw_uniform_natural(scores, proposal, episode_log_weight=prior, generator=generator)
        else:
            q = proposal.proposal(scores.to(torch.float64), natural=self._natural, episode_log_weight=prior)
            sample = sample_proposal(q, natural=self._natural, generator=generator)
        return PerturbationDraw(self.space.candidates[sample.index], sample.index,
                                scores.gather(-1, sample.index[:, None]).squeeze(-1), scores.amax(-1),
                                sample.log_step_weight, prior + sample.log_step_weight)

    def draw_one_deviation(self, state: torch.Tensor, proposal: ProposalConfig, *, draw_step: torch.Tensor,
                           deviation_step: torch.Tensor, episode_log_weight: torch.Tensor | None = None,
                           generator: torch.Generator | None = None) -> PerturbationDraw:
        r"""One draw per row of the one-deviation proposal (:mod:`torchrl_crit.core.deviation`).

        Row ``n`` draws from ``q`` if ``draw_step[n] == deviation_step[n]``, else from ``P``; every
        row is scored (``r_t = q_t(i) / P(i)`` enters the weight at every step) and ``log W``
        follows :math:`W_t^{-1} = W_{t-1}^{-1} + \mathbb 1[t < H] (r_t - 1) / H`.

        Args:
            state: criticality states ``[N, S]``.
            proposal: a proposal with ``deviation_steps = H``.

        Keyword Args:
            draw_step: ``[N]`` index ``t`` of this draw in its episode (0 at reset).
            deviation_step: ``[N]`` the episode's slot (:func:`~torchrl_crit.core.deviation.draw_deviation_slots`).
            episode_log_weight: ``log W_{t-1}`` ``[N]`` (default zeros).
            generator: seeded generator.

        Returns:
            A :class:`PerturbationDraw`; ``log_step_weight`` is ``log P(i) - log q(i)`` of the draw.
        """
        if proposal.deviation_steps is None:
            raise ValueError("draw_one_deviation needs a proposal with deviation_steps set (e.g. "
                             "ProposalConfig.one_deviation(horizon))")
        if self.scorer is None or self.partition is not None:
            raise ValueError("the one-deviation proposal scores every candidate at every step: give a criticality "
                             "model and no cell partition (partition=None)")
        rows = state.shape[0]
        prior = (torch.zeros(rows, dtype=torch.float64, device=state.device) if episode_log_weight is None
                 else episode_log_weight.reshape(-1).to(torch.float64))
        draw_step, deviation_step = draw_step.reshape(-1), deviation_step.reshape(-1)
        scores = self.scorer(state)  # [N, K] float32
        q = proposal.proposal(scores.to(torch.float64), natural=self._natural)
        sample = sample_one_deviation(q, natural=self._natural, deviate=draw_step == deviation_step,
                                      generator=generator)
        log_weight = one_deviation_log_weight(prior, sample.log_step_weight, draw_step < proposal.deviation_steps,
                                              proposal.deviation_steps)
        return PerturbationDraw(self.space.candidates[sample.index], sample.index,
                                scores.gather(-1, sample.index[:, None]).squeeze(-1), scores.amax(-1),
                                sample.log_step_weight, log_weight)

    def draw_natural(self, state: torch.Tensor | None, *, rows: int | None = None,
                     episode_log_weight: torch.Tensor | None = None,
                     generator: torch.Generator | None = None) -> PerturbationDraw:
        """One draw from ``P`` per row, scored only when ``state`` is given (all weights 1).

        The index comes from the same random numbers whether or not the draw is scored, so policies
        evaluated on shared seeds see the same perturbations with and without scoring.

        Args:
            state: criticality states ``[N, S]`` to score (``None``: no scoring; ``criticality`` and
                ``max_criticality`` are NaN).

        Keyword Args:
            rows: ``N`` when ``state`` is ``None``.
            episode_log_weight: ``log W`` before this draw, ``[N]`` (default zeros); unchanged.
            generator: seeded generator (default: torch's global RNG).

        Returns:
            A :class:`PerturbationDraw` with ``log_step_weight = 0``.
        """
        rows = state.shape[0] if state is not None else int(rows)
        device = state.device if state is not None else self._natural_cdf.device
        prior = (torch.zeros(rows, dtype=torch.float64, device=device) if episode_log_weight is None
                 else episode_log_weight.reshape(-1).to(torch.float64))
        cdf = self._natural_cdf  # one 1-D cdf for every row: i = #{k: cdf_k <= u cdf_K}
        uniform = torch.rand(rows, dtype=torch.float64, generator=generator)
        index = torch.searchsorted(cdf, uniform * cdf[-1], right=True).clamp_max_(cdf.numel() - 1)
        if state is None or self.scorer is None:
            criticality = max_criticality = torch.full((rows,), float("nan"), device=device)
        elif self.partition is not None:  # as the two-stage draw reports: representatives and the drawn cell
            cell = self._cell_of[index]
            cell_scores = self.scorer.subset(state, self.partition.members[cell])  # [N, S]
            slot = (self.partition.members[cell] == index[:, None]).int().argmax(-1, keepdim=True)
            criticality = cell_scores.gather(1, slot).squeeze(-1)
            max_criticality = torch.maximum(self.rep_scorer(state).amax(-1), cell_scores.amax(-1))
        else:
            scores = self.scorer(state)  # [N, K]
            criticality, max_criticality = scores.gather(-1, index[:, None]).squeeze(-1), scores.amax(-1)
        return PerturbationDraw(self.space.candidates[index], index, criticality, max_criticality,
                                torch.zeros(rows, dtype=torch.float64, device=device), prior)

    def null(self, episode_log_weight: torch.Tensor) -> PerturbationDraw:
        """No draw (a terminal state): zero perturbation, index -1, ``log w = 0``, ``log W`` kept."""
        prior = episode_log_weight.reshape(-1).to(torch.float64)
        rows, device = prior.shape[0], prior.device
        return PerturbationDraw(torch.zeros(rows, self.space.dim, device=device),
                                torch.full((rows,), -1, dtype=torch.long, device=device),
                                torch.zeros(rows, device=device), torch.zeros(rows, device=device),
                                torch.zeros(rows, dtype=torch.float64, device=device), prior)

    def _two_stage_proposal(self, proposal: ProposalConfig, guided: bool) -> TwoStageProposal:
        cached = self._two_stage.get(guided)
        if cached is None or cached.config is not proposal:
            cell_eps = self.cell_epsilon if guided else None
            cached = self._two_stage[guided] = TwoStageProposal(self.space, self.partition, proposal,
                                                                cell_epsilon=cell_eps)
        return cached
