r"""Two-stage (coarse-to-fine) proposal: score one representative per cell, then one cell.

Scoring all ``K`` candidates every step is the method's hot path. With the candidates
partitioned into cells, stage 1 scores one representative per cell (e.g. its centre) and draws
a cell from an epsilon-mixture over cells; stage 2 scores only that cell's candidates and draws
one from an epsilon-mixture within the cell:

.. math::

    q_1(c) = (1-\epsilon_1) \frac{\kappa(C(r_c))}{\sum_{c'} \kappa(C(r_{c'}))} + \epsilon_1 P(c),
    \qquad
    q_2(s \mid c) = (1-\epsilon_2) \frac{\kappa(C(s))}{\sum_{s' \in c} \kappa(C(s'))}
        + \epsilon_2 \frac{P(s)}{P(c)},

    w(s) = \frac{P(s)}{q_1(c)\, q_2(s \mid c)}.

The weight uses the probability of the proposal actually drawn from, so importance sampling
stays exactly unbiased; the two floors keep ``q_1 q_2 >= eps_1 eps_2 P > 0`` (full support).
Routing needs ``max C`` over all candidates: the stage-1 maximum over representatives is a cheap
stand-in (it is exact when a cell's representative is its most critical member, and otherwise
can be lower than the true maximum); :class:`TwoStageDraw` also reports the maximum over the
chosen cell, and their larger value is the best cheap lower bound of the true maximum.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from torchrl_crit.core.criticality.scoring import CandidateScorer
from torchrl_crit.core.proposal import (
    ProposalConfig,
    guard_active,
    inverse_cdf_sample,
    mixture_proposal,
)
from torchrl_crit.core.space import PerturbationSpace

__all__ = ["CellPartition", "TwoStageDraw", "TwoStageProposal", "check_two_stage_config"]


@dataclass
class CellPartition:
    """A partition of ``K`` candidates into ``M`` cells of equal size ``S``.

    Args:
        members: ``[M, S]`` candidate indices of every cell (each candidate exactly once).
        representatives: ``[M, D]`` the point scored for each cell in stage 1
            (default: the mean of the cell's candidates, i.e. its centre).

    Examples:
        >>> space = PerturbationSpace.grid(10, dims=4)
        >>> part = CellPartition.from_grid(space, cells_per_dim=5)
        >>> part.members.shape
        torch.Size([625, 16])
    """

    members: torch.Tensor
    representatives: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self.members = torch.as_tensor(self.members, dtype=torch.long)
        if self.members.ndim != 2 or self.members.numel() == 0:
            raise ValueError(f"members must be [M, S] candidate indices, got shape {tuple(self.members.shape)}")
        flat = self.members.reshape(-1)
        if not torch.equal(torch.sort(flat).values, torch.arange(flat.numel())):
            raise ValueError("members must list every candidate index 0..K-1 exactly once")

    @property
    def num_cells(self) -> int:
        return int(self.members.shape[0])

    @property
    def cell_size(self) -> int:
        return int(self.members.shape[1])

    def cell_of(self) -> torch.Tensor:
        """``[K]`` cell id of every candidate."""
        cell = torch.empty(self.members.numel(), dtype=torch.long)
        cell[self.members.reshape(-1)] = torch.arange(self.num_cells).repeat_interleave(self.cell_size)
        return cell

    def representatives_for(self, candidates: torch.Tensor) -> torch.Tensor:
        """The stage-1 points: given representatives, or each cell's centre."""
        if self.representatives is not None:
            return torch.as_tensor(self.representatives, dtype=torch.float32)
        return candidates[self.members].mean(1)

    @classmethod
    def from_grid(cls, space: PerturbationSpace, cells_per_dim: int | Sequence[int]) -> CellPartition:
        """Blocks of a Cartesian grid: ``cells_per_dim`` coarse bins along every dimension.

        Args:
            space: a space built by :meth:`PerturbationSpace.grid` (needs ``grid_shape``).
            cells_per_dim: coarse bins per dimension; must divide each grid dimension.

        Returns:
            The partition, with each block's centre as representative.
        """
        if space.grid_shape is None:
            raise ValueError("from_grid needs a space built with PerturbationSpace.grid (grid_shape is unset)")
        shape = space.grid_shape
        cells = [cells_per_dim] * len(shape) if isinstance(cells_per_dim, int) else list(cells_per_dim)
        if len(cells) != len(shape) or any(n % c for n, c in zip(shape, cells, strict=True)):
            raise ValueError(f"cells_per_dim {cells} must divide the grid shape {shape} in every dimension")
        index = torch.arange(space.num_candidates).reshape(shape)
        block = [n // c for n, c in zip(shape, cells, strict=True)]
        # split every axis a into (cells_a, block_a), then bring the cell axes first
        split = index.reshape([v for c, b in zip(cells, block, strict=True) for v in (c, b)])
        dims = len(shape)
        order = [2 * i for i in range(dims)] + [2 * i + 1 for i in range(dims)]
        members = split.permute(order).reshape(torch.Size(cells).numel(), torch.Size(block).numel())
        return cls(members)


class TwoStageDraw(NamedTuple):
    """One two-stage draw per row."""

    index: torch.Tensor  # [N] chosen candidate
    cell: torch.Tensor  # [N] chosen cell
    log_step_weight: torch.Tensor  # [N] log P(s) - log q1(c) - log q2(s|c)
    log_q: torch.Tensor  # [N] log q1(c) + log q2(s|c)
    criticality: torch.Tensor  # [N] C of the chosen candidate
    max_criticality_stage1: torch.Tensor  # [N] max C over cell representatives
    max_criticality_cell: torch.Tensor  # [N] max C over the chosen cell's candidates


def check_two_stage_config(config: ProposalConfig) -> None:
    """Raise ``ValueError`` unless the two-stage draw can take ``config`` (kappa ``identity`` / ``exp``, single-step).

    A recipe whose perturbation space has two-stage cells (``cells_per_dim``) draws its collection
    proposal this way; the schema calls this before anything runs, not after round 0.
    """
    if config.kappa in ("value", "value_excess") or config.gate_ratio is not None \
            or config.deviation_steps is not None or config.defensive_weight > 0:
        raise ValueError(
            f"the two-stage proposal takes kappa 'identity' or 'exp' without gate_ratio, deviation_steps or "
            f"defensive_weight (got kappa {config.kappa!r}, gate_ratio {config.gate_ratio}, deviation_steps "
            f"{config.deviation_steps}, defensive_weight {config.defensive_weight}); draw value, one-deviation and "
            f"defensive proposals single-stage (partition=None: no cells_per_dim)"
        )


class TwoStageProposal:
    """Draws by the two-stage proposal with exact weights (see the module docstring).

    Args:
        space: the candidates and ``P``.
        partition: the cells.
        config: proposal settings (``kappa``, ``beta``, gate, guard); ``config.epsilon`` is the
            floor of both stages unless ``cell_epsilon`` is given for stage 1.
        cell_epsilon: stage-1 floor ``eps_1`` (default ``config.epsilon``).
    """

    def __init__(
        self,
        space: PerturbationSpace,
        partition: CellPartition,
        config: ProposalConfig | None = None,
        *,
        cell_epsilon: float | None = None,
    ) -> None:
        if partition.members.numel() != space.num_candidates:
            raise ValueError(
                f"the partition covers {partition.members.numel()} candidates, the space holds {space.num_candidates}"
            )
        self.space = space
        self.partition = partition
        self.config = config if config is not None else ProposalConfig()
        check_two_stage_config(self.config)
        self.cell_config = (
            self.config if cell_epsilon is None else ProposalConfig(
                epsilon=cell_epsilon, kappa=self.config.kappa, beta=self.config.beta,
                gate_threshold=self.config.gate_threshold, guard_threshold=self.config.guard_threshold)
        )
        natural = space.natural_probs()
        self.members = partition.members
        self.member_natural = natural[self.members]  # [M, S]
        self.cell_natural = self.member_natural.sum(1)  # P(c)
        self.within_natural = self.member_natural / self.cell_natural[:, None]  # P(s | c)
        self.representatives = partition.representatives_for(space.candidates)

    def scorers(self, model: torch.nn.Module) -> tuple[CandidateScorer, CandidateScorer]:
        """Stage-1 scorer over the representatives and stage-2 scorer over all candidates."""
        return CandidateScorer(model, self.representatives), CandidateScorer(model, self.space.candidates)

    def q_cells(self, rep_scores: torch.Tensor, *, episode_log_weight: torch.Tensor | None = None) -> torch.Tensor:
        """Stage-1 ``q_1`` over cells from representative scores ``[N, M]``."""
        return self.cell_config.proposal(rep_scores, natural=self.cell_natural, episode_log_weight=episode_log_weight)

    def q_within(self, cell_scores: torch.Tensor, cell: torch.Tensor, *,
                 gate_open: torch.Tensor | None = None,
                 episode_log_weight: torch.Tensor | None = None) -> torch.Tensor:
        """Stage-2 ``q_2(. | c)`` over the chosen cells' members from their scores ``[N, S]``."""
        natural = self.within_natural[cell]  # [N, S], rows sum to 1
        q = mixture_proposal(cell_scores, epsilon=self.config.epsilon, kappa=self.config.kappa,
                             beta=self.config.beta, natural=natural)
        use_natural = torch.zeros(q.shape[0], dtype=torch.bool)
        if gate_open is not None:
            use_natural |= ~gate_open
        if episode_log_weight is not None:
            use_natural |= guard_active(episode_log_weight.to(torch.float64), self.config.guard_threshold)
        return torch.where(use_natural[:, None], natural, q)

    def draw(
        self,
        rep_scorer: CandidateScorer,
        full_scorer: CandidateScorer,
        states: torch.Tensor,
        *,
        episode_log_weight: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> TwoStageDraw:
        """Two-stage draw for every state ``[N, D_s]``.

        Args:
            rep_scorer: scorer over the representatives (from :meth:`scorers`).
            full_scorer: scorer over all candidates; only the chosen cells are evaluated.
            states: criticality states, ``[N, D_s]``.
            episode_log_weight: running ``log W`` per row (guard), ``[N]``.
            generator: seeded generator.

        Returns:
            A :class:`TwoStageDraw`.
        """
        rep_scores = rep_scorer(states)  # [N, M]
        q1 = self.q_cells(rep_scores.double(), episode_log_weight=episode_log_weight)
        cell = inverse_cdf_sample(q1.cumsum(-1), generator=generator).squeeze(-1)
        member_index = self.members[cell]  # [N, S]
        cell_scores = full_scorer.subset(states, member_index)  # [N, S]
        gate_open = None
        if self.config.gate_threshold is not None:
            gate_open = rep_scores.amax(-1) > self.config.gate_threshold
        q2 = self.q_within(cell_scores.double(), cell, gate_open=gate_open, episode_log_weight=episode_log_weight)
        slot = inverse_cdf_sample(q2.cumsum(-1), generator=generator)  # [N, 1]
        index = member_index.gather(1, slot).squeeze(-1)
        log_q = q1.gather(1, cell[:, None]).squeeze(-1).log() + q2.gather(1, slot).squeeze(-1).log()
        log_p = self.space.natural_probs()[index].log()
        return TwoStageDraw(
            index=index,
            cell=cell,
            log_step_weight=log_p - log_q,  # log w = log P(s) - log q1(c) - log q2(s|c)
            log_q=log_q,
            criticality=cell_scores.gather(1, slot).squeeze(-1),
            max_criticality_stage1=rep_scores.amax(-1),
            max_criticality_cell=cell_scores.amax(-1),
        )

    def full_q(self, rep_scores: torch.Tensor, all_scores: torch.Tensor) -> torch.Tensor:
        """The implied proposal over all ``K`` candidates, ``q(s) = q_1(c(s)) q_2(s | c(s))``.

        For checks and analysis (it needs every candidate's score).

        Args:
            rep_scores: ``[N, M]`` representative scores.
            all_scores: ``[N, K]`` scores of all candidates.

        Returns:
            ``[N, K]`` float64, rows summing to 1.
        """
        q1 = self.q_cells(rep_scores.double())  # [N, M]
        rows = all_scores.shape[0]
        cells = torch.arange(self.partition.num_cells).expand(rows, -1).reshape(-1)
        member_scores = all_scores.double()[:, self.members].reshape(-1, self.partition.cell_size)
        gate_open = None
        if self.config.gate_threshold is not None:
            gate_open = (rep_scores.amax(-1) > self.config.gate_threshold).repeat_interleave(self.partition.num_cells)
        q2 = self.q_within(member_scores, cells, gate_open=gate_open).reshape(rows, self.partition.num_cells, -1)
        joint = q1[:, :, None] * q2  # [N, M, S]
        out = torch.empty(rows, self.space.num_candidates, dtype=torch.float64)
        out[:, self.members.reshape(-1)] = joint.reshape(rows, -1)
        return out
