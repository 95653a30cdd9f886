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
  to a :class:`~torchrl_crit.envs.appliers.PerturbationApplier` right before the physics step.

Because the draw for ``s_t`` is made when ``s_t`` is observed, the max criticality of the current
state is in the tensordict before the policy acts, which is what
:class:`~torchrl_crit.modules.RoutedPolicy` needs.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_crit.core import keys
from torchrl_crit.core.criticality.scoring import CandidateScorer
from torchrl_crit.core.deviation import draw_deviation_slots
from torchrl_crit.core.draw import PerturbationDraw, PerturbationSampler
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.two_stage import CellPartition
from torchrl_crit.envs.appliers import PerturbationApplier

__all__ = ["ApplyPerturbation", "CriticalPerturbation"]

_UNIFORM = ProposalConfig.uniform()

class ApplyPerturbation(Transform):
    """Apply the perturbation found in the step's input through a domain applier.

    Declares ``in_key`` (default ``"perturbation"``) with the space's bounds the way TorchRL's
    ``TensorDictPrimer`` declares its entries: in the state spec (an input of every step, which
    ``ParallelEnv`` ships to its workers) and in the observation spec (carried into ``"next"`` at
    every step, so it is there at every step of a rollout without an outer transform). At reset it
    clears the applier and writes a zero perturbation; a step without a new value keeps the last
    one. An outer :class:`CriticalPerturbation` overwrites it with each step's draw.

    Args:
        applier: a :class:`~torchrl_crit.envs.appliers.PerturbationApplier`.
        space: the perturbation space (for the spec's shape and bounds).
        in_key: where the perturbation is read.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> from torchrl_crit import PerturbationSpace
        >>> from torchrl_crit.envs.appliers import MujocoBodyForce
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

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the perturbation to the observation spec (carried from step to step, as a primer)."""
        observation_spec[self.in_key] = self._spec(observation_spec.shape)
        return observation_spec

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.in_key not in next_tensordict.keys(True):  # carry the step's perturbation into "next"
            perturbation = tensordict.get(self.in_key, None)
            if perturbation is None:
                perturbation = torch.zeros((*next_tensordict.batch_size, self.space.dim))
            next_tensordict.set(self.in_key, perturbation.clone())
        return next_tensordict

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

    The draw itself is :class:`~torchrl_crit.core.draw.PerturbationSampler`'s; this transform
    reads the state, writes the eight entries of :class:`_AcceptedKeys` and declares their specs.

    With ``proposal.deviation_steps = H`` (the one-deviation proposal, :mod:`torchrl_crit.core.deviation`)
    each episode draws a slot ``s`` uniformly in ``0 .. H - 1`` at reset, draws from ``q`` at its
    ``s``-th draw and from ``P`` at the others (all scored), and ``log W`` is the mixture's:
    :math:`W^{-1} = 1 + \frac1H \sum_{t < \min(T, H)} (q_t(i_t) / P(i_t) - 1)`.

    Args:
        space: the candidate set and its natural distribution ``P``.
        criticality: a :class:`~torchrl_crit.CandidateScorer`, or a criticality network on
            ``[state, perturbation]`` (a factored scorer over ``space`` is built from it), or
            ``None`` in uniform mode (draws from ``P`` without scoring; criticality outputs NaN).
        proposal: proposal settings (default: ``ProposalConfig()``, the Go2 setting).
        mode: ``"guided"`` (draw from ``q``) or ``"uniform"`` (draw from ``P``, all weights 1);
            switch later with :attr:`mode` without rebuilding the env.
        in_keys: observation entries concatenated into the criticality state
            (default ``["observation"]``).
        out_keys: the entries written, by name (fields of :class:`_AcceptedKeys`, e.g.
            ``{"episode_log_weight": "log_W"}``); later with :meth:`set_keys`.
        state_fn: optional map from the concatenated observation to the criticality state.
        seed: seed of the transform's own generator; ``None`` uses torch's global RNG (seed it,
            or give each collector worker its own seed).
        partition: draw with the two-stage proposal over these cells instead of scoring every
            candidate (:class:`~torchrl_crit.core.two_stage.TwoStageProposal`); the weights stay
            exact. ``max_criticality`` is then the larger of the stage-1 maximum over cell
            representatives and the maximum over the chosen cell: a lower bound of the true max.
        cell_epsilon: stage-1 floor of the two-stage proposal (default: ``proposal.epsilon``).
        score_uniform: in uniform mode, score the candidates anyway so that ``criticality`` and
            ``max_criticality`` are recorded (a :class:`~torchrl_crit.RoutedPolicy` reads the
            latter). Off by default: a Monte Carlo run of a policy that does not route pays nothing
            for the model and the entries hold NaN. The draw uses the same random numbers either
            way (shared seeds give the same perturbations).

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv, Compose
        >>> from torchrl_crit import PerturbationSpace, CriticalityMLP
        >>> from torchrl_crit.envs.appliers import MujocoBodyForce
        >>> space = PerturbationSpace.grid(5, dims=3)
        >>> env = TransformedEnv(GymEnv("Hopper-v5"), Compose(
        ...     ApplyPerturbation(MujocoBodyForce("torso", scale=20.0), space),
        ...     CriticalPerturbation(space, CriticalityMLP(11 + 3, (32,)), seed=0)))
        >>> td = env.rollout(3)
        >>> td["next", "episode_log_weight"].shape
        torch.Size([3])
    """

    @dataclasses.dataclass
    class _AcceptedKeys:
        """Entries the transform writes; change them with ``transform.set_keys(...)``.

        Attributes:
            perturbation: the drawn perturbation. Defaults to ``"perturbation"``.
            perturbation_index: its index in the candidate set. Defaults to ``"perturbation_index"``.
            criticality: its criticality. Defaults to ``"criticality"``.
            max_criticality: the max over candidates (read by routing). Defaults to ``"max_criticality"``.
            log_step_weight: ``log w_t``. Defaults to ``"log_step_weight"``.
            episode_log_weight: the running ``log W_t``. Defaults to ``"episode_log_weight"``.
            draw_step: the draw's index ``t`` in its episode. Defaults to ``"draw_step"``.
            deviation_step: the episode's deviation slot under a one-deviation proposal (``-1``:
                none). Defaults to ``"deviation_step"``.
        """

        perturbation: NestedKey = keys.PERTURBATION
        perturbation_index: NestedKey = keys.PERTURBATION_INDEX
        criticality: NestedKey = keys.CRITICALITY
        max_criticality: NestedKey = keys.MAX_CRITICALITY
        log_step_weight: NestedKey = keys.LOG_STEP_WEIGHT
        episode_log_weight: NestedKey = keys.EPISODE_LOG_WEIGHT
        draw_step: NestedKey = keys.DRAW_STEP
        deviation_step: NestedKey = keys.DEVIATION_STEP

    def __init__(
        self,
        space: PerturbationSpace,
        criticality: CandidateScorer | nn.Module | None,
        *,
        proposal: ProposalConfig | None = None,
        mode: Literal["guided", "uniform"] = "guided",
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Mapping[str, NestedKey] | None = None,
        state_fn: Callable[[torch.Tensor], torch.Tensor] | None = None,
        seed: int | None = None,
        partition: CellPartition | None = None,
        cell_epsilon: float | None = None,
        score_uniform: bool = False,
    ) -> None:
        if out_keys is not None and not isinstance(out_keys, Mapping):
            raise ValueError(f"out_keys must map entry names to keys, e.g. {{'episode_log_weight': 'log_W'}} "
                             f"(names: {[f.name for f in dataclasses.fields(self._AcceptedKeys)]}); got {out_keys!r}")
        self._out = self._AcceptedKeys()
        super().__init__(in_keys=list(in_keys) if in_keys is not None else ["observation"],
                         out_keys=list(dataclasses.astuple(self._out)))
        if out_keys:
            self.set_keys(**out_keys)
        if criticality is None and mode != "uniform":
            raise ValueError("criticality=None draws from P only: pass mode='uniform', or a criticality model")
        self.sampler = PerturbationSampler(space, criticality, partition=partition, cell_epsilon=cell_epsilon)
        self.space = space
        self.proposal = proposal if proposal is not None else ProposalConfig()
        self.mode = mode
        self.state_fn = state_fn
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None
        #: score the candidates in uniform mode too (for a policy that routes on ``max_criticality``).
        self.score_uniform = bool(score_uniform)
        #: wall time spent scoring and drawing (seconds), for evaluators that report it.
        self.draw_seconds = 0.0

    def set_keys(self, **names: NestedKey) -> None:
        """Rename written entries, e.g. ``set_keys(episode_log_weight="log_W")``."""
        fields = {f.name for f in dataclasses.fields(self._AcceptedKeys)}
        unknown = sorted(set(names) - fields)
        if unknown:
            raise ValueError(f"unknown out key names {unknown}; the transform writes {sorted(fields)}")
        self._out = dataclasses.replace(self._out, **names)
        self.out_keys = list(dataclasses.astuple(self._out))

    @property
    def scorer(self) -> CandidateScorer | None:
        """The candidate scorer (``None``: draws from ``P`` only)."""
        return self.sampler.scorer

    @property
    def mode(self) -> str:
        """``"guided"`` or ``"uniform"``; assignable at any time."""
        return self._mode

    @mode.setter
    def mode(self, value: str) -> None:
        if value not in ("guided", "uniform"):
            raise ValueError(f"mode must be 'guided' or 'uniform', got {value!r}")
        if value == "guided" and self.sampler.scorer is None:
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

    def draw(self, tensordict: TensorDictBase, episode_log_weight: torch.Tensor | None = None) -> dict[NestedKey, torch.Tensor]:
        """Score all candidates for ``tensordict``'s state and draw one per env.

        A one-deviation proposal reads the schedule (``draw_step``, ``deviation_step``) from
        ``tensordict``; without it every row is taken as the first draw of an episode whose slot
        is drawn now.

        Args:
            tensordict: holds the ``in_keys`` observations, batch shape ``[*B]``.
            episode_log_weight: ``log W`` before this draw, ``[*B]`` (default zeros).

        Returns:
            The eight outputs keyed by the transform's out keys, each of batch shape ``[*B]``.
        """
        batch = tensordict.batch_size
        schedule = self._schedule(tensordict)
        return self._entries(batch, self._sample(tensordict, episode_log_weight, schedule), schedule)

    def _schedule(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(draw_step, deviation_step)`` held by ``tensordict`` (flat), or a new episode's where it holds none."""
        step = tensordict.get(self._out.draw_step, None)
        slot = tensordict.get(self._out.deviation_step, None)
        if step is None or slot is None:
            return self._new_schedule(tensordict.batch_size.numel())
        return step.reshape(-1).long(), slot.reshape(-1).long()

    def _new_schedule(self, rows: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``(draw_step, deviation_step)`` of ``rows`` new episodes: step 0 and a slot (``-1`` without one)."""
        steps = self.proposal.deviation_steps
        slot = (draw_deviation_slots(rows, steps, generator=self.generator) if steps is not None
                else torch.full((rows,), -1, dtype=torch.long))
        return torch.zeros(rows, dtype=torch.long), slot

    def _sample(self, tensordict: TensorDictBase, episode_log_weight: torch.Tensor | None,
                schedule: tuple[torch.Tensor, torch.Tensor]) -> PerturbationDraw:
        start = time.perf_counter()
        rows = tensordict.batch_size.numel()
        scored = self.sampler.scorer is not None and (self._mode == "guided" or self.score_uniform)
        state = self._state(tensordict).reshape(-1, self.sampler.state_dim) if scored else None
        if self._mode == "uniform":  # i ~ P: the same random numbers with or without scoring
            drawn = self.sampler.draw_natural(state, rows=rows, episode_log_weight=episode_log_weight,
                                              generator=self.generator)
        elif self.active_proposal.deviation_steps is not None:
            drawn = self.sampler.draw_one_deviation(state, self.active_proposal, draw_step=schedule[0],
                                                    deviation_step=schedule[1], episode_log_weight=episode_log_weight,
                                                    generator=self.generator)
        else:
            drawn = self.sampler.draw(state, self.active_proposal, rows=rows, episode_log_weight=episode_log_weight,
                                      generator=self.generator, guided=True)
        self.draw_seconds += time.perf_counter() - start
        return drawn

    def _entries(self, batch: torch.Size, drawn: PerturbationDraw,
                 schedule: tuple[torch.Tensor, torch.Tensor]) -> dict[NestedKey, torch.Tensor]:
        entries = {getattr(self._out, name): value.reshape(batch + value.shape[1:])
                   for name, value in drawn._asdict().items()}
        entries[self._out.draw_step] = schedule[0].reshape(batch)
        entries[self._out.deviation_step] = schedule[1].reshape(batch)
        return entries

    # -- TorchRL hooks --------------------------------------------------------------------
    def _done_key(self) -> NestedKey:
        parent = self.parent
        for key in parent.done_keys if parent is not None else ():
            if (key if isinstance(key, str) else key[-1]) == "done":
                return key
        return "done"

    def _reset_key(self) -> NestedKey:
        parent = self.parent
        return parent.reset_keys[0] if parent is not None and parent.reset_keys else "_reset"

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.update(self.draw(next_tensordict, next_tensordict.get(self._out.episode_log_weight, None)))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Draw for ``tensordict`` outside an env (TorchRL's no-env usage)."""
        return self._call(tensordict)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = next_tensordict.batch_size
        prior = tensordict.get(self._out.episode_log_weight, None)
        if prior is None:
            prior = torch.zeros(batch, dtype=torch.float64, device=next_tensordict.device)
        previous_step, slot = self._schedule(tensordict)
        schedule = (previous_step + 1, slot)  # the new state's draw is t + 1
        drawn = self._sample(next_tensordict, prior, schedule)
        done = next_tensordict.get(self._done_key(), None)
        if done is not None and done.any():  # no draw for a terminal state: log W stays the episode's
            drawn = drawn.where(~done.reshape(-1), self.sampler.null(prior))
        next_tensordict.update(self._entries(batch, drawn, schedule))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        schedule = self._new_schedule(batch.numel())
        drawn = self._sample(tensordict_reset, None, schedule)
        reset = tensordict.get(self._reset_key(), None) if tensordict is not None else None
        if reset is not None and all(key in tensordict.keys(True) for key in self.out_keys):
            # a partial reset: the envs that go on keep the draw (and the schedule) they had
            reset = reset.reshape(-1)
            drawn = drawn.where(reset, PerturbationDraw(
                *(tensordict.get(getattr(self._out, name)).reshape(batch.numel(), *value.shape[1:])
                  for name, value in drawn._asdict().items())))
            schedule = tuple(torch.where(reset, new, tensordict.get(key).reshape(-1).long()) for new, key in
                             zip(schedule, (self._out.draw_step, self._out.deviation_step), strict=True))
        tensordict_reset.update(self._entries(batch, drawn, schedule))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the eight entries (perturbation, index, criticality, max, log w, log W, draw step, slot)."""
        batch = observation_spec.shape
        device = observation_spec.device
        shape = (*batch, self.space.dim)
        unit = {"low": 0.0, "high": 1.0, "shape": batch, "dtype": torch.float32, "device": device}
        specs = {
            "perturbation": Bounded(low=self.space.low.expand(shape), high=self.space.high.expand(shape), shape=shape,
                                    dtype=torch.float32, device=device),
            "perturbation_index": Unbounded(shape=batch, dtype=torch.long, device=device),
            "criticality": Bounded(**unit),
            "max_criticality": Bounded(**unit),
            "log_step_weight": Unbounded(shape=batch, dtype=torch.float64, device=device),
            "episode_log_weight": Unbounded(shape=batch, dtype=torch.float64, device=device),
            "draw_step": Unbounded(shape=batch, dtype=torch.long, device=device),
            "deviation_step": Unbounded(shape=batch, dtype=torch.long, device=device),
        }
        for name, spec in specs.items():
            observation_spec[getattr(self._out, name)] = spec
        return observation_spec
