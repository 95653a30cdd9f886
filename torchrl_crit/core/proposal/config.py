r"""The proposal's settings as one validated dataclass (:class:`ProposalConfig`), with the paper's presets."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from torchrl_crit.core.proposal.mixture import (
    KAPPAS,
    _check_beta,
    _check_defensive,
    _check_epsilon,
    _check_excess_ratio,
    guard_active,
    mixture_proposal,
    validate_natural,
)

__all__ = ["ProposalConfig"]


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
        (``studies/is_efficiency/is_efficiency.py``); no guard (see ``guard_threshold``).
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
