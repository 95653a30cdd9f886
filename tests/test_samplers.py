"""EpisodeWeightSampler: frequencies follow W, extreme log W, storages, resumable state."""

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer

from torchrl_crit import EpisodeWeightSampler, assign_episode_log_weight
from torchrl_crit.data.samplers import EPISODE_FINAL_LOG_WEIGHT


def _episodes(log_w_per_episode, length=5):
    n = len(log_w_per_episode)
    episode = torch.arange(n).repeat_interleave(length)
    return TensorDict(
        {
            "episode": episode,
            "x": torch.arange(n * length, dtype=torch.float32),
            EPISODE_FINAL_LOG_WEIGHT: torch.tensor(log_w_per_episode, dtype=torch.float64)[episode],
        },
        [n * length],
    )


def _buffer(storage, batch_size=1000, seed=0):
    return TensorDictReplayBuffer(
        storage=storage, sampler=EpisodeWeightSampler(), batch_size=batch_size,
        generator=torch.Generator().manual_seed(seed),
    )


@pytest.mark.parametrize("storage_cls", [LazyTensorStorage, LazyMemmapStorage])
def test_frequencies_follow_episode_weights_chi_square(storage_cls, tmp_path):
    log_w = [0.0, np.log(2.0), np.log(0.5), -1000.0, 1000.0, 1000.0 + np.log(3.0)]
    kwargs = {"scratch_dir": tmp_path} if storage_cls is LazyMemmapStorage else {}
    rb = _buffer(storage_cls(100, **kwargs), batch_size=20_000)
    rb.extend(_episodes(log_w))
    episode = rb.sample()["episode"]
    counts = torch.bincount(episode, minlength=6).numpy()
    # log W 1000 apart: only the two huge ones are drawn, 1 : 3
    assert counts[:4].sum() == 0
    assert stats.chisquare(counts[4:], np.array([0.25, 0.75]) * counts.sum()).pvalue > 0.001


def test_frequencies_over_rounds_of_history():
    rb = _buffer(LazyTensorStorage(1000), batch_size=30_000, seed=1)
    rb.extend(_episodes([0.0, 1.0]))  # round 1
    rb.extend(_episodes([-0.5, 0.5, 2.0]))  # round 2: history is merged
    data = rb.storage.get(torch.arange(len(rb)))
    expected = torch.softmax(data[EPISODE_FINAL_LOG_WEIGHT], 0).numpy()  # W / sum W per transition
    sample, info = rb.sample(return_info=True)
    counts = np.bincount(info["index"].numpy(), minlength=len(rb))
    assert stats.chisquare(counts, expected * counts.sum()).pvalue > 0.001
    torch.testing.assert_close(info["sampling_probability"], torch.from_numpy(expected)[info["index"]])


def test_plain_replay_buffer_and_overwrite():
    rb = ReplayBuffer(storage=LazyTensorStorage(10), sampler=EpisodeWeightSampler(), batch_size=500,
                      generator=torch.Generator().manual_seed(0))
    rb.extend(_episodes([0.0, 0.0], length=5))
    rb.extend(_episodes([50.0], length=5))  # overwrites the first episode (circular storage)
    x = rb.sample()["x"]
    assert set(x.tolist()) <= {0.0, 1.0, 2.0, 3.0, 4.0}  # the new heavy episode, now at indices 0-4


def test_state_dict_round_trip_continues_the_same_stream():
    rb = _buffer(LazyTensorStorage(100), batch_size=16, seed=3)
    rb.extend(_episodes([0.0, 1.0, -2.0, 0.3]))
    for _ in range(3):
        rb.sample()
    state = rb.state_dict()
    expected = [rb.sample()["x"] for _ in range(3)]
    fresh = _buffer(LazyTensorStorage(100), batch_size=16, seed=99)
    fresh.load_state_dict(state)
    resumed = [fresh.sample()["x"] for _ in range(3)]
    for a, b in zip(expected, resumed):
        assert torch.equal(a, b)


def test_dumps_loads_round_trip(tmp_path):
    rb = _buffer(LazyMemmapStorage(100, scratch_dir=tmp_path / "s"), batch_size=16, seed=4)
    rb.extend(_episodes([0.0, 1.0, 2.0]))
    rb.sample()
    rb.dumps(tmp_path / "rb")
    expected = rb.sample()["x"]
    fresh = _buffer(LazyMemmapStorage(100, scratch_dir=tmp_path / "s2"), batch_size=16, seed=0)
    fresh.loads(tmp_path / "rb")
    assert torch.equal(fresh.sample()["x"], expected)


def test_empty_and_missing_key_errors():
    rb = _buffer(LazyTensorStorage(10))
    with pytest.raises(RuntimeError, match="empty replay buffer"):
        rb.sample()
    rb.extend(TensorDict({"x": torch.zeros(3)}, [3]))
    with pytest.raises(KeyError, match="assign_episode_log_weight"):
        rb.sample()


def test_assign_episode_log_weight_uses_last_step():
    rollout = TensorDict(
        {"collector": {"traj_ids": torch.tensor([[0, 0, 0, 1], [2, 2, 3, 3]])},
         "next": {"episode_log_weight": torch.tensor([[-1.0, -2.0, -3.0, -0.5], [0.1, 0.2, 5.0, 6.0]],
                                                     dtype=torch.float64)}},
        [2, 4],
    )
    out = assign_episode_log_weight(rollout)
    assert out[EPISODE_FINAL_LOG_WEIGHT].tolist() == [[-3.0, -3.0, -3.0, -0.5], [0.2, 0.2, 6.0, 6.0]]


def test_weighted_episode_sampler_reads_string_keys_and_refuses_an_empty_epoch():
    """Issue #51: a JSON manifest's "1" names episode 1 (it weighed 0 silently); weights summing below one
    frame per epoch are refused (they gave a 0-frame epoch)."""
    pytest.importorskip("lerobot")
    from lerobot_ext.sampler import WeightedEpisodeSampler

    by_str = WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={"1": 2.0})
    by_int = WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={1: 2.0})
    assert list(by_str) == list(by_int) and len(by_str) == 20
    with pytest.raises(ValueError, match="not an episode index"):
        WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={"one": 2.0})
    with pytest.raises(ValueError, match="names episode 1 twice"):
        WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={1: 1.0, "1": 2.0})
    with pytest.raises(ValueError, match=r"an epoch of 0.8 frames.*divide them by their mean"):
        WeightedEpisodeSampler([0, 10], [10, 20], episode_weights={0: 0.04, 1: 0.04})
