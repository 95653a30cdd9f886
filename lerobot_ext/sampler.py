r"""A drop-in replacement for LeRobot's ``EpisodeAwareSampler`` that draws episodes by weight.

Every frame of episode ``e`` carries the episode's weight ``m_e`` (its multiplicity in a
selection manifest), so frames are drawn as if the selected episodes were duplicated ``m_e``
times, mixed with a uniform replay of all frames:

.. math::

    p(\text{frame of } e) = (1 - \rho)\, \frac{m_e}{\sum_f m_{e(f)}} + \rho\, \frac{1}{N_{frames}}

An epoch has ``len(sampler)`` draws (the number of usable frames, like the parent). The draws
of an epoch are a pure function of ``(seed, epoch)`` and ``state_dict`` / ``load_state_dict``
resume at the saved offset, exactly as ``EpisodeAwareSampler`` does; ``drop_n_first_frames`` /
``drop_n_last_frames`` and ``episode_indices_to_use`` keep their meaning.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping

import numpy as np
import torch
from lerobot.datasets.sampler import EpisodeAwareSampler

from lerobot_ext.selection import Selection
from torchrl_crit.core.weights import frame_probabilities

__all__ = ["WeightedEpisodeSampler", "episode_weights_for"]


def episode_weights_for(selection: Selection, *, curated: bool) -> dict[int, float]:
    """Sampler weights from a manifest, keyed by the episode indices of the dataset trained on.

    Args:
        selection: the manifest (``Selection.load`` of ``meta/crit_manifest.json``).
        curated: ``True`` when training on the curated dataset (episodes were re-indexed),
            ``False`` when training on the source dataset itself.
    """
    if not curated:
        return selection.episode_weights()
    curated_index = getattr(selection, "curated_episode_index", None)
    if curated_index is None:
        raise ValueError("the manifest has no curated_episode_index: it was not written with a curated dataset")
    return {int(c): float(m) for c, m in zip(curated_index, selection.multiplicity, strict=True)}


class WeightedEpisodeSampler(EpisodeAwareSampler):
    """``EpisodeAwareSampler`` whose frames are drawn by episode weight with uniform replay.

    Args:
        dataset_from_indices: start frame of each episode (as for the parent).
        dataset_to_indices: end frame of each episode.
        episode_indices_to_use: episodes to use; None means all.
        drop_n_first_frames: frames dropped at each episode's start.
        drop_n_last_frames: frames dropped at each episode's end.
        shuffle: kept for signature compatibility; draws are always random.
        seed: seed; the epoch's draws depend on ``(seed, epoch)`` only.
        absolute_to_relative_idx: as for the parent.
        episode_weights: ``{episode_index: weight}``; missing episodes weigh 0.
        replay_fraction: share ``rho`` of draws taken uniformly over all usable frames.

    Examples:
        >>> s = WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={1: 1.0}, seed=0)
        >>> all(i >= 10 for i in s)
        True
    """

    def __init__(
        self,
        dataset_from_indices,
        dataset_to_indices,
        episode_indices_to_use=None,
        drop_n_first_frames: int = 0,
        drop_n_last_frames: int = 0,
        shuffle: bool = False,
        seed: int = 0,
        absolute_to_relative_idx=None,
        *,
        episode_weights: Mapping[int, float] | None = None,
        replay_fraction: float = 0.0,
    ) -> None:
        super().__init__(
            dataset_from_indices, dataset_to_indices, episode_indices_to_use=episode_indices_to_use,
            drop_n_first_frames=drop_n_first_frames, drop_n_last_frames=drop_n_last_frames, shuffle=shuffle,
            seed=seed, absolute_to_relative_idx=absolute_to_relative_idx,
        )
        from_i = np.asarray(dataset_from_indices, dtype=np.int64)
        to_i = np.asarray(dataset_to_indices, dtype=np.int64)
        used = np.ones(len(from_i), dtype=bool)
        if episode_indices_to_use is not None:
            used = np.zeros(len(from_i), dtype=bool)
            used[np.asarray(episode_indices_to_use, dtype=np.int64)] = True
        starts = from_i + drop_n_first_frames
        lengths = to_i - drop_n_last_frames - starts
        used &= lengths > 0  # the parent's rule (it warns about and skips the others)
        self.used_episodes = np.flatnonzero(used)  # episode ids of the frames drawn from
        self.episode_starts = torch.as_tensor(starts[used])
        self.episode_lengths = torch.as_tensor(lengths[used])
        self.absolute_to_relative_idx = absolute_to_relative_idx
        weights = episode_weights or {}
        unknown = sorted(set(int(k) for k in weights) - set(range(len(from_i))))
        if unknown:
            raise ValueError(f"episode_weights name episodes {unknown[:10]} the dataset does not have")
        w = torch.as_tensor([float(weights.get(int(e), 0.0)) for e in self.used_episodes], dtype=torch.float64)
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            bad = {int(e): float(v) for e, v in zip(self.used_episodes, w, strict=True)
                   if not (math.isfinite(v) and v >= 0)}
            raise ValueError(f"episode weights must be finite and >= 0; got {dict(list(bad.items())[:5])}")
        # every frame of e weighs m_e, mixed with uniform replay (the core formula of both samplers;
        # it rejects a replay_fraction outside [0, 1) and all-zero weights without replay)
        self.episode_probs = frame_probabilities(w.log(), self.episode_lengths, replay_fraction=replay_fraction)
        self.replay_fraction = replay_fraction

    def _epoch_draws(self, epoch: int) -> torch.Tensor:
        # the parent's (seed, epoch) generator: the one hook it offers for epoch-pure draws
        generator = self._epoch_generator(epoch)
        draws = len(self)  # as many draws as usable frames, like the parent
        episode = torch.multinomial(self.episode_probs, draws, replacement=True, generator=generator)
        offset = (torch.rand(draws, dtype=torch.float64, generator=generator)
                  * self.episode_lengths.to(torch.float64)[episode]).long()
        return self.episode_starts[episode] + offset

    def _iter_epoch(self, epoch: int, start: int) -> Iterator[int]:  # the parent's per-epoch iteration hook
        frames = self._epoch_draws(epoch)
        mapping = self.absolute_to_relative_idx
        for k in range(start, len(frames)):
            absolute = int(frames[k])
            yield mapping[absolute] if mapping is not None else absolute
