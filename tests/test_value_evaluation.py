"""Value criticality, the value proposal, sequential IS and the ground-truth pendulum.

The synthetic chain: a walk on 0..L from x0 for T steps; each step's perturbation a in {-1, 0, +1, +2}
with a non-uniform natural P moves x by a (clipped at 0); the episode fails on reaching L. Its
exact failure value V(t, x, a) comes from dynamic programming, so the zero-variance property and
the future-weighted label identity can be checked exactly and statistically.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_crit.core.criticality.value import (
    calibration_table,
    future_log_ratio,
    value_training_set,
)
from torchrl_crit.core.estimate import SequentialFailureRate
from torchrl_crit.core.fit import FitConfig, fit_criticality
from torchrl_crit.core.proposal import (
    ProposalConfig,
    draw_uniform_natural,
    mixture_proposal,
    sample_proposal,
)

STEPS = torch.tensor([-1.0, 0.0, 1.0, 2.0])
NATURAL = torch.tensor([0.45, 0.45, 0.09, 0.01], dtype=torch.float64)
LEVEL, HORIZON, START = 8, 12, 2


def exact_value() -> tuple[torch.Tensor, torch.Tensor]:
    """``V[t, x, a]`` and ``U[t, x]`` of the chain (t = steps already taken)."""
    fail_at = torch.zeros(HORIZON + 1, LEVEL + 1, dtype=torch.float64)  # U, with x = LEVEL absorbing
    fail_at[:, LEVEL] = 1.0
    value = torch.zeros(HORIZON, LEVEL + 1, len(STEPS), dtype=torch.float64)
    for t in range(HORIZON - 1, -1, -1):
        for x in range(LEVEL):
            nxt = (x + STEPS.long()).clamp(0, LEVEL)
            value[t, x] = fail_at[t + 1, nxt]
            fail_at[t, x] = (NATURAL * value[t, x]).sum()
        value[t, LEVEL] = 1.0
    return value, fail_at


def run_chain(episodes: int, proposal: ProposalConfig | None, value: torch.Tensor, *, seed: int):
    """Episodes of the chain drawn from the value proposal of ``value`` (None: from P)."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.full((episodes,), START, dtype=torch.long)
    failed = torch.zeros(episodes, dtype=torch.bool)
    log_w = torch.zeros(episodes, dtype=torch.float64)
    records = []
    for t in range(HORIZON):
        alive = ~failed
        scores = value[t, x.clamp_max(LEVEL)]
        if proposal is None:
            q = NATURAL.expand(episodes, -1)
        else:
            q = proposal.proposal(scores, natural=NATURAL)
        draw = sample_proposal(q, natural=NATURAL, generator=gen)
        step_log_w = torch.where(alive, draw.log_step_weight, torch.zeros_like(draw.log_step_weight))
        log_w = log_w + step_log_w
        records.append((t, x.clone(), draw.index.clone(), alive.clone(), log_w.clone()))
        x = torch.where(alive, (x + STEPS[draw.index].long()).clamp(0, LEVEL), x)
        failed |= x >= LEVEL
    return failed, log_w, records


def chain_estimates(value: torch.Tensor, mu: float, *, replications: int = 40, episodes: int = 500):
    """IS estimates of the chain under the eps = 0.01 value proposal of ``value``: mean, its s.e., relvar per episode."""
    estimates = []
    for seed in range(replications):
        failed, log_w, _ = run_chain(episodes, ProposalConfig(epsilon=0.01, kappa="value"), value, seed=seed)
        estimates.append(float((log_w.exp() * failed).mean()))
    estimates = np.asarray(estimates)
    return estimates.mean(), estimates.std(ddof=1) / math.sqrt(replications), estimates.var(ddof=1) * episodes / mu**2


def test_exact_value_proposal_gives_mu_on_every_failing_episode():
    value, fail_at = exact_value()
    mu = float(fail_at[0, START])
    assert 1e-4 < mu < 1e-2
    failed, log_w, _ = run_chain(2000, ProposalConfig(epsilon=1e-9, kappa="value"), value, seed=0)
    assert bool(failed.all())  # q* draws failing episodes only
    torch.testing.assert_close(log_w.exp(), torch.full_like(log_w, mu), rtol=1e-6, atol=0)


def test_eps_mixture_of_exact_value_is_unbiased_with_small_variance():
    value, fail_at = exact_value()
    mu = float(fail_at[0, START])
    mean, se, relative_variance = chain_estimates(value, mu)
    assert abs(mean - mu) < 4 * se + 1e-12
    assert relative_variance < 0.05 < (1 - mu) / mu  # per episode, vs Monte Carlo's (1 - mu) / mu


def test_future_weighted_labels_recover_the_exact_value_from_guided_episodes():
    """E_q[W_{>t} F | s, a] / E_q[W_{>t} | s, a] = V(s, a): the weighted label mean per cell."""
    value, _ = exact_value()
    # a deliberately wrong proposal (exact V sharpened) so that the labels are biased under q
    wrong = (value * 3.0).clamp_max(1.0)
    failed, log_w, records = run_chain(40_000, ProposalConfig(epsilon=0.2, kappa="value"), wrong, seed=1)
    t, x, a, alive, cumulative = records[2]
    keep = alive
    train = value_training_set(torch.stack([x, a], -1)[keep].float(), failed[keep], cumulative[keep], log_w[keep],
                               max_log_weight=50.0)
    raw = value_training_set(torch.stack([x, a], -1)[keep].float(), failed[keep])
    checked = 0
    for xi in range(LEVEL):
        for ai in range(len(STEPS)):
            cell = (train.inputs[:, 0] == xi) & (train.inputs[:, 1] == ai)
            if cell.sum() < 3000:
                continue
            weighted = float((train.weights[cell] * train.labels[cell]).sum() / train.weights[cell].sum())
            exact = float(value[2, xi, ai])
            assert weighted == pytest.approx(exact, rel=0.15, abs=2e-3)
            biased = float(raw.labels[cell].mean())
            if exact > 0.05:
                assert biased > 1.2 * exact  # without the future weights the labels overstate V
            checked += 1
    assert checked >= 4


