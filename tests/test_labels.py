"""Labeling rules: episode outcome, last-k with downsampling and truncation, initial states."""

import pytest
import torch

from torchrl_crit import (
    LastKLabeling,
    label_episode_outcome,
    label_initial_states,
    label_last_k,
    right_pad,
)


def _episodes(lengths):
    ep = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    t = torch.cat([torch.arange(n) for n in lengths])
    return ep, t


def test_episode_outcome_labels():
    ep, _ = _episodes([3, 2])
    assert label_episode_outcome(ep, torch.tensor([1, 0])).tolist() == [1, 1, 1, 0, 0]


def test_last_k_positive_only_at_the_end_of_failures():
    ep, t = _episodes([40, 40])
    out = label_last_k(ep, t, torch.tensor([1, 0]), last_k=4, negative_keep=1.0)
    labels = torch.zeros(80)
    labels[out.step_index] = out.label
    assert labels[36:40].tolist() == [1, 1, 1, 1] and labels[:36].sum() == 0 and labels[40:].sum() == 0
    assert out.step_index.tolist() == list(range(80))


def test_negative_downsampling_ratio_and_all_positives_kept():
    lengths = [40] * 500
    ep, t = _episodes(lengths)
    failed = (torch.arange(500) % 5 == 0).long()
    out = LastKLabeling(last_k=4, negative_keep=0.01, seed=0)(ep, t, failed)
    n_pos = int(out.label.sum())
    n_neg_total = 500 * 40 - 100 * 4
    assert n_pos == 100 * 4
    kept_neg = len(out.label) - n_pos
    # Binomial(19600, 0.01): mean 196, sd 13.9
    assert abs(kept_neg - 0.01 * n_neg_total) < 4 * (n_neg_total * 0.01 * 0.99) ** 0.5
    again = LastKLabeling(last_k=4, negative_keep=0.01, seed=0)(ep, t, failed)
    assert torch.equal(out.step_index, again.step_index)


def test_early_failure_truncated_to_stop_frame():
    # a failed episode of 20 steps (< 40) whose robot really stopped at step 11:
    # steps 12..19 are dropped and 8..11 are the positives
    ep, t = _episodes([20, 40])
    out = label_last_k(
        ep, t, torch.tensor([1, 1]), stop_step=torch.tensor([11, 39]), last_k=4, negative_keep=1.0
    )
    first = out.step_index < 20
    assert out.step_index[first].tolist() == list(range(12))
    assert out.label[first].tolist() == [0.0] * 8 + [1.0] * 4
    # the full-length failure is not truncated
    assert out.label[~first].sum() == 4 and out.step_index[~first].max() == 59


def test_label_validation():
    ep, t = _episodes([3])
    with pytest.raises(ValueError, match="index"):
        label_last_k(ep + 1, t, torch.tensor([1]))
    with pytest.raises(ValueError, match="negative_keep"):
        LastKLabeling(negative_keep=0.0)


def test_initial_state_labels_and_padding():
    x, y = label_initial_states(torch.randn(5, 80), torch.tensor([0, 1, 0, 0, 1]), pad_to=92)
    assert x.shape == (5, 92) and (x[:, 80:] == 0).all() and y.tolist() == [0, 1, 0, 0, 1]
    with pytest.raises(ValueError, match="more than the padded"):
        right_pad(torch.zeros(2, 93), 92)
