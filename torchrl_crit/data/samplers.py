r"""A replay-buffer sampler that draws transitions in proportion to their episode's weight.

The paper finetunes offline on the importance-sampled buffer, "sampling transitions with
probability proportional to the episode weight W". With ``log W_e`` stored on every transition of
episode ``e`` (see :func:`assign_episode_log_weight`), transition ``i`` is drawn with

.. math::

    p_i = \frac{W_{e(i)}}{\sum_j W_{e(j)}} = \mathrm{softmax}_i(\log W_{e(i)}),

computed as a softmax so that ``log W`` values thousands apart neither overflow nor underflow.
The cumulative distribution is cached and rebuilt only after writes, so a draw costs a binary
search per sample (``O(B log N)``), like a sum tree, without TorchRL's C++ extension.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers import Sampler

from torchrl_crit.core import keys
from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.core.weights import frame_probabilities

__all__ = ["EPISODE_FINAL_LOG_WEIGHT", "EpisodeWeightSampler", "assign_episode_log_weight"]

#: Per-transition copy of its episode's final ``log W`` (what the sampler reads).
EPISODE_FINAL_LOG_WEIGHT = keys.EPISODE_FINAL_LOG_WEIGHT


def assign_episode_log_weight(
    rollout: TensorDictBase,
    *,
    episode_key: Any = ("collector", "traj_ids"),
    log_weight_key: Any = ("next", keys.EPISODE_LOG_WEIGHT),
    out_key: str = EPISODE_FINAL_LOG_WEIGHT,
) -> TensorDictBase:
    """Write each transition's episode ``log W`` (its value at the episode's last step).

    Args:
        rollout: collected transitions, any batch shape, time along the last batch dim (as
            collectors return them); flattened internally.
        episode_key: per-transition episode id (a collector's ``("collector", "traj_ids")``).
        log_weight_key: the running ``log W`` after each step.
        out_key: where the episode's final ``log W`` is written.

    Returns:
        ``rollout`` with ``out_key`` set. An episode cut off at the end of the batch gets the
        ``log W`` of its last stored step: store complete episodes for exact weights.
    """
    flat = rollout.reshape(-1)
    episode = flat.get(episode_key).reshape(-1).long()
    log_w = flat.get(log_weight_key).reshape(-1).to(torch.float64)
    order = torch.arange(episode.numel())
    # last position of every episode id: scatter the positions with "amax"
    uniq, inverse = torch.unique(episode, return_inverse=True)
    last = torch.full((uniq.numel(),), -1, dtype=torch.long).scatter_reduce_(0, inverse, order, reduce="amax")
    flat.set(out_key, log_w[last][inverse])
    return flat.reshape(rollout.shape)


class EpisodeWeightSampler(Sampler):
    r"""Sample stored transitions with probability ``W_e / sum W`` of their episode.

    Returns ``(index, info)`` with ``info["sampling_probability"]`` (float64) beside the indices,
    so an unbiased estimate under uniform replay can still be formed when needed.

    Args:
        log_weight_key: the per-transition entry holding its episode's ``log W``
            (default :data:`EPISODE_FINAL_LOG_WEIGHT`).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=EpisodeWeightSampler(),
        ...                             batch_size=4, generator=torch.Generator().manual_seed(0))
        >>> _ = rb.extend(TensorDict({"x": torch.arange(4.0),
        ...     "episode_final_log_weight": torch.tensor([0.0, 0.0, -1000.0, -1000.0])}, [4]))
        >>> sorted(set(rb.sample()["x"].tolist())) <= [0.0, 1.0]
        True
    """

    def __init__(self, *, log_weight_key: Any = EPISODE_FINAL_LOG_WEIGHT) -> None:
        self.log_weight_key = log_weight_key
        self._log_weight = torch.empty(0, dtype=torch.float64)
        self._pending: list[torch.Tensor] = []
        self._cdf: torch.Tensor | None = None
        self._probs: torch.Tensor | None = None

    # -- bookkeeping of writes --------------------------------------------------------------
    def add(self, index: int) -> None:
        self.extend(torch.as_tensor([index]))

    def extend(self, index: torch.Tensor) -> None:
        index = torch.as_tensor(index)
        if index.ndim > 1:
            raise ValueError(
                "EpisodeWeightSampler needs a 1-D storage of transitions (ndim=1); "
                "flatten the collected batch before extending the buffer"
            )
        self._pending.append(index.reshape(-1).long().cpu())
        self._cdf = None

    def update_priority(self, index: Any, priority: Any, *, storage: Any = None) -> None:
        """Set ``log W`` of stored transitions directly (``priority`` is read as ``log W``)."""
        index = torch.as_tensor(index).reshape(-1).long()
        self._ensure_size(int(index.max()) + 1 if index.numel() else 0)
        self._log_weight[index] = torch.as_tensor(priority, dtype=torch.float64).reshape(-1).expand(index.shape)
        self._cdf = None

    def mark_update(self, index: Any, *, storage: Any = None) -> None:
        self.extend(torch.as_tensor(index))

    def _ensure_size(self, size: int) -> None:
        if size > self._log_weight.numel():
            grown = torch.full((size,), float("-inf"), dtype=torch.float64)
            grown[: self._log_weight.numel()] = self._log_weight
            self._log_weight = grown

    def _sync(self, storage: Any) -> None:
        if self._pending:
            index = torch.unique(torch.cat(self._pending))
            self._pending = []
            data = storage.get(index)
            if self.log_weight_key not in data.keys(True, True):
                raise KeyError(
                    f"stored transitions have no {self.log_weight_key!r} entry: write each "
                    "transition's episode log W (torchrl_crit.data.samplers.assign_episode_log_weight) "
                    "before extending the buffer"
                )
            values = data.get(self.log_weight_key).reshape(-1).to(torch.float64)
            if not torch.isfinite(values).all():
                raise ValueError(f"{self.log_weight_key!r} holds NaN or +-inf log weights")
            self._ensure_size(int(index.max()) + 1)
            self._log_weight[index] = values
            self._cdf = None
        if self._cdf is None:
            size = len(storage)
            log_w = self._log_weight[:size]
            if log_w.numel() < size or not torch.isfinite(log_w).all():
                raise RuntimeError("some stored transitions have no log weight: extend through the buffer")
            self._probs = frame_probabilities(log_w)  # W_e / sum W, stable for log W far apart
            self._cdf = torch.cumsum(self._probs, 0)
            self._cdf[-1] = 1.0  # guard rounding so a uniform draw in [0, 1) always lands

    # -- sampling ---------------------------------------------------------------------------
    def sample(self, storage: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        if len(storage) == 0:
            raise RuntimeError(
                "cannot sample from an empty replay buffer: extend it with weighted transitions first"
            )
        self._sync(storage)
        uniform = torch.rand(batch_size, dtype=torch.float64, generator=self._rng)
        index = torch.searchsorted(self._cdf, uniform, right=True).clamp_max_(len(storage) - 1)
        return index, {"sampling_probability": self._probs[index]}

    def probabilities(self, storage: Any) -> torch.Tensor:
        """The current sampling distribution over the stored transitions (float64 ``[N]``)."""
        self._sync(storage)
        return self._probs.clone()

    # -- state ------------------------------------------------------------------------------
    def _empty(self) -> None:
        self._log_weight = torch.empty(0, dtype=torch.float64)
        self._pending = []
        self._cdf = None
        self._probs = None

    def state_dict(self) -> dict[str, Any]:
        pending = torch.cat(self._pending) if self._pending else torch.empty(0, dtype=torch.long)
        return {"log_weight": self._log_weight.clone(), "pending": pending}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._log_weight = state_dict["log_weight"].clone().to(torch.float64)
        pending = state_dict.get("pending")
        self._pending = [pending.long()] if pending is not None and pending.numel() else []
        self._cdf = None

    def dumps(self, path: str | os.PathLike) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        atomic_torch_save(self.state_dict(), path / "episode_weight_sampler.pt")

    def loads(self, path: str | os.PathLike) -> None:
        state = torch.load(Path(path) / "episode_weight_sampler.pt", weights_only=True)
        self.load_state_dict(state)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(log_weight_key={self.log_weight_key!r}, stored={self._log_weight.numel()})"
