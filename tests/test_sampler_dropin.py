"""WeightedEpisodeSampler as a drop-in for LeRobot's EpisodeAwareSampler.

LeRobot v0.6.1's own sampler cases (tests/datasets/test_sampler.py), written again here and run
against both samplers (ours at its default, uniform weights), then what only ours does: epochs
as permutations of a weighted multiset with systematic rounding that carries across epochs.
"""

import logging
from collections import Counter

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot")

from lerobot.datasets.sampler import EpisodeAwareSampler  # noqa: E402

from lerobot_ext.sampler import WeightedEpisodeSampler  # noqa: E402

SAMPLERS = [EpisodeAwareSampler, WeightedEpisodeSampler]
SIX = ([0, 2, 3], [2, 3, 6])  # episodes of 2, 1 and 3 frames (episode_index 0, 0, 1, 2, 2, 2)
BOUNDS = ([0, 2, 3], [2, 3, 6])


# -- LeRobot's cases, against both samplers ----------------------------------------------------
@pytest.mark.parametrize("cls", SAMPLERS)
def test_drop_n_first_frames(cls):
    sampler = cls(*SIX, drop_n_first_frames=1)
    assert sampler.indices == [1, 4, 5] and len(sampler) == 3 and list(sampler) == [1, 4, 5]


@pytest.mark.parametrize("cls", SAMPLERS)
def test_drop_n_last_frames(cls):
    sampler = cls(*SIX, drop_n_last_frames=1)
    assert sampler.indices == [0, 3, 4] and len(sampler) == 3 and list(sampler) == [0, 3, 4]


@pytest.mark.parametrize("cls", SAMPLERS)
def test_episode_indices_to_use(cls):
    sampler = cls(*SIX, episode_indices_to_use=[0, 2])
    assert sampler.indices == [0, 1, 3, 4, 5] and len(sampler) == 5 and list(sampler) == [0, 1, 3, 4, 5]


@pytest.mark.parametrize("cls", SAMPLERS)
def test_shuffle(cls):
    sampler = cls(*SIX, shuffle=False)
    assert sampler.indices == [0, 1, 2, 3, 4, 5] and len(sampler) == 6 and list(sampler) == [0, 1, 2, 3, 4, 5]
    sampler = cls(*SIX, shuffle=True)
    assert sampler.indices == [0, 1, 2, 3, 4, 5] and len(sampler) == 6 and set(sampler) == set(range(6))


@pytest.mark.parametrize("cls", SAMPLERS)
def test_shuffle_is_reproducible_across_instances(cls):
    epoch_0 = list(cls([0], [6], shuffle=True, seed=42))
    assert list(cls([0], [6], shuffle=True, seed=42)) == epoch_0
    third = cls([0], [6], shuffle=True, seed=42)
    torch.randperm(1000)  # the global RNG plays no part
    assert list(third) == epoch_0


@pytest.mark.parametrize("cls", SAMPLERS)
def test_negative_drops_raise(cls):
    with pytest.raises(ValueError, match="drop_n_first_frames must be >= 0"):
        cls([0], [10], drop_n_first_frames=-1)
    with pytest.raises(ValueError, match="drop_n_last_frames must be >= 0"):
        cls([0], [10], drop_n_last_frames=-1)


@pytest.mark.parametrize("cls", SAMPLERS)
def test_all_episodes_dropped_raises(cls):
    with pytest.raises(ValueError, match="No valid frames remain"):
        cls([0, 1, 2], [1, 2, 3], drop_n_first_frames=1)


@pytest.mark.parametrize("cls", SAMPLERS)
def test_partial_episode_drop_warns(cls, caplog):
    with caplog.at_level(logging.WARNING, logger="lerobot.datasets.sampler"):
        sampler = cls([0, 1], [1, 6], drop_n_first_frames=1)
    assert sampler.indices == [2, 3, 4, 5] and list(sampler) == [2, 3, 4, 5]
    assert "Episode 0" in caplog.text


@pytest.mark.parametrize("cls", SAMPLERS)
@pytest.mark.parametrize("num_frames", [1, 2, 3, 37, 64, 100])
def test_shuffle_is_a_permutation(cls, num_frames):
    for seed in (0, 1, 1234):
        assert sorted(cls([0], [num_frames], shuffle=True, seed=seed)) == list(range(num_frames))


@pytest.mark.parametrize("cls", SAMPLERS)
def test_epochs_reproduce_and_differ(cls):
    a, b = cls([0], [100], shuffle=True, seed=42), cls([0], [100], shuffle=True, seed=42)
    epoch_0 = list(a)
    assert list(b) == epoch_0
    epoch_1 = list(a)  # __iter__ advances the epoch
    assert epoch_1 != epoch_0 and sorted(epoch_1) == sorted(epoch_0)
    a.set_epoch(0)
    assert list(a) == epoch_0
    assert list(cls([0], [100], shuffle=True, seed=7)) != epoch_0


