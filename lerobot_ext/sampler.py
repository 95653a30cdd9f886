r"""A drop-in replacement for LeRobot's ``EpisodeAwareSampler`` that draws episodes by weight.

An epoch is a permutation of a weighted multiset of frames: every frame of episode ``e`` appears
``m'_e`` times, the episode's weight ``m_e`` (its multiplicity in a selection manifest) mixed with
a uniform replay of all frames,

.. math::

    m'_e = (1 - \rho)\, m_e + \rho\, \frac{\sum_f m_{e(f)}}{N_{frames}}, \qquad
    p(\text{frame of } e) = \frac{m'_e}{\sum_f m'_{e(f)}}
        = (1 - \rho)\, \frac{m_e}{\sum_f m_{e(f)}} + \rho\, \frac{1}{N_{frames}}

Fractional multiplicities are rounded systematically per frame with the remainder carried across
epochs, ``n_k(t) = floor((t + 1) m'_k + u_k) - floor(t m'_k + u_k)``, so that after ``T`` epochs
every frame has appeared ``T m'_k`` times to within one: long-run frequencies are exactly
proportional to ``m'``. An epoch has ``M = sum_f m'_{e(f)}`` frames when every multiplicity is an
integer (e.g. integer manifest multiplicities, or uniform weights); otherwise close to ``M``,
varying a little from epoch to epoch (``len(sampler)`` is the coming epoch's). With ``shuffle`` the epoch is permuted by the
parent's ``(seed, epoch)`` generator, otherwise it runs in frame order; ``state_dict`` /
``load_state_dict`` resume at the saved offset. With uniform weights of 1 (the default without
``episode_weights``) the multiset is every usable frame once and the sampler yields exactly
what ``EpisodeAwareSampler`` yields, order included; ``drop_n_first_frames`` /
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

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0  # per-frame rounding offsets frac(k phi): a low-discrepancy spread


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
    """``EpisodeAwareSampler`` whose epochs hold each frame as often as its episode's weight says.

    Args:
        dataset_from_indices: start frame of each episode (as for the parent).
        dataset_to_indices: end frame of each episode.
        episode_indices_to_use: episodes to use; None means all.
        drop_n_first_frames: frames dropped at each episode's start.
        drop_n_last_frames: frames dropped at each episode's end.
        shuffle: permute each epoch (seeded by ``(seed, epoch)``), as the parent.
        seed: seed of the permutations.
        absolute_to_relative_idx: as for the parent.
        episode_weights: ``{episode_index: m_e}``; missing episodes weigh 0; ``None``: every
            episode weighs 1 (LeRobot's sampler).
        replay_fraction: share ``rho`` of the mass spread uniformly over all usable frames.

    Examples:
        >>> s = WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={1: 2.0}, shuffle=True, seed=0)
        >>> frames = list(s)
        >>> len(frames), sorted(set(frames)) == list(range(10, 20)), frames.count(15)
        (20, True, 2)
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
        self.episode_lengths = torch.as_tensor(lengths[used])
        if episode_weights is None:
            w = torch.ones(len(self.used_episodes), dtype=torch.float64)
        else:
            by_episode = {}
            for key, value in episode_weights.items():  # "3" (a JSON key) and 3 name the same episode
                try:
                    episode = int(key)
                except (TypeError, ValueError):
                    raise ValueError(f"episode_weights key {key!r} is not an episode index") from None
                if episode in by_episode:
                    raise ValueError(f"episode_weights names episode {episode} twice ({key!r} and another key)")
                by_episode[episode] = value
            unknown = sorted(set(by_episode) - set(range(len(from_i))))
            if unknown:
                raise ValueError(f"episode_weights name episodes {unknown[:10]} the dataset does not have")
            w = torch.as_tensor([float(by_episode.get(int(e), 0.0)) for e in self.used_episodes],
                                dtype=torch.float64)
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            bad = {int(e): float(v) for e, v in zip(self.used_episodes, w, strict=True)
                   if not (math.isfinite(v) and v >= 0)}
            raise ValueError(f"episode weights must be finite and >= 0; got {dict(list(bad.items())[:5])}")
        # p_e = (1 - rho) m_e L_e / sum m L + rho L_e / N (the core formula of both samplers; it
        # rejects a replay_fraction outside [0, 1) and all-zero weights without replay)
        self.episode_probs = frame_probabilities(w.log(), self.episode_lengths, replay_fraction=replay_fraction)
        self.replay_fraction = replay_fraction
        lengths_f = self.episode_lengths.to(torch.float64)
        weighted_mass = float((w * lengths_f).sum())
        #: frame copies per epoch on average, M = sum_f m'_{e(f)} (pure replay: the frame count)
        self.epoch_mass = weighted_mass if weighted_mass > 0 else float(lengths_f.sum())
        if self.epoch_mass < 1.0:  # the weights are copies per epoch: below one frame an epoch is empty
            raise ValueError(f"episode weights give an epoch of {self.epoch_mass:.3g} frames (a weight is the copies "
                             "of the episode's frames per epoch): scale them up, e.g. divide them by their mean")
        frame_mass = (self.episode_probs * self.epoch_mass / lengths_f).numpy()  # m'_e = p_e M / L_e
        nearest = np.rint(frame_mass)
        #: copies of each frame of each episode per epoch, m'_e (integers kept exact against rounding)
        self.frame_multiplicity = np.where(np.abs(frame_mass - nearest) < 1e-9, nearest, frame_mass)

    def _epoch_counts(self, epoch: int) -> np.ndarray:
        """Copies of every usable frame (logical position order) in epoch ``epoch``.

        ``n_k(t) = floor((t + 1) m_k + u_k) - floor(t m_k + u_k)`` with a fixed offset
        ``u_k = frac((k + 1) phi)`` per frame (golden ratio: offsets spread evenly): over ``T``
        epochs a frame appears ``floor(T m_k + u_k) - floor(u_k)`` times, ``T m_k`` to within one.
        """
        multiplicity = np.repeat(self.frame_multiplicity, self.episode_lengths.numpy())
        offset = np.modf((np.arange(multiplicity.size, dtype=np.float64) + 1.0) * _GOLDEN)[0]
        return (np.floor((epoch + 1) * multiplicity + offset) - np.floor(epoch * multiplicity + offset)).astype(np.int64)

    def __len__(self) -> int:
        """Frames of the coming epoch (``M`` when every multiplicity is an integer, else close to it)."""
        if np.all(self.frame_multiplicity == np.rint(self.frame_multiplicity)):
            return int(round(float((self.frame_multiplicity * self.episode_lengths.numpy()).sum())))
        return int(self._epoch_counts(self._epoch).sum())

    def _iter_epoch(self, epoch: int, start: int) -> Iterator[int]:  # the parent's per-epoch iteration hook
        counts = self._epoch_counts(epoch)
        positions = np.repeat(np.arange(counts.size), counts)  # the multiset in frame order
        if self.shuffle:  # the parent's (seed, epoch) permutation: identical to it at uniform weights
            positions = positions[torch.randperm(len(positions), generator=self._epoch_generator(epoch)).numpy()]
        for k in range(start, len(positions)):
            yield self._frame_index(int(positions[k]))
