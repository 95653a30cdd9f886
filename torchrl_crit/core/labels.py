"""Training labels for criticality models, from rollout records.

Three rules of METHOD.md (Stage 1):

- **episode outcome** (per-step RL): every step of an episode gets the episode's outcome;
- **last-k** (Go2): in a failed episode only the final ``k = 4`` steps are positive, all other
  steps negative; negatives are downsampled (1:100); a failed episode that ended before the
  full length is first truncated to the frame where the robot actually stopped;
- **initial state** (IL/VLA): the initial state ``s0`` is paired with the outcome.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

__all__ = [
    "LabeledSteps",
    "episode_failed",
    "LastKLabeling",
    "label_episode_outcome",
    "label_initial_states",
    "label_last_k",
    "right_pad",
]


class LabeledSteps(NamedTuple):
    """Kept step indices (into the rollout's step arrays) and their 0/1 labels."""

    step_index: torch.Tensor
    label: torch.Tensor


def _check_episode_arrays(episode_index: torch.Tensor, failed: torch.Tensor) -> None:
    if episode_index.ndim != 1 or failed.ndim != 1:
        raise ValueError("episode_index must be [N] (one per step) and failed [E] (one per episode)")
    if episode_index.numel() and (episode_index.min() < 0 or episode_index.max() >= failed.numel()):
        raise ValueError(
            f"episode_index must lie in [0, {failed.numel()}) to index `failed`; got range "
            f"[{int(episode_index.min())}, {int(episode_index.max())}]"
        )


def episode_failed(episode_index: torch.Tensor, terminated: torch.Tensor, num_episodes: int | None = None
                   ) -> torch.Tensor:
    """Whether each episode failed: ``f_e = 1[any step t of episode e is terminated]``.

    Args:
        episode_index: episode id of every step, ``[N]`` (ids in ``[0, E)``).
        terminated: the per-step failure flag (``("next", "terminated")``), ``[N]`` or ``[N, 1]``.
        num_episodes: ``E`` (default: the largest id + 1).

    Returns:
        ``[E]`` bool.

    Examples:
        >>> episode_failed(torch.tensor([0, 0, 1, 1, 2]), torch.tensor([0, 1, 0, 0, 1]).bool())
        tensor([ True, False,  True])
    """
    episode_index = episode_index.reshape(-1).long()
    terminated = terminated.reshape(-1)
    if terminated.numel() != episode_index.numel():
        raise ValueError(f"terminated has {terminated.numel()} steps but episode_index {episode_index.numel()}; "
                         "pass one flag per step")
    if num_episodes is None:
        num_episodes = int(episode_index.max()) + 1 if episode_index.numel() else 0
    return torch.zeros(num_episodes).index_add_(0, episode_index, terminated.float()) > 0


def label_episode_outcome(episode_index: torch.Tensor, failed: torch.Tensor) -> torch.Tensor:
    """Per-step labels equal to the outcome of the step's episode: ``y_t = 1_f(episode)``.

    Args:
        episode_index: episode id of every step, shape ``[N]``.
        failed: outcome per episode (1 failure, 0 success), shape ``[E]``.

    Returns:
        Labels ``[N]`` (float32).
    """
    _check_episode_arrays(episode_index, failed)
    return failed.float()[episode_index.long()]


@dataclass
class LastKLabeling:
    """The Go2 labeling rule; defaults are the paper's.

    Args:
        last_k: final steps of a failed episode labelled positive (4).
        negative_keep: share of negative steps kept (1:100 downsampling -> 0.01).
        full_length: episode length of a completed run (40 policy steps); failed episodes
            shorter than this are truncated at their stop frame before the last-k rule.
        seed: seed of the negative downsampling.
    """

    last_k: int = 4
    negative_keep: float = 0.01
    full_length: int | None = 40
    seed: int = 0

    def __post_init__(self) -> None:
        if self.last_k < 1:
            raise ValueError(f"last_k must be >= 1, got {self.last_k}")
        if not 0.0 < self.negative_keep <= 1.0:
            raise ValueError(f"negative_keep must lie in (0, 1], got {self.negative_keep}")

    def __call__(
        self,
        episode_index: torch.Tensor,
        step_in_episode: torch.Tensor,
        failed: torch.Tensor,
        *,
        stop_step: torch.Tensor | None = None,
    ) -> LabeledSteps:
        """Apply the rule; see :func:`label_last_k`."""
        return label_last_k(
            episode_index, step_in_episode, failed, stop_step=stop_step, last_k=self.last_k,
            negative_keep=self.negative_keep, full_length=self.full_length,
            generator=torch.Generator().manual_seed(self.seed),
        )


def label_last_k(
    episode_index: torch.Tensor,
    step_in_episode: torch.Tensor,
    failed: torch.Tensor,
    *,
    stop_step: torch.Tensor | None = None,
    last_k: int = 4,
    negative_keep: float = 0.01,
    full_length: int | None = 40,
    generator: torch.Generator | None = None,
) -> LabeledSteps:
    """Last-k-positive labels with negative downsampling and early-failure truncation.

    For an episode of length ``T`` (after truncation to ``T' = stop + 1`` when it failed with
    ``T < full_length``): step ``t`` is positive iff the episode failed and ``t >= T' - k``;
    steps ``t >= T'`` are dropped; each negative is kept with probability ``negative_keep``.

    Args:
        episode_index: episode id of every step, shape ``[N]``.
        step_in_episode: time index of every step within its episode, shape ``[N]``.
        failed: outcome per episode, shape ``[E]``.
        stop_step: per episode, the step at which the robot actually stopped (used only for
            failed episodes shorter than ``full_length``); ``None``: the last recorded step.
        last_k: number of final steps labelled positive.
        negative_keep: probability of keeping each negative step.
        full_length: full episode length, or ``None`` to never truncate.
        generator: seeded generator of the downsampling.

    Returns:
        :class:`LabeledSteps`: kept step indices (sorted) and labels (float32).

    Examples:
        >>> ep = torch.tensor([0] * 6 + [1] * 3)
        >>> t = torch.tensor([0, 1, 2, 3, 4, 5, 0, 1, 2])
        >>> out = label_last_k(ep, t, torch.tensor([1, 0]), last_k=2, negative_keep=1.0)
        >>> out.label.tolist()
        [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    """
    _check_episode_arrays(episode_index, failed)
    if step_in_episode.shape != episode_index.shape:
        raise ValueError("step_in_episode must have one entry per step, like episode_index")
    episode_index = episode_index.long()
    step_in_episode = step_in_episode.long()
    num_episodes = failed.numel()
    length = torch.zeros(num_episodes, dtype=torch.long).scatter_reduce_(
        0, episode_index, step_in_episode + 1, reduce="amax", include_self=True
    )
    failed_b = failed.bool()
    effective_length = length.clone()
    if stop_step is not None and full_length is not None:
        if stop_step.shape != failed.shape:
            raise ValueError("stop_step must have one entry per episode, like failed")
        early = failed_b & (length < full_length)
        effective_length = torch.where(
            early, torch.minimum(stop_step.long() + 1, length), length
        )
    step_length = effective_length[episode_index]
    inside = step_in_episode < step_length
    positive = failed_b[episode_index] & (step_in_episode >= step_length - last_k) & inside
    negative = inside & ~positive
    keep_draw = torch.rand(episode_index.shape, generator=generator) < negative_keep
    keep = positive | (negative & keep_draw)
    step_index = torch.nonzero(keep).squeeze(-1)
    return LabeledSteps(step_index, positive[step_index].float())


def right_pad(states: torch.Tensor, dim: int) -> torch.Tensor:
    """Right-pad the last dim of ``states`` with zeros to ``dim`` features (LIBERO: 92).

    Raises:
        ValueError: if ``states`` already has more than ``dim`` features.
    """
    if states.shape[-1] > dim:
        raise ValueError(
            f"states have {states.shape[-1]} features, more than the padded dimension {dim}: "
            "raise the global dimension or select fewer features"
        )
    return torch.nn.functional.pad(states, (0, dim - states.shape[-1]))


def label_initial_states(
    initial_states: torch.Tensor, failed: torch.Tensor, *, pad_to: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pair initial states ``s0`` with episode outcomes (IL/VLA rule).

    Args:
        initial_states: ``[E, D]`` initial state per episode.
        failed: ``[E]`` outcomes (1 failure).
        pad_to: right-pad states to this many features.

    Returns:
        ``(inputs [E, D'], labels [E])`` as float32.
    """
    if initial_states.ndim != 2 or failed.shape != initial_states.shape[:1]:
        raise ValueError(
            f"initial_states must be [E, D] and failed [E]; got {tuple(initial_states.shape)} "
            f"and {tuple(failed.shape)}"
        )
    inputs = initial_states.float()
    if pad_to is not None:
        inputs = right_pad(inputs, pad_to)
    return inputs, failed.float()