@pytest.mark.parametrize("cls", SAMPLERS)
def test_resume_mid_epoch(cls):
    reference = cls(*BOUNDS, shuffle=True, seed=42)
    epoch_0, epoch_1 = list(reference), list(reference)
    for start in (0, 1, 4, len(epoch_0)):
        resumed = cls(*BOUNDS, shuffle=True, seed=42)
        resumed.load_state_dict({"epoch": 0, "start_index": start})
        assert list(resumed) == epoch_0[start:]
        assert list(resumed) == epoch_1  # and on into the same next epoch


@pytest.mark.parametrize("cls", SAMPLERS)
def test_construction_stores_only_boundaries(cls):
    sampler = cls([0], [1_000_000], shuffle=True, seed=0)
    assert len(sampler) == 1_000_000
    assert sampler._starts.shape == (1,) and sampler._cum_lengths.shape == (1,)


@pytest.mark.parametrize("cls", SAMPLERS)
def test_resume_is_exact_at_scale(cls):
    reference = cls([0], [100_000], shuffle=True, seed=0)
    epoch_0 = list(reference)
    assert sorted(epoch_0) == list(range(100_000))
    resumed = cls([0], [100_000], shuffle=True, seed=0)
    resumed.load_state_dict({"epoch": 0, "start_index": 100_000 - 5})
    assert list(resumed) == epoch_0[-5:]


# -- uniform weights: the very same stream as LeRobot's ----------------------------------------
@pytest.mark.parametrize("kwargs", [
    {"shuffle": True, "seed": 42}, {"shuffle": False}, {"drop_n_first_frames": 1, "shuffle": True, "seed": 1},
    {"episode_indices_to_use": [0, 2], "shuffle": True, "seed": 3},
    {"absolute_to_relative_idx": {i: 5 - i for i in range(6)}, "shuffle": True, "seed": 5},
])
@pytest.mark.parametrize("weights", [None, {0: 1.0, 1: 1.0, 2: 1.0}])
def test_uniform_weights_yield_exactly_lerobots_stream(kwargs, weights):
    ours = WeightedEpisodeSampler(*SIX, episode_weights=weights, **kwargs)
    theirs = EpisodeAwareSampler(*SIX, **kwargs)
    assert [list(ours) for _ in range(4)] == [list(theirs) for _ in range(4)]
    assert len(ours) == len(theirs)


# -- weighted multisets ------------------------------------------------------------------------
def test_integer_multiplicities_repeat_every_frame_that_often_each_epoch():
    sampler = WeightedEpisodeSampler([0, 10, 20], [10, 20, 30], episode_weights={0: 2.0, 2: 1.0}, shuffle=True,
                                     seed=0)
    for _ in range(3):
        counts = Counter(sampler)
        assert len(sampler) == 30 and sum(counts.values()) == 30
        assert all(counts[i] == 2 for i in range(10)) and all(counts[i] == 1 for i in range(20, 30))
        assert not any(10 <= i < 20 for i in counts)


def test_fractional_multiplicities_carry_across_epochs_exactly():
    """m = 0.35 on 10 frames + 1.0 on 10: each frame 0.35 x T times to within one after T epochs."""
    sampler = WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={0: 0.35, 1: 1.0}, shuffle=True, seed=2)
    counts = np.zeros(20)
    lengths = []
    for epochs in range(1, 61):
        expected = len(sampler)
        frames = list(sampler)
        assert len(frames) == expected  # len() is the coming epoch's size
        lengths.append(expected)
        np.add.at(counts, frames, 1)
        assert np.all(counts[10:] == epochs)  # weight 1: once per epoch
        assert np.all(np.abs(counts[:10] - 0.35 * epochs) < 1.0)  # the remainder carries over
    assert min(lengths) >= 11 and max(lengths) <= 16 and abs(np.mean(lengths) - 13.5) < 0.1  # M = 13.5


def test_shuffle_false_runs_in_frame_order_and_true_permutes_the_multiset():
    plain = WeightedEpisodeSampler([0, 3], [3, 6], episode_weights={0: 2.0, 1: 1.0}, shuffle=False)
    assert list(plain) == [0, 0, 1, 1, 2, 2, 3, 4, 5]
    shuffled = WeightedEpisodeSampler([0, 3], [3, 6], episode_weights={0: 2.0, 1: 1.0}, shuffle=True, seed=0)
    epoch = list(shuffled)
    assert sorted(epoch) == [0, 0, 1, 1, 2, 2, 3, 4, 5] and epoch != sorted(epoch)


def test_weighted_resume_mid_epoch():
    kwargs = {"episode_weights": {0: 0.5, 1: 3.0, 2: 1.0}, "replay_fraction": 0.1, "shuffle": True, "seed": 9}
    reference = WeightedEpisodeSampler(*BOUNDS, **kwargs)
    epochs = [list(reference) for _ in range(3)]
    resumed = WeightedEpisodeSampler(*BOUNDS, **kwargs)
    resumed.load_state_dict({"epoch": 1, "start_index": 3})
    assert list(resumed) == epochs[1][3:] and list(resumed) == epochs[2]