def test_future_log_ratio_and_training_set_checks():
    torch.testing.assert_close(future_log_ratio(torch.tensor([0.0, -1.0]), torch.tensor([-1.0, -1.0])),
                               torch.tensor([-1.0, 0.0], dtype=torch.float64))
    clipped = value_training_set(torch.zeros(2, 3), torch.tensor([1, 0]), torch.tensor([0.0, 0.0]),
                                 torch.tensor([10.0, 1.0]), max_log_weight=2.0)
    torch.testing.assert_close(clipped.weights, torch.tensor([math.exp(2.0), math.e]))
    with pytest.raises(ValueError, match="0/1"):
        value_training_set(torch.zeros(2, 3), torch.tensor([2, 0]))
    with pytest.raises(ValueError, match="both"):
        value_training_set(torch.zeros(2, 3), torch.tensor([1, 0]), torch.tensor([0.0, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        value_training_set(torch.zeros(2, 3), torch.tensor([1, 0]), torch.tensor([0.0, math.nan]),
                           torch.tensor([0.0, 0.0]))


def test_weighted_fit_minimises_to_the_weighted_label_mean():
    """A constant model (zero input) fitted with weights predicts sum(w y) / sum(w)."""
    from torchrl_crit.core.criticality.models import CriticalityMLP

    gen = torch.Generator().manual_seed(0)
    labels = (torch.rand(4000, generator=gen) < 0.3).float()
    weights = torch.where(labels > 0, 0.25, 1.0)  # weighted mean = 0.3*0.25 / (0.3*0.25 + 0.7) ~ 0.097
    model = CriticalityMLP(2, (4,), head="logit")
    result = fit_criticality(model, torch.zeros(4000, 2), labels, sample_weight=weights,
                             config=FitConfig(epochs=60, batch_size=500, lr=3e-2, select_by="log_loss", progress=False))
    expected = float((weights * labels).sum() / weights.sum())
    assert float(torch.sigmoid(result.model(torch.zeros(1, 2))).detach()) == pytest.approx(expected, abs=0.01)
    with pytest.raises(ValueError, match="sample_weight"):
        fit_criticality(model, torch.zeros(4, 2), torch.tensor([0, 1, 0, 1]), sample_weight=torch.tensor([1.0, -1, 1, 1]))


def test_calibration_table_bins_and_low_end_error():
    probs = np.array([1e-4] * 1000 + [0.5] * 10)
    labels = np.zeros(1010)
    labels[:2] = 1  # observed 2e-3 where 1e-4 was predicted: relative error 19
    bins, low_ece = calibration_table(labels, probs)
    assert [b.count for b in bins] == [1000, 10]
    assert low_ece == pytest.approx(19.0)


def test_value_kappa_weights_by_natural_and_equals_identity_under_uniform():
    scores = torch.tensor([[0.1, 0.2, 0.4, 0.3]])
    natural = torch.tensor([0.7, 0.1, 0.1, 0.1], dtype=torch.float64)
    q = mixture_proposal(scores, epsilon=0.1, kappa="value", natural=natural)
    shaped = natural * scores[0].double() / (natural * scores[0].double()).sum()  # P V / U
    torch.testing.assert_close(q[0], 0.9 * shaped + 0.1 * natural)
    torch.testing.assert_close(mixture_proposal(scores, epsilon=0.1, kappa="value"),
                               mixture_proposal(scores, epsilon=0.1, kappa="identity"))


def test_gate_ratio_uses_natural_where_no_candidate_is_decisive():
    scores = torch.tensor([[0.10, 0.11, 0.12, 0.10], [0.01, 0.01, 0.01, 0.50]])
    q = mixture_proposal(scores, epsilon=0.1, kappa="value", gate_ratio=2.0)
    torch.testing.assert_close(q[0], torch.full((4,), 0.25, dtype=torch.float64))  # max / mean = 1.1
    assert float(q[1, 3]) > 0.5  # max / mean = 3.8: decisive
    config = ProposalConfig(epsilon=0.1, kappa="value", gate_ratio=2.0)
    fused = draw_uniform_natural(scores, config, episode_log_weight=torch.zeros(2),
                                 generator=torch.Generator().manual_seed(0))
    reference = sample_proposal(config.proposal(scores), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(fused.index, reference.index)
    torch.testing.assert_close(fused.log_step_weight, reference.log_step_weight)
    with pytest.raises(ValueError, match="gate_ratio"):
        ProposalConfig(kappa="value", gate_ratio=0.5)


def test_sequential_failure_rate_below_min_failures_gives_the_gamma_interval_and_covers():
    """An episode cap that stops a run with fewer than min_failures failures: the mid-p gamma interval, which
    covers Bernoulli(0.017) at 160 episodes in 93-99.5% of 1,000 replications (measured 97.5%; the normal
    interval 93.6%, with [0, 0] for every run without a failure)."""
    from torchrl_crit.core.estimate import gamma_midp_interval

    rng = np.random.default_rng(1)
    covered = 0
    for _ in range(1000):
        seq = SequentialFailureRate(rel_half_width=0.2, min_failures=10, max_episodes=160)
        failed = rng.random(160) < 0.017
        seq.update(torch.from_numpy(failed), torch.zeros(160))
        est = seq.estimate()
        covered += est.low <= 0.017 <= est.high
        if failed.sum() < 10:  # (10 or more: the normal interval, as before)
            assert (est.low, est.high) == gamma_midp_interval(failed.astype(float), np.ones(160))
    assert 0.93 <= covered / 1000 <= 0.995, covered


def test_sequential_failure_rate_stops_and_covers():
    """Sequential stopping at 20% on Bernoulli(0.05) Monte Carlo data: coverage near 95%."""
    rng = np.random.default_rng(0)
    covered, sizes = 0, []
    for _ in range(300):
        seq = SequentialFailureRate(rel_half_width=0.2, min_failures=10)
        while not seq.done:
            seq.update(torch.from_numpy(rng.random(100) < 0.05), torch.zeros(100))
        est = seq.estimate()
        covered += est.low <= 0.05 <= est.high
        sizes.append(est.n)
        assert 0.0 <= est.low <= est.high <= 1.0
    assert 0.91 <= covered / 300 <= 0.985
    expected = 1.96**2 * 0.95 / (0.05 * 0.04)  # ~1,825 episodes for +-20%
    assert 0.7 * expected < np.median(sizes) < 1.3 * expected
    with pytest.raises(ValueError, match="rel_half_width"):
        SequentialFailureRate(rel_half_width=0.0)
    with pytest.raises(ValueError, match="rel_half_width"):
        SequentialFailureRate(rel_half_width=-0.1)


def test_min_episodes_keeps_the_rule_from_stopping_before_the_rare_heavy_failures():
    """W F = 0.016 in half the episodes (0.008 of mu = 0.01) and 1 in 0.2% (the other 0.002: rare failures a
    proposal underrates): the rule stops at ~100 episodes, mostly before any heavy one, and its CIs miss;
    a pilot of 2,000 episodes (relative variance 20.3 -> ~1,950 for 20%) restores the coverage."""
    rng = np.random.default_rng(0)
    mu = 0.5 * 0.016 + 0.002 * 1.0
    coverage, sizes = {}, {}
    for min_episodes in (0, 2000):
        covered, n = 0, []
        for _ in range(300):
            seq = SequentialFailureRate(rel_half_width=0.2, min_failures=10, min_episodes=min_episodes)
            while not seq.done:
                u = rng.random(100)
                weight = np.where(u < 0.002, 1.0, 0.016)
                failed = (u < 0.002) | (u > 0.5)
                seq.update(torch.from_numpy(failed), torch.from_numpy(np.log(weight)))
            est = seq.estimate()
            covered += est.low <= mu <= est.high
            n.append(est.n)
        coverage[min_episodes], sizes[min_episodes] = covered / 300, np.median(n)
    assert sizes[0] < 300 and sizes[2000] >= 2000, sizes
    # measured at seed 0: 0.50 without (median stop 100-200 episodes), 0.90 with the pilot (skewness keeps it
    # below 0.95 at 2,000 episodes)
    assert coverage[0] <= 0.6 and coverage[2000] >= 0.85, coverage
    with pytest.raises(ValueError, match="min_episodes must be an int >= 0"):
        SequentialFailureRate(min_episodes=-1)
    with pytest.raises(ValueError, match="exceeds max_episodes"):
        SequentialFailureRate(min_episodes=500, max_episodes=100)


# -- the pendulum domain and the evaluator (TorchRL) ------------------------------------------
@pytest.fixture(scope="module")
def domain():
    from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain

    return PendulumDomain(PendulumConfig(push_scale=40.0))


def test_pendulum_env_specs_and_partial_reset(domain):
    from torchrl.envs.utils import check_env_specs

    env = domain.make_env(domain.make_criticality_model(), num_envs=5, seed=0)
    check_env_specs(env)
    data = env.rollout(60, domain.make_baseline_policy(), break_when_any_done=False)
    assert data.shape == (5, 60)
    assert bool(data["next", "done"].squeeze(-1).any(-1).all())  # the horizon (40) truncates every row


def test_pendulum_torchrl_env_matches_the_monte_carlo_truth(domain):
    from torchrl_crit.domains.pendulum import monte_carlo_failure_rate
    from torchrl_crit.evaluate.evaluator import evaluate_failure_rate

    failures, n = monte_carlo_failure_rate(domain.config, 200_000, seed=3)
    truth = failures / n
    result = evaluate_failure_rate(lambda s: domain.make_base_env(s, num_envs=1000), domain.make_baseline_policy(),
                                   None, max_episodes=3000, rel_half_width=1e-9, seed=5, progress=False)
    est = result.estimate
    assert result.episodes == 3000 and result.stopped_by == "max_episodes"
    assert abs(est.rate - truth) < 3.5 * math.sqrt(truth * (1 - truth) / 3000)
    assert result.scoring_seconds >= 0 and result.simulation_seconds > 0


def test_exact_outcomes_take_torchrl_policies_on_common_random_numbers(domain):
    """The loop's exact MC: a TorchRL actor acts as its function would, episodes depend on the seed only,
    and a routed policy with tau = 1 / tau = 0 reproduces the base / finetuned outcomes episode by episode."""
    from torchrl_crit.domains.pendulum import monte_carlo_outcomes
    from torchrl_crit.modules import RoutedPolicy

    torch.manual_seed(0)
    base = domain.make_actor((8,))  # zero last layer: the PD controller
    tuned = domain.make_actor((8,))
    with torch.no_grad():
        tuned.module[0].module[0][-1].bias.copy_(torch.tensor([-0.5, 0.0]))  # a constant residual: loc = -0.5
    fn = lambda o: torch.tanh(torch.full((o.shape[0],), -0.5))  # noqa: E731  the same policy as a function
    n = 20_000
    zero = monte_carlo_outcomes(domain.config, n, seed=11)
    assert torch.equal(monte_carlo_outcomes(domain.config, n, policy=base, seed=11), zero)
    moved = monte_carlo_outcomes(domain.config, n, policy=tuned, seed=11)
    assert torch.equal(monte_carlo_outcomes(domain.config, n, policy=fn, seed=11), moved)
    assert not torch.equal(moved, zero) and moved.numel() == n
    assert not torch.equal(monte_carlo_outcomes(domain.config, n, seed=12), zero)
    crit = domain.make_criticality_model()
    for tau, expected in ((1.0, zero), (0.0, moved)):  # fewer episodes: the first ones of the same seed
        got = domain.exact_outcomes(RoutedPolicy(base, tuned, tau=tau), 2000, seed=11, criticality=crit)
        assert torch.equal(got, expected[:2000]), tau


def test_evaluator_rejects_bad_input(domain):
    from torch import nn

    from torchrl_crit.domains.pendulum import PendulumEnv
    from torchrl_crit.evaluate.evaluator import evaluate_failure_rate

    policy = domain.make_baseline_policy()
    make_env = lambda s: domain.make_base_env(s, num_envs=8)  # noqa: E731
    with pytest.raises(ValueError, match="rel_half_width"):
        evaluate_failure_rate(make_env, policy, None, rel_half_width=0.0, progress=False)
    with pytest.raises(ValueError, match="ApplyPerturbation"):
        evaluate_failure_rate(lambda s: PendulumEnv(domain.config, 8, seed=s), policy, None, progress=False)

    class NaNModel(nn.Module):
        in_features = 5

        def forward(self, x):
            return torch.full(x.shape[:-1], math.nan)

    with pytest.raises(ValueError, match="NaN"):
        evaluate_failure_rate(make_env, policy, NaNModel(), in_keys=domain.crit_state_keys, progress=False)


def test_stressed_proxy_tilts_each_dimension_as_declared():
    """P' = P^T exp(tilt |a| / max|a| + sum_d (lin_d a_d + abs_d |a_d|) / max_k |a_kd|), normalised; checked values."""
    from torchrl_crit.core.space import PerturbationSpace
    from torchrl_crit.evaluate.value_fit import ValueFitConfig, _stressed

    candidates = torch.tensor([[-2.0, 0.5], [0.0, -1.0], [2.0, 1.0]])
    natural = torch.tensor([0.5, 0.3, 0.2])
    space = PerturbationSpace(candidates, natural=natural)
    # dimension 0 scaled by 2, dimension 1 by 1: scaled = [[-1, .5], [0, -1], [1, 1]]
    proxy = _stressed(space, 0.5, 0.0, [1.0, 0.0], [0.0, 2.0]).natural_probs().double()
    logits = 0.5 * natural.double().log() + torch.tensor([-1.0 + 1.0, 0.0 + 2.0, 1.0 + 2.0], dtype=torch.float64)
    torch.testing.assert_close(proxy, torch.softmax(logits, 0))
    # the norm tilt alone, as before the per-dimension tilts
    norm_only = _stressed(space, 1.0, 3.0).natural_probs().double()
    norms = candidates.double().norm(dim=-1)
    expected = natural.double() * torch.exp(3.0 * norms / norms.max())
    torch.testing.assert_close(norm_only, expected / expected.sum())
    # nothing given: P itself
    torch.testing.assert_close(_stressed(space, 1.0).natural_probs().double(), natural.double())
    with pytest.raises(ValueError, match="proxy_abs_tilt has 3 entries.*2 dimensions"):
        _stressed(space, 1.0, 0.0, None, [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="proxy_linear_tilt must be a non-empty list"):
        ValueFitConfig(proxy_linear_tilt=[math.inf, 0.0])
    assert ValueFitConfig(proxy_abs_tilt=[1, 2]).proxy_abs_tilt == [1.0, 2.0]


def test_proxy_relevance_is_an_unbiased_is_estimate_of_the_rate_under_p():
    """Episodes of 3 draws from P' (P'(1) = 0.8, P uniform); failure = three 1s (mu = 1/8 under P)."""
    from tensordict import TensorDict

    from torchrl_crit.core.space import PerturbationSpace
    from torchrl_crit.evaluate.value_fit import _proxy_relevance

    candidates = torch.tensor([[0.0], [1.0]])
    space = PerturbationSpace(candidates, natural=torch.tensor([0.5, 0.5]))
    proxy = PerturbationSpace(candidates, natural=torch.tensor([0.2, 0.8]))
    # concrete values: episode 0 = (1, 1, 1) fails, W = (0.5 / 0.8)^3; episode 1 = (0, 1, 0) does not
    steps = TensorDict({"perturbation_index": torch.tensor([1, 1, 1, 0, 1, 0]),
                        "episode": torch.tensor([0, 0, 0, 1, 1, 1])}, [6])
    out = _proxy_relevance(steps, torch.tensor([True, False]), space, proxy)
    assert out["proxy_is_rate"] == pytest.approx(0.5 * (0.5 / 0.8) ** 3)
    assert out["proxy_failure_ess"] == pytest.approx(1.0)
    # unbiased: 400 replications of 200 episodes, the mean within 4 standard errors of 1/8
    generator = torch.Generator().manual_seed(0)
    estimates = []
    for _ in range(400):
        draws = (torch.rand(200, 3, generator=generator) < 0.8).long()
        steps = TensorDict({"perturbation_index": draws.reshape(-1),
                            "episode": torch.arange(200).repeat_interleave(3)}, [600])
        estimates.append(_proxy_relevance(steps, draws.all(-1), space, proxy)["proxy_is_rate"])
    estimates = torch.tensor(estimates, dtype=torch.float64)
    assert abs(estimates.mean().item() - 0.125) < 4 * estimates.std().item() / 20


@pytest.mark.slow
def test_value_fit_and_is_evaluation_cover_the_truth_at_tiny_scale():
    """The whole procedure at mu ~ 2e-3: proxy + one guided refit, then sequential IS to 30%."""
    from torchrl_crit.domains.pendulum import (
        PendulumConfig,
        PendulumDomain,
        monte_carlo_failure_rate,
    )
    from torchrl_crit.evaluate.evaluator import evaluate_failure_rate
    from torchrl_crit.evaluate.value_fit import ValueFitConfig, fit_value_criticality

    domain = PendulumDomain(PendulumConfig(push_scale=20.0))
    failures, n = monte_carlo_failure_rate(domain.config, 2_000_000, seed=0)
    truth = failures / n
    policy = domain.make_baseline_policy()
    make_env = lambda s: domain.make_base_env(s, num_envs=100)  # noqa: E731
    fitted = fit_value_criticality(make_env, policy, domain.make_criticality_model(),
                                   ValueFitConfig(proxy_episodes=200, rounds=1, round_episodes=200),
                                   in_keys=domain.crit_state_keys, seed=1, progress=False)
    assert fitted.episodes == 400 and fitted.rounds[1]["failures"] > 0
    result = evaluate_failure_rate(make_env, policy, fitted.model, in_keys=domain.crit_state_keys,
                                   rel_half_width=0.3, max_episodes=5000, seed=7, progress=False)
    est = result.estimate
    # the pipeline, not the efficiency or the coverage (studies/is_efficiency/is_efficiency.py measures
    # those over 200 replications): the guided evaluation draws failing episodes far more often
    # than P does, and weights them below 1
    assert result.stopped_by in ("half_width", "max_episodes") and 0.0 < est.rate < 1.0
    assert result.failures / result.episodes > 10 * truth
    assert result.max_weight_share < 1.0


def _stressed_chain_transitions(episodes: int, *, seed: int):
    """Steps of the chain under a stressed natural P' ~ P^0.3 (failures common), for value iteration."""
    from torchrl_crit.core.criticality.value import BootstrapTransitions

    stressed = NATURAL.pow(0.3) / NATURAL.pow(0.3).sum()
    gen = torch.Generator().manual_seed(seed)
    x = torch.full((episodes,), START, dtype=torch.long)
    failed = torch.zeros(episodes, dtype=torch.bool)
    rows = []
    for t in range(HORIZON):
        alive = ~failed
        a = torch.multinomial(stressed, episodes, replacement=True, generator=gen)
        nxt = (x + STEPS[a].long()).clamp(0, LEVEL)
        now_failed = nxt >= LEVEL
        rows.append((torch.stack([torch.full((episodes,), (HORIZON - t) / HORIZON), x / LEVEL, STEPS[a]], -1)[alive],
                     torch.stack([torch.full((episodes,), (HORIZON - t - 1) / HORIZON), nxt / LEVEL], -1)[alive],
                     now_failed[alive], (now_failed | (t == HORIZON - 1))[alive]))
        x = torch.where(alive, nxt, x)
        failed |= now_failed
    return BootstrapTransitions(*(torch.cat(column).float() if i < 2 else torch.cat(column)
                                  for i, column in enumerate(zip(*rows, strict=True))))


@pytest.mark.slow
def test_value_iteration_on_stressed_episodes_gives_a_near_zero_variance_proposal():
    """V fitted by bootstrapping on stressed-P steps (no likelihood ratios) drives q: W 1_fail has relvar < 0.05."""
    from torchrl_crit.core.criticality.models import CriticalityMLP
    from torchrl_crit.core.criticality.value import fit_value_by_bootstrapping

    torch.manual_seed(0)
    transitions = _stressed_chain_transitions(4000, seed=3)
    model = CriticalityMLP(3, (64, 64), head="logit", activation="silu")
    history = fit_value_by_bootstrapping(model, STEPS[:, None], NATURAL, transitions, iterations=40,
                                         epochs=5, lr=3e-3, seed=0)
    assert len(history) == 40
    value, fail_at = exact_value()
    mu = float(fail_at[0, START])
    with torch.no_grad():  # the fitted V as a table over (t, x, a) for the chain runner
        t, x, a = torch.meshgrid(torch.arange(HORIZON), torch.arange(LEVEL + 1), torch.arange(len(STEPS)), indexing="ij")
        inputs = torch.stack([(HORIZON - t) / HORIZON, x / LEVEL, STEPS[a]], -1).float()
        fitted = torch.sigmoid(model(inputs.reshape(-1, 3))).reshape(t.shape).double()
    start_values = fitted[0, START]
    torch.testing.assert_close((NATURAL * start_values).sum().item(), mu, rtol=0.5, atol=0)  # U(s0): the right size
    mean, se, relative_variance = chain_estimates(fitted, mu)
    assert abs(mean - mu) < 4 * se + 1e-12  # unbiased whatever V is
    assert relative_variance < 0.05, relative_variance


def test_sampled_value_targets_are_unbiased_and_the_sampled_fit_matches_the_exact_one():
    """Targets from m draws of P average to the exact sum (z-test over replications); fits agree."""
    from torchrl_crit.core.criticality.models import CriticalityMLP
    from torchrl_crit.core.criticality.value import (
        bootstrapped_value_targets,
        fit_value_by_bootstrapping,
    )

    torch.manual_seed(0)
    transitions = _stressed_chain_transitions(300, seed=5)
    model = CriticalityMLP(3, (16,), head="logit")
    with torch.no_grad():
        model.head.bias.fill_(-1.0)
    exact = bootstrapped_value_targets(model, STEPS[:, None], NATURAL, transitions)
    generator = torch.Generator().manual_seed(1)
    draws = torch.stack([bootstrapped_value_targets(model, STEPS[:, None], NATURAL, transitions, candidate_samples=2,
                                                    generator=generator) for _ in range(400)])
    live = ~transitions.ended
    assert (draws[:, ~live] == exact[~live]).all()  # ended steps: the outcome, no sampling
    z = (draws[:, live].mean(0) - exact[live]) / (draws[:, live].std(0) / 400 ** 0.5 + 1e-12)
    assert z.abs().mean() < 1.0 and z.abs().max() < 5.0, (z.abs().mean(), z.abs().max())  # E|N(0,1)| = 0.80
    assert draws[:, live].std(0).max() > 0  # the targets do vary: they are sampled
    with pytest.raises(ValueError, match="candidate_samples"):
        bootstrapped_value_targets(model, STEPS[:, None], NATURAL, transitions, candidate_samples=0)
    # the whole fit: sampled targets (m = 2 of 4 candidates) reach the exact fit's U(s0)
    fits = []
    for samples in (None, 2):
        torch.manual_seed(0)
        fitted = CriticalityMLP(3, (32, 32), head="logit", activation="silu")
        fit_value_by_bootstrapping(fitted, STEPS[:, None], NATURAL, _stressed_chain_transitions(2000, seed=3),
                                   iterations=30, epochs=3, seed=0, candidate_samples=samples)
        with torch.no_grad():
            start = torch.stack([torch.ones(len(STEPS)), torch.full((len(STEPS),), START / LEVEL), STEPS], -1)
            fits.append(float((NATURAL * torch.sigmoid(fitted(start.float()).reshape(-1)).double()).sum()))
    _, fail_at = exact_value()
    mu = float(fail_at[0, START])
    # (this small fit, 30 sweeps of a 32-wide net, lands within 5x of the truth; the slow test above
    # shows what a full fit reaches) the sampled fit is the exact one's to 30%
    assert fits[1] == pytest.approx(fits[0], rel=0.3) and mu / 5 < fits[1] < 5 * mu, (fits, mu)


def test_value_iteration_rejects_transitions_without_a_failure():
    from torchrl_crit.core.criticality.models import CriticalityMLP
    from torchrl_crit.core.criticality.value import BootstrapTransitions, fit_value_by_bootstrapping

    steps = BootstrapTransitions(torch.zeros(4, 3), torch.zeros(4, 2), torch.zeros(4, dtype=torch.bool),
                                 torch.tensor([False, False, False, True]))
    with pytest.raises(ValueError, match="no failing step"):
        fit_value_by_bootstrapping(CriticalityMLP(3, (4,), head="logit"), STEPS[:, None], NATURAL, steps)


@pytest.mark.slow
def test_is_efficiency_benchmark_small_version_beats_monte_carlo(tmp_path):
    """``studies/is_efficiency/is_efficiency.py`` at mu ~ 1e-3, a few replications: the CI's small version."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "studies" / "is_efficiency" / "is_efficiency.py"
    out = tmp_path / "results.json"
    cmd = [sys.executable, str(script), "--failure-rate", "1e-3", "--push-scale", "18.92", "--truth-episodes",
           "1000000", "--fits", "2", "--replications", "1", "--seed", "0", "--proxy-episodes", "200", "--rounds", "1",
           "--round-episodes", "200", "--bootstrap-iterations", "25", "--out", str(out)]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env={**__import__("os").environ,
                                                                                  "OMP_NUM_THREADS": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    results = json.loads(out.read_text())
    for key in ("truth_rate", "truth_episodes", "mc_episodes_20pct", "is_episodes_20pct_median", "gain", "coverage",
                "replications", "wall_s_mc_per_episode", "wall_s_is_per_episode"):
        assert key in results, key
    truth = results["truth_rate"]
    assert 5e-4 < truth < 2e-3 and results["replications"] == 2 and results["fits"] == 2
    assert results["gain"] > 10  # fit budget included
    assert all(truth / 2 < run["rate"] < 2 * truth for run in results["runs"])
    # two independent fits (their own seeds and initial weights), each with its own evaluation streams
    first, second = results["per_fit"]
    assert first["seed"] != second["seed"] and first["fit_rounds"] != second["fit_rounds"]
    assert [run["fit"] for run in results["runs"]] == [0, 1]
    assert all(0.0 <= fit["coverage"] <= 1.0 and fit["gain"] > 10 for fit in results["per_fit"])
    assert results["command"].startswith("studies/is_efficiency/is_efficiency.py --failure-rate 1e-3")


@pytest.mark.slow
def test_crit_eval_cli_fits_evaluates_and_writes_the_result(tmp_path):
    """``crit-eval`` on the pendulum recipe: a fresh V fit (counted), IS to the half-width, JSON; and --mc."""
    import json

    from torchrl_crit.evaluate.cli import run

    small = ["evaluation.fit.proxy_episodes=100", "evaluation.fit.rounds=1", "evaluation.fit.round_episodes=100",
             "evaluation.fit.bootstrap_iterations=10", "evaluation.rel_half_width=0.5", "evaluation.max_episodes=2000",
             "+evaluation.hidden=[16,16]"]
    out = run(["--recipe", "pendulum", "--out", str(tmp_path / "is.json"), "--no-progress",
                "--save-criticality", str(tmp_path / "v.pt"), *small])
    saved = json.loads((tmp_path / "is.json").read_text())
    assert saved["method"] == "is" and saved["fit"]["episodes"] == 200
    assert saved["total_episodes"] == saved["episodes"] + 200 == out["total_episodes"]
    for key in ("estimate", "failures", "ess", "max_weight_share", "scoring_seconds", "simulation_seconds"):
        assert key in saved, key
    assert 0.0 < saved["estimate"]["rate"] < 0.1 and (tmp_path / "v.pt").exists()
    assert not Path(saved["recipe"]).is_absolute() or not Path(saved["recipe"]).is_relative_to(Path.cwd())
    from torchrl_crit.core.fit import load_criticality

    widths = [m.out_features for m in load_criticality(tmp_path / "v.pt")[0].modules() if isinstance(m, torch.nn.Linear)]
    assert widths[:2] == [16, 16]  # evaluation.hidden: the value model's widths
    again = run(["--recipe", "pendulum", "--criticality", str(tmp_path / "v.pt"), "--no-progress", *small])
    assert again["fit"]["episodes"] == 0 and again["method"] == "is"  # a saved V: nothing spent fitting
    mc = run(["--recipe", "pendulum", "--mc", "--no-progress", "evaluation.max_episodes=300"])
    assert mc["method"] == "mc" and mc["episodes"] == 300 and mc["stopped_by"] == "max_episodes"
    with pytest.raises(SystemExit):
        run(["--recipe", "pendulum", "--mc", "--criticality", str(tmp_path / "v.pt")])


def test_crit_eval_exits_0_after_a_run_and_2_on_bad_input(tmp_path, capsys):
    """The console script's status: a script checking it sees success as success; one summary line on stdout."""
    import subprocess
    import sys

    from torchrl_crit.evaluate.cli import main

    assert main(["--recipe", "pendulum", "--mc", "--no-progress", "evaluation.max_episodes=100"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("failure rate ") and len(out) == 2 and "--out FILE" in out[1]
    assert main(["--recipe", "pendulum", "--mc", "--policy", str(tmp_path / "missing.pt")]) == 2
    assert "no policy checkpoint" in capsys.readouterr().err
    bad = subprocess.run([sys.executable, "-m", "torchrl_crit.evaluate.cli", "--recipe", "pendulum", "--mc",
                          "--policy", str(tmp_path / "missing.pt")], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "no policy checkpoint" in bad.stderr and "Traceback" not in bad.stderr


def test_crit_eval_one_deviation_with_its_own_fitting_proposal(tmp_path):
    """``crit-eval`` with a one-deviation evaluation proposal and per-step fitting rounds (as go2's one_deviation.yaml)."""
    from torchrl_crit.evaluate.cli import run as main

    small = ["evaluation.fit.proxy_episodes=100", "evaluation.fit.rounds=1", "evaluation.fit.round_episodes=100",
             "evaluation.fit.bootstrap_iterations=10", "evaluation.rel_half_width=0.5", "evaluation.max_episodes=1000",
             "+evaluation.hidden=[16,16]"]
    one_deviation = ["evaluation.proposal.kappa=value_excess", "evaluation.proposal.gate_ratio=null",
                     "+evaluation.proposal.deviation_steps=40", "+evaluation.fit.proposal.kappa=value",
                     "+evaluation.fit.proposal.epsilon=0.05", "+evaluation.fit.proposal.gate_ratio=2.0"]
    out = main(["--recipe", "pendulum", "--no-progress", *small, *one_deviation])
    assert out["fit"]["episodes"] == 200 and out["episodes"] > 0
    assert 0.0 < out["estimate"]["rate"] < 0.1 and out["max_weight_share"] < 1.0
    with pytest.raises(SystemExit, match="evaluation.fit.proposal has unknown keys"):
        main(["--recipe", "pendulum", "--no-progress", *small, "+evaluation.fit.proposal.kapa=value"])
    with pytest.raises(SystemExit, match="deviation_steps must be an int"):
        main(["--recipe", "pendulum", "--no-progress", *small, "+evaluation.proposal.deviation_steps=0"])


def test_crit_eval_rejects_a_policy_of_another_recipe(tmp_path):
    import torch

    from torchrl_crit.evaluate.cli import run as main

    torch.save({"actor": {"weight": torch.zeros(3)}}, tmp_path / "other.pt")  # (main -> status 2; run raises)
    with pytest.raises(SystemExit, match=r"is not an actor of this env with env.actor_hidden=\[32, 32\]"):
        main(["--recipe", "pendulum", "--policy", str(tmp_path / "other.pt"), "--mc", "--no-progress"])
    with pytest.raises(SystemExit, match="no policy checkpoint"):
        main(["--recipe", "pendulum", "--policy", str(tmp_path / "missing.pt"), "--mc", "--no-progress"])
    # a proxy round without a failure (the natural push scale, 20 episodes): exit with what to change
    with pytest.raises(SystemExit, match="proxy round had no failure in 20 episodes.*proxy_episodes"):
        main(["--recipe", "pendulum", "--no-progress", "env.push_scale=1.0", "evaluation.fit.proxy_episodes=20",
              "evaluation.batch=20"])


def _shipped_pendulum_baseline(env_choice):
    """``(recipe folder, PendulumConfig, baseline actor)`` of the pendulum recipe's ``env=<env_choice>`` (validated)."""
    from hydra import compose, initialize_config_dir

    from torchrl_crit.config.recipes import recipe_path
    from torchrl_crit.config.schema import validate_recipe_config
    from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain

    folder = recipe_path("pendulum")
    with initialize_config_dir(config_dir=str(folder), version_base=None):
        cfg = compose(config_name="config", overrides=[f"env={env_choice}"])
    validate_recipe_config(cfg, folder)
    config = PendulumConfig(**{k: v for k, v in cfg.env.items() if k in PendulumConfig.__dataclass_fields__})
    actor = PendulumDomain(config).make_actor(tuple(cfg.env.actor_hidden))
    actor.load_state_dict(torch.load(folder / cfg.env.baseline, weights_only=True)["actor"])
    return folder, config, actor


def test_the_weak_pendulum_baseline_is_the_reversed_linear_residual_and_fails_10x_more_than_it():
    """env=weak's baseline (train_baseline.py --kind fast_reversed): its deterministic action is the linear
    residual reversed beyond |omega| 0.6, and the reversal is its whole weakness: 10^6 exact episodes at the
    recipe's push give 1,575 failures, the linear residual itself 159, the PD alone 963 (seed 123)."""
    import importlib.util

    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_crit.domains.pendulum import linear_residual, monte_carlo_failure_rate

    folder, config, actor = _shipped_pendulum_baseline("weak")
    spec = importlib.util.spec_from_file_location("pendulum_train_baseline", folder / "train_baseline.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    box = torch.rand(2000, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    states = box * torch.tensor([0.4, 2.0])  # theta in [-0.4, 0.4], omega in [-2, 2]
    away = (states[:, 1].abs() - 0.6).abs() > 0.1  # off the smooth switch
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(TensorDict({"observation": states}, [2000]))["action"].reshape(-1)
        target = script.fast_reversed_residual(states, 0.6)
        error = (action - target)[away].abs()
        # measured: mean 0.012, 99th percentile 0.114 (the MLP rounds the clip's kinks); the signs agree
        assert error.mean() < 0.02 and error.quantile(0.99) < 0.15 and ((action * target)[away] >= 0).float().mean() > 0.99
        weak, _ = monte_carlo_failure_rate(config, 1_000_000, policy=actor, seed=123)
        linear, _ = monte_carlo_failure_rate(config, 1_000_000, policy=linear_residual, seed=123)
        pd_alone, _ = monte_carlo_failure_rate(config, 1_000_000, seed=123)
    assert abs(weak - 1575) <= 60 and abs(linear - 159) <= 15 and abs(pd_alone - 963) <= 40, (weak, linear, pd_alone)


# -- the pendulum's overcurrent trip (env=trip) -------------------------------------------------
def test_a_motor_held_at_its_limit_trips_after_trip_steps_in_the_env_and_the_truth_alike():
    """From |theta_0| in [0.45, 0.5] the PD alone is saturated (|20 theta| > 6) yet recovers: no failure without the
    protection; with trip_steps=3 every episode fails at step 3, upright (|theta| < fail_angle), in the TorchRL env
    and in monte_carlo_outcomes alike, and the env shows the streak as observation[..., 2] = k / 3."""
    from torchrl.envs.utils import check_env_specs

    from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain, monte_carlo_outcomes

    calm = dict(push_scale=0.0, init_angle=(0.45, 0.5))
    assert not monte_carlo_outcomes(PendulumConfig(**calm), 2048, seed=0).any()
    assert monte_carlo_outcomes(PendulumConfig(**calm, trip_steps=3), 2048, seed=0).all()
    domain = PendulumDomain(PendulumConfig(**calm, trip_steps=3))
    assert domain.observation_dim == 3 and domain.criticality_input_dim == 6
    env = domain.make_env(domain.make_criticality_model(), num_envs=4, seed=0)
    check_env_specs(env)
    data = env.rollout(10, domain.make_baseline_policy())
    assert data.shape == (4, 3) and bool(data["next", "terminated"][:, -1].all())
    torch.testing.assert_close(data["next", "observation"][:, :2, 2], torch.tensor([[1 / 3, 2 / 3]] * 4))
    assert bool((data["next", "observation"][:, -1, 0].abs() < 0.8).all())  # tripped, not fallen
    with pytest.raises(ValueError, match="trip_steps must be a whole number >= 0"):
        PendulumConfig(trip_steps=-1)


def test_pendulum_trip_env_matches_the_monte_carlo_truth():
    from torchrl_crit.domains.pendulum import (
        PendulumConfig,
        PendulumDomain,
        monte_carlo_failure_rate,
    )
    from torchrl_crit.evaluate.evaluator import evaluate_failure_rate

    domain = PendulumDomain(PendulumConfig(push_scale=20.0, trip_steps=3))
    failures, n = monte_carlo_failure_rate(domain.config, 200_000, seed=3)
    truth = failures / n
    assert 0.02 < truth < 0.5  # trips common here: the check has power
    result = evaluate_failure_rate(lambda s: domain.make_base_env(s, num_envs=1000), domain.make_baseline_policy(),
                                   None, max_episodes=3000, rel_half_width=1e-9, seed=5, progress=False)
    assert abs(result.estimate.rate - truth) < 3.5 * math.sqrt(truth * (1 - truth) / 3000)


def test_the_trip_baseline_is_the_linear_residual_blind_to_the_streak_and_easing_off_fixes_it():
    """env=trip's baseline (train_baseline.py --kind trip_unaware): the linear residual whatever the streak;
    10^6 exact episodes at the recipe's push give ~1,199 failures (the linear residual itself 1,184), and the
    residual that eases off (acts against the PD) on the step before a trip 38: the weakness is the trip."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_crit.domains.pendulum import linear_residual, monte_carlo_failure_rate

    _, config, actor = _shipped_pendulum_baseline("trip")
    assert config.trip_steps == 5 and config.push_scale == 15.0
    box = torch.rand(2000, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    streak = torch.randint(0, config.trip_steps, (2000, 1), generator=torch.Generator().manual_seed(1))
    states = torch.cat([box * torch.tensor([0.3, 1.5]), streak / config.trip_steps], -1)

    def eases_off(observation):
        last = observation[:, 2] >= (config.trip_steps - 1) / config.trip_steps - 1e-6  # one step from a trip
        pd = -config.kp * observation[:, 0] - config.kd * observation[:, 1]
        return torch.where(last, torch.sign(-pd), linear_residual(observation))

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(TensorDict({"observation": states}, [2000]))["action"].reshape(-1)
        error = (action - linear_residual(states)).abs()
        assert error.mean() < 0.03 and error.quantile(0.99) < 0.2, (error.mean(), error.quantile(0.99))
        baseline, _ = monte_carlo_failure_rate(config, 1_000_000, policy=actor, seed=123)
        fixed, _ = monte_carlo_failure_rate(config, 1_000_000, policy=eases_off, seed=123)
    assert abs(baseline - 1199) <= 60 and abs(fixed - 38) <= 10, (baseline, fixed)
