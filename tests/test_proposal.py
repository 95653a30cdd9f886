"""Proposal q, draws, log weights and the guard: exact values and sampling statistics."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from torchrl_crit import (
    ProposalConfig,
    accumulate_log_weight,
    draw_from_proposal,
    guard_active,
    mixture_proposal,
    sample_proposal,
)


def _formula(scores, eps, kappa="identity", beta=1.0, natural=None):
    scores = scores.double()
    k = scores.shape[-1]
    p = torch.full_like(scores, 1.0 / k) if natural is None else natural.double().expand_as(scores)
    shaped = scores if kappa == "identity" else torch.exp(beta * scores)
    return (1 - eps) * shaped / shaped.sum(-1, keepdim=True) + eps * p


@pytest.mark.parametrize("kappa,beta", [("identity", 1.0), ("exp", 3.0), ("exp", 0.5)])
@pytest.mark.parametrize("eps", [0.01, 0.3, 1.0])
def test_q_matches_formula_and_floor(kappa, beta, eps, generator):
    scores = torch.rand(5, 7, 1331, generator=generator)
    q = mixture_proposal(scores, epsilon=eps, kappa=kappa, beta=beta)
    expected = _formula(scores, eps, kappa, beta)
    torch.testing.assert_close(q, expected, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(q.sum(-1), torch.ones(5, 7, dtype=torch.float64))
    assert (q >= eps / 1331 * (1 - 1e-12)).all()


def test_q_with_natural_distribution(generator):
    scores = torch.rand(3, 50, generator=generator)
    natural = torch.rand(50, generator=generator) + 0.01
    natural = natural / natural.sum()
    q = mixture_proposal(scores, epsilon=0.2, natural=natural)
    torch.testing.assert_close(q, _formula(scores, 0.2, natural=natural))
    assert (q >= 0.2 * natural.double() * (1 - 1e-12)).all()


def test_q_concrete_values():
    q = mixture_proposal(torch.tensor([0.0, 0.5, 1.0, 0.5]), epsilon=0.2)
    # (1 - 0.2) * [0, .25, .5, .25] + 0.2 / 4
    assert q.tolist() == pytest.approx([0.05, 0.25, 0.45, 0.25])


def test_gate_uniform_below_threshold():
    scores = torch.tensor([[0.1, 0.5, 0.2], [0.1, 0.51, 0.2]])
    q = mixture_proposal(scores, epsilon=0.01, kappa="exp", beta=3.0, gate_threshold=0.5)
    assert q[0].tolist() == pytest.approx([1 / 3] * 3)
    torch.testing.assert_close(q[1], _formula(scores[1], 0.01, "exp", 3.0))


def test_all_zero_scores_fall_back_to_natural():
    q = mixture_proposal(torch.zeros(2, 4), epsilon=0.1)
    assert torch.allclose(q, torch.full((2, 4), 0.25, dtype=torch.float64))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(scores=torch.rand(4), epsilon=0.0), "epsilon"),
        (dict(scores=torch.rand(4), epsilon=1.5), "epsilon"),
        (dict(scores=torch.rand(4), epsilon=-0.1), "epsilon"),
        (dict(scores=torch.tensor([0.1, -0.2]), epsilon=0.1), r"in \[0, 1\]; got the range \[-0.2, 0.1\]"),
        (dict(scores=torch.tensor([0.1, 2.5]), epsilon=0.1), r"not logits"),
        (dict(scores=torch.rand(4), epsilon=np.array([0.1, 0.2])), "must be a real number"),
        (dict(scores=torch.rand(4), epsilon=0.1, kappa="exp", beta=float("nan")), "beta must be a finite number"),
        (dict(scores=torch.tensor([0.1, float("nan")]), epsilon=0.1), "NaN"),
        (dict(scores=torch.zeros(3, 0), epsilon=0.1), "K = 0"),
        (dict(scores=torch.rand(4), epsilon=0.1, natural=torch.tensor([0.5, 0.4, 0.05, 0.0])), "sum to 1"),
        (dict(scores=torch.rand(4), epsilon=0.1, natural=torch.full((5,), 0.2)), "shape"),
        (dict(scores=torch.rand(4), epsilon=0.1, kappa="square"), "kappa"),
        (dict(scores=torch.tensor(0.3), epsilon=0.1), "scalar"),
    ],
)
def test_bad_input_raises_clear_value_error(kwargs, match):
    scores = kwargs.pop("scores")
    with pytest.raises(ValueError, match=match):
        mixture_proposal(scores, **kwargs)


def test_config_validation():
    with pytest.raises(ValueError, match="epsilon"):
        ProposalConfig(epsilon=0.0)
    with pytest.raises(ValueError, match="beta"):
        ProposalConfig(kappa="identity", beta=3.0)
    with pytest.raises(ValueError, match="guard_threshold"):
        ProposalConfig(guard_threshold=2.0)


def test_sampled_frequencies_match_q_chi_square():
    g = torch.Generator().manual_seed(0)
    scores = torch.rand(20, generator=g)
    q = mixture_proposal(scores, epsilon=0.05)
    n = 200_000
    draw = sample_proposal(q, generator=g, num_samples=n)
    counts = torch.bincount(draw.index, minlength=20).double()
    result = stats.chisquare(counts.numpy(), (q * n).numpy())
    assert result.pvalue > 0.001, result


def test_log_step_weight_is_log_p_minus_log_q_exactly(generator):
    scores = torch.rand(64, 100, generator=generator)
    natural = torch.softmax(torch.randn(100, generator=generator, dtype=torch.float64), -1)
    q = mixture_proposal(scores, epsilon=0.1, natural=natural)
    draw = sample_proposal(q, natural=natural, generator=generator)
    expected = natural[draw.index].log() - q.gather(-1, draw.index[:, None]).squeeze(-1).log()
    assert torch.equal(draw.log_step_weight, expected)


def test_draws_reproducible_with_seed():
    q = mixture_proposal(torch.rand(8, 30, generator=torch.Generator().manual_seed(3)), epsilon=0.1)
    a = sample_proposal(q, generator=torch.Generator().manual_seed(7)).index
    b = sample_proposal(q, generator=torch.Generator().manual_seed(7)).index
    assert torch.equal(a, b)


def test_log_episode_weight_of_10000_steps_is_finite_and_exact():
    log_w = torch.zeros((), dtype=torch.float64)
    step = torch.tensor(math.log(1e-3), dtype=torch.float64)
    for _ in range(10_000):
        log_w = accumulate_log_weight(log_w, step)
    assert torch.isfinite(log_w)
    assert log_w.item() == pytest.approx(10_000 * math.log(1e-3), rel=1e-12)
    # the product itself underflows: this is why the API is in log space
    assert math.prod([1e-3] * 10_000) == 0.0


def test_accumulate_resets_at_episode_start():
    prev = torch.tensor([-5.0, -1.0])
    out = accumulate_log_weight(prev, torch.tensor([-0.5, -0.5]), is_init=torch.tensor([True, False]))
    assert out.tolist() == [-0.5, -1.5]


def test_guard_switches_to_natural_and_is_sticky():
    config = ProposalConfig.maniskill()
    scores = torch.zeros(1, 1331)
    scores[0, 0] = 0.99  # very critical candidate, gate open
    below = torch.tensor([math.log(0.009)], dtype=torch.float64)
    above = torch.tensor([math.log(0.011)], dtype=torch.float64)
    assert guard_active(below, 1e-2).item() and not guard_active(above, 1e-2).item()
    q_guarded = config.proposal(scores, episode_log_weight=below)
    assert torch.allclose(q_guarded, torch.full_like(q_guarded, 1 / 1331))
    q_open = config.proposal(scores, episode_log_weight=above)
    assert q_open[0, 0] > 0.01
    # once guarded, w = P/q = 1, so log W stays below the threshold for the rest of the episode
    g = torch.Generator().manual_seed(0)
    log_w = below
    for _ in range(20):
        draw, log_w = draw_from_proposal(scores, config, episode_log_weight=log_w, generator=g)
        assert draw.log_step_weight.abs().max() < 1e-12
    assert guard_active(log_w, 1e-2).all()


def test_uniform_config_gives_unit_weights(generator):
    draw, log_w = draw_from_proposal(torch.rand(16, 10, generator=generator), ProposalConfig.uniform())
    assert torch.allclose(log_w, torch.zeros(16, dtype=torch.float64), atol=1e-12)


@pytest.mark.parametrize("config", [ProposalConfig.go2(), ProposalConfig.maniskill(), ProposalConfig.uniform(),
                                    ProposalConfig(epsilon=0.3, kappa="exp", beta=1.5)])
def test_fused_draw_matches_reference_weights_and_frequencies(config):
    from torchrl_crit.core.proposal import draw_uniform_natural

    g = torch.Generator().manual_seed(0)
    scores = torch.rand(5, 40, generator=g) * torch.tensor([[0.2], [1.0], [0.6], [0.0], [0.9]])
    log_w_prior = torch.log(torch.tensor([1.0, 1.0, 1e-3, 1.0, 0.5], dtype=torch.float64))
    q = config.proposal(scores, episode_log_weight=log_w_prior)
    n = 40_000
    draw = draw_uniform_natural(scores.repeat(n, 1), config, episode_log_weight=log_w_prior.repeat(n),
                                generator=torch.Generator().manual_seed(1))
    index = draw.index.reshape(n, 5)
    expected_log_w = (math.log(1 / 40) - q.log()).gather(-1, index.T).T
    torch.testing.assert_close(draw.log_step_weight.reshape(n, 5), expected_log_w, rtol=1e-12, atol=1e-12)
    for r in range(5):
        counts = torch.bincount(index[:, r], minlength=40).numpy()
        assert stats.chisquare(counts, q[r].numpy() * n).pvalue > 1e-4, r


def test_expectation_draws_follow_the_mixture_and_weigh_it_back_to_p():
    """draw_expectation_candidates: chi-square of 60,000 draws' frequencies against (1 - rho) P + rho / K, weights P / q
    (ones at rho 0, at most 1 / (1 - rho)), and the weighted mean of f unbiased for E_P[f] over 2,000 rows."""
    from scipy.stats import chisquare

    from torchrl_crit.core.proposal import draw_expectation_candidates

    natural = torch.tensor([0.9, 0.07, 0.02, 0.01])
    for share in (0.0, 0.5):
        draws = draw_expectation_candidates(natural, 3000, 20, uniform_share=share,
                                            generator=torch.Generator().manual_seed(0))
        q = (1 - share) * natural + share / 4
        counts = torch.bincount(draws.index.reshape(-1), minlength=4).double()
        expected = q.double() / q.double().sum() * counts.sum()
        assert chisquare(counts.numpy(), expected.numpy()).pvalue > 0.01
        assert torch.allclose(draws.weight, (natural / q)[draws.index]) and float(draws.weight.max()) <= 1 / (1 - share) + 1e-6
        f = torch.tensor([0.0, 0.1, 0.5, 1.0])
        estimates = (f[draws.index] * draws.weight).mean(-1)
        assert abs(float(estimates.mean()) - float(f @ natural)) < 4 * float(estimates.std()) / 3000 ** 0.5
    assert torch.equal(draw_expectation_candidates(natural, 5, 2).weight, torch.ones(5, 2))
    with pytest.raises(ValueError, match="samples must be a whole number >= 1"):
        draw_expectation_candidates(natural, 5, 0)
    with pytest.raises(ValueError, match=r"uniform_share must be in \[0, 1\)"):
        draw_expectation_candidates(natural, 5, 2, uniform_share=-0.1)
