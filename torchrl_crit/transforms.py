r"""TorchRL transforms: choose a perturbation by criticality every step, and apply it.

Two transforms split the work so that batched and multi-process envs work unchanged:

- :class:`CriticalPerturbation` (outside, may wrap a ``SerialEnv``/``ParallelEnv``): at reset and
  after every step it scores all candidates for the *new* state in one batched call, draws the
  perturbation for the coming step from the epsilon-mixture proposal ``q`` (or from ``P`` in
  ``"uniform"`` mode) and writes, as observations of that state: the perturbation, its index, its
  criticality, the max criticality over candidates (for routing), the log step weight
  :math:`\log w_t = \log P(s_t) - \log q_t(s_t)` and the running
  :math:`\log W_t = \sum_{\tau \le t} \log w_\tau`. No draw is made for a terminal state, so the
  last transition's ``("next", "episode_log_weight")`` is the episode's :math:`\log W`.
- :class:`ApplyPerturbation` (inside each sub-env): reads the perturbation from the step's input
  (it declares it in the env's state spec, so ``ParallelEnv`` ships it to the workers) and hands it
  to a :class:`~torchrl_crit.appliers.PerturbationApplier` right before the physics step.

Because the draw for ``s_t`` is made when ``s_t`` is observed, the max criticality of the current
state is in the tensordict before the policy acts, which is what
:class:`~torchrl_crit.modules.RoutedPolicy` needs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_crit.appliers import PerturbationApplier
from torchrl_crit.core import keys
from torchrl_crit.core.criticality.scoring import CandidateScorer
from torchrl_crit.core.proposal import (
    ProposalConfig,
    draw_uniform_natural,
    inverse_cdf_sample,
    sample_proposal,
)
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.two_stage import CellPartition, TwoStageProposal

__all__ = ["ApplyPerturbation", "CriticalPerturbation"]

_UNIFORM = ProposalConfig.uniform()

#: Order of :class:`CriticalPerturbation`'s ``out_keys``.
DEFAULT_OUT_KEYS = (
    keys.PERTURBATION,
    keys.PERTURBATION_INDEX,
    keys.CRITICALITY,
    keys.MAX_CRITICALITY,
    keys.LOG_STEP_WEIGHT,
    keys.EPISODE_LOG_WEIGHT,
)


class ApplyPerturbation(Transform):
    """Apply the perturbation found in the step's input through a domain applier.

    Declares ``in_key`` (default ``"perturbation"``) in the env's state spec with the space's
    bounds; at reset it clears the applier and writes a zero perturbation.

    Args:
        applier: a :class:`~torchrl_crit.appliers.PerturbationApplier`.
        space: the perturbation space (for the spec's shape and bounds).
        in_key: where the perturbation is read.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_crit import PerturbationSpace
        >>> from torchrl_crit.appliers import MujocoBodyForce
        >>> env = TransformedEnv(GymEnv("Hopper-v5"),
        ...     ApplyPerturbation(MujocoBodyForce("torso", scale=20.0), PerturbationSpace.grid(3, dims=3)))
        >>> env.full_state_spec["perturbation"].shape
        torch.Size([3])
    """

    def __init__(self, applier: PerturbationApplier, space: PerturbationSpace, *, in_key: str | None = None) -> None:
        if not isinstance(applier, PerturbationApplier):
            raise TypeError("applier must implement apply(env, tensordict, perturbation) and clear(env)")
        self.in_key = in_key if in_key is not None else keys.PERTURBATION
        super().__init__(in_keys=[], out_keys=[])
        self.applier = applier
        self.space = space

    def _base_env(self):
        parent = self.parent
        if parent is None:
            raise RuntimeError("ApplyPerturbation must sit in a TransformedEnv to reach the simulator")
        return parent.base_env

    def _spec(self, batch_shape: torch.Size) -> Bounded:
        shape = (*batch_shape, self.space.dim)
        return Bounded(low=self.space.low.expand(shape), high=self.space.high.expand(shape), shape=shape,
                       dtype=torch.float32)

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        """Add the perturbation to ``full_state_spec`` (an input the policy does not produce)."""
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        state_spec[self.in_key] = self._spec(input_spec.shape)
        input_spec["full_state_spec"] = state_spec
        return input_spec

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        perturbation = tensordict.get(self.in_key, None)
        if perturbation is None:
            perturbation = torch.zeros((*tensordict.batch_size, self.space.dim))
        return self.applier.apply(self._base_env(), tensordict, perturbation)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.applier.clear(self._base_env())
        if self.in_key not in tensordict_reset.keys():
            tensordict_reset.set(self.in_key, torch.zeros((*tensordict_reset.batch_size, self.space.dim)))
        return tensordict_reset


class CriticalPerturbation(Transform):
    r"""Draw each step's perturbation by criticality; record the importance weights.

    .. math::

        q_t = (1 - \epsilon)\, \kappa(C(s_t, \cdot)) / \textstyle\sum \kappa + \epsilon P,
        \qquad \log W_t = \log W_{t-1} + \log P(i_t) - \log q_t(i_t)

    Args:
        space: the candidate set and its natural distribution ``P``.
        criticality: a :class:`~torchrl_crit.CandidateScorer`, or a criticality network on
            ``[state, perturbation]`` (a factored scorer over ``space`` is built from it), or
            ``None`` in uniform mode (draws from ``P`` without scoring; criticality outputs 0).
        proposal: proposal settings (default: the Go2 setting ``kappa = C``, eps 0.01).
        mode: ``"guided"`` (draw from ``q``) or ``"uniform"`` (draw from ``P``, all weights 1);
            switch later with :attr:`mode` without rebuilding the env.
        in_keys: observation entries concatenated into the criticality state
            (default ``["observation"]``).
        out_keys: the six entries written, in the order of ``DEFAULT_OUT_KEYS``.
        state_fn: optional map from the concatenated observation to the criticality state.
        seed: seed of the transform's own generator; ``None`` uses torch's global RNG (seed it,
            or give each collector worker its own seed).
        partition: draw with the two-stage proposal over these cells instead of scoring every
            candidate (:class:`~torchrl_crit.core.two_stage.TwoStageProposal`); the weights stay
            exact. ``max_criticality`` is then the larger of the stage-1 maximum over cell
            representatives and the maximum over the chosen cell: a lower bound of the true max.
        cell_epsilon: stage-1 floor of the two-stage proposal (default: ``proposal.epsilon``).

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv, Compose
        >>> from torchrl_crit import PerturbationSpace, CriticalityMLP
        >>> from torchrl_crit.appliers import MujocoBodyForce
        >>> space = PerturbationSpace.grid(5, dims=3)
        >>> env = TransformedEnv(GymEnv("Hopper-v5"), Compose(
        ...     ApplyPerturbation(MujocoBodyForce("torso", scale=20.0), space),
        ...     CriticalPerturbation(space, CriticalityMLP(11 + 3, (32,)), seed=0)))
        >>> td = env.rollout(3)
        >>> td["next", "episode_log_weight"].shape
        torch.Size([3])
    """

    def __init__(
        self,
        space: PerturbationSpace,
        criticality: CandidateScorer | nn.Module | None,
        *,
        proposal: ProposalConfig | None = None,
        mode: Literal["guided", "uniform"] = "guided",
        in_keys: Sequence[str] | None = None,
        out_keys: Sequence[str] | None = None,
        state_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
        seed: int | None = None,
        partition: CellPartition | None = None,
        cell_epsilon: float | None = None,
    ) -> None:
        in_keys = list(in_keys) if in_keys is not None else ["observation"]
        out_keys = list(out_keys) if out_keys is not None else list(DEFAULT_OUT_KEYS)
        if len(out_keys) != len(DEFAULT_OUT_KEYS):
            raise ValueError(f"out_keys must list {len(DEFAULT_OUT_KEYS)} entries in the order {DEFAULT_OUT_KEYS}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.space = space
        if criticality is None and mode != "uniform":
            raise ValueError("criticality=None draws from P only: pass mode='uniform', or a criticality model")
        if criticality is not None and not isinstance(criticality, CandidateScorer):
            criticality = CandidateScorer(criticality, space.candidates)
        if criticality is not None and criticality.num_candidates != space.num_candidates:
            raise ValueError(
                f"the scorer holds {criticality.num_candidates} candidates, the space {space.num_candidates}"
            )
        self.scorer = criticality
        self.proposal = proposal if proposal is not None else ProposalConfig.go2()
        self.mode = mode
        self.state_fn = state_fn
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None
        self._natural = space.natural  # None = uniform (skips per-step validation of P)
        self._natural_cdf = space.natural_probs().cumsum(0)  # for draws without a model
        self.partition = partition
        self.cell_epsilon = cell_epsilon
        self._two_stage: dict[str, TwoStageProposal] = {}
        self.rep_scorer = (
            CandidateScorer(self.scorer.model, partition.representatives_for(space.candidates))
            if partition is not None and self.scorer is not None else None
        )
        #: wall time spent scoring and drawing (seconds), for evaluators that report it.
        self.draw_seconds = 0.0

    @property
    def mode(self) -> str:
        """``"guided"`` or ``"uniform"``; assignable at any time."""
        return self._mode

    @mode.setter
    def mode(self, value: str) -> None:
        if value not in ("guided", "uniform"):
            raise ValueError(f"mode must be 'guided' or 'uniform', got {value!r}")
        if value == "guided" and getattr(self, "scorer", True) is None:
            raise ValueError("this transform has no criticality model (criticality=None): it can only draw from P")
        self._mode = value

    def manual_seed(self, seed: int) -> None:
        """Re-seed the transform's generator."""
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def active_proposal(self) -> ProposalConfig:
        """The proposal in use: :attr:`proposal` in guided mode, ``eps = 1`` in uniform mode."""
        return self.proposal if self._mode == "guided" else _UNIFORM

    # -- the draw -------------------------------------------------------------------------
    def _state(self, tensordict: TensorDictBase) -> torch.Tensor:
        parts = [tensordict.get(key).reshape(*tensordict.batch_size, -1) for key in self.in_keys]
        state = (parts[0] if len(parts) == 1 else torch.cat(parts, -1)).to(torch.float32)
        return self.state_fn(state) if self.state_fn is not None else state

    def draw(self, tensordict: TensorDictBase, episode_log_weight: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Score all candidates for ``tensordict``'s state and draw one per env.

        Args:
            tensordict: holds the ``in_keys`` observations, batch shape ``[*B]``.
            episode_log_weight: ``log W`` before this draw, ``[*B]`` (default zeros).

        Returns:
            The six outputs keyed by ``out_keys``, each of batch shape ``[*B]``.
        """
        start = time.perf_counter()
        try:
            return self._draw(tensordict, episode_log_weight)
        finally:
            self.draw_seconds += time.perf_counter() - start

    def _draw(self, tensordict: TensorDictBase, episode_log_weight: torch.Tensor | None) -> dict[str, torch.Tensor]:
        batch = tensordict.batch_size
        if self.scorer is None:  # no model: draw from P, record no criticality (nothing to score)
            return self._draw_natural(batch, episode_log_weight)
        state = self._state(tensordict).reshape(-1, self.scorer.state_dim)
        prior = (
            torch.zeros(state.shape[0], dtype=torch.float64)
            if episode_log_weight is None
            else episode_log_weight.reshape(-1).to(torch.float64)
        )
        if self.partition is not None:
            return self._draw_two_stage(batch, state, prior)
        scores32 = self.scorer(state)  # [N, K]
        if self._natural is None:  # uniform P: the fused draw (same q and weights, fewer ops)
            sample = draw_uniform_natural(scores32, self.active_proposal, episode_log_weight=prior,
                                          generator=self.generator)
        else:
            q = self.active_proposal.proposal(scores32.to(torch.float64), natural=self._natural,
                                              episode_log_weight=prior)
            sample = sample_proposal(q, natural=self._natural, generator=self.generator)
        index = sample.index
        values = (
            self.space.candidates[index],
            index,
            scores32.gather(-1, index[:, None]).squeeze(-1),
            scores32.amax(-1),
            sample.log_step_weight,
            prior + sample.log_step_weight,
        )
        return self._pack(batch, values)

    def _draw_natural(self, batch: torch.Size, episode_log_weight: torch.Tensor | None) -> dict[str, torch.Tensor]:
        rows = batch.numel()
        prior = (torch.zeros(rows, dtype=torch.float64) if episode_log_weight is None
                 else episode_log_weight.reshape(-1).to(torch.float64))
        index = inverse_cdf_sample(self._natural_cdf.expand(rows, -1), generator=self.generator).squeeze(-1)  # i ~ P
        zeros = torch.zeros(rows)
        values = (self.space.candidates[index], index, zeros, zeros, torch.zeros(rows, dtype=torch.float64), prior)
        return self._pack(batch, values)

    def _two_stage_proposal(self) -> TwoStageProposal:
        if self._mode not in self._two_stage:
            config = self.active_proposal
            cell_eps = self.cell_epsilon if self._mode == "guided" else None
            self._two_stage[self._mode] = TwoStageProposal(self.space, self.partition, config, cell_epsilon=cell_eps)
        return self._two_stage[self._mode]

    def _draw_two_stage(self, batch: torch.Size, state: torch.Tensor, prior: torch.Tensor) -> dict[str, torch.Tensor]:
        out = self._two_stage_proposal().draw(
            self.rep_scorer, self.scorer, state, episode_log_weight=prior, generator=self.generator
        )
        values = (
            self.space.candidates[out.index],
            out.index,
            out.criticality,
            torch.maximum(out.max_criticality_stage1, out.max_criticality_cell),
            out.log_step_weight,
            prior + out.log_step_weight,
        )
        return self._pack(batch, values)

    def _pack(self, batch: torch.Size, values: tuple) -> dict[str, torch.Tensor]:
        return {
            key: value.reshape(batch + value.shape[1:])
            for key, value in zip(self.out_keys, values, strict=True)
        }

    def _null_draw(self, batch: torch.Size, episode_log_weight: torch.Tensor) -> dict[str, torch.Tensor]:
        values = (
            torch.zeros(*batch, self.space.dim),
            torch.full(batch, -1, dtype=torch.long),
            torch.zeros(batch),
            torch.zeros(batch),
            torch.zeros(batch, dtype=torch.float64),
            episode_log_weight.reshape(batch).to(torch.float64),
        )
        return dict(zip(self.out_keys, values, strict=True))

    @staticmethod
    def _where(mask: torch.Tensor, a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {}
        for key, value in a.items():
            m = mask.reshape(mask.shape + (1,) * (value.ndim - mask.ndim))
            out[key] = torch.where(m, value, b[key])
        return out

    # -- TorchRL hooks --------------------------------------------------------------------
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        prior = next_tensordict.get(self.out_keys[5], None)
        next_tensordict.update(self.draw(next_tensordict, prior))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Draw for ``tensordict`` outside an env (TorchRL's no-env usage)."""
        return self._call(tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = next_tensordict.batch_size
        prior = tensordict.get(self.out_keys[5], None)
        if prior is None:
            prior = torch.zeros(batch, dtype=torch.float64)
        drawn = self.draw(next_tensordict, prior)
        done = next_tensordict.get("done", None)
        if done is not None and done.any():
            done = done.reshape(batch)
            drawn = self._where(~done, drawn, self._null_draw(batch, prior))
        next_tensordict.update(drawn)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        drawn = self.draw(tensordict_reset, torch.zeros(batch, dtype=torch.float64))
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is not None and all(k in tensordict.keys() for k in self.out_keys):
            previous = {k: tensordict.get(k) for k in self.out_keys}
            drawn = self._where(reset.reshape(batch), drawn, previous)
        tensordict_reset.update(drawn)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the six entries (perturbation, index, criticality, max, log w, log W)."""
        batch = observation_spec.shape
        device = observation_spec.device
        shape = (*batch, self.space.dim)
        specs = (
            Bounded(low=self.space.low.expand(shape), high=self.space.high.expand(shape), shape=shape,
                    dtype=torch.float32, device=device),
            Unbounded(shape=batch, dtype=torch.long, device=device),
            Bounded(low=0.0, high=1.0, shape=batch, dtype=torch.float32, device=device),
            Bounded(low=0.0, high=1.0, shape=batch, dtype=torch.float32, device=device),
            Unbounded(shape=batch, dtype=torch.float64, device=device),
            Unbounded(shape=batch, dtype=torch.float64, device=device),
        )
        for key, spec in zip(self.out_keys, specs, strict=True):
            observation_spec[key] = spec
        return observation_spec
