"""Failure-rate estimators: unbiasedness, CI coverage, efficiency, paired analysis."""

import math

import numpy as np
import pytest
import torch

from torchrl_crit import failure_rate, mixture_proposal, paired_outcomes, sample_proposal

K = 1000
N_PER_REP = 2000
N_REPS = 1000


def _synthetic_problem():
    """K states, uniform P; 10 critical states fail w.p. 0.1, the rest never: mu = 1e-3."""
    g = torch.Generator().manual_seed(42)
    fail_prob = torch.zeros(K, dtype=torch.float64)
    critical = torch.randperm(K, generator=g)[:10]
    fail_prob[critical] = 0.1
    mu = float(fail_prob.mean())
    # an imperfect criticality model: critical states ~0.3, the rest small noise
    scores = 0.01 * torch.rand(K, generator=g)
    scores[critical] += 0.2 + 0.2 * torch.rand(10, generator=g)
    q = mixture_proposal(scores, epsilon=0.1)
    return fail_prob, mu, q


@pytest.fixture(scope="module")
def replications():
    fail_prob, mu, q = _synthetic_problem()
    g = torch.Generator().manual_seed(7)
    draw = sample_proposal(q, generator=g, num_samples=N_REPS * N_PER_REP)
    index = draw.index.reshape(N_REPS, N_PER_REP)
    log_w = draw.log_step_weight.reshape(N_REPS, N_PER_REP)
    failed = torch.bernoulli(fail_prob[index], generator=g)
    estimates = [
        failure_rate(failed[r], log_w[r], seed=r) for r in range(N_REPS)
    ]
    return mu, q, estimates


def test_problem_has_known_small_mu():
    _, mu, _ = _synthetic_problem()
    assert mu == pytest.approx(1e-3)


def test_is_estimator_unbiased_within_3_sigma(replications):
    mu, _, estimates = replications
    rates = np.array([e.rate for e in estimates])
    sigma = rates.std(ddof=1) / math.sqrt(len(rates))
    assert abs(rates.mean() - mu) < 3 * sigma, (rates.mean(), mu, sigma)


def test_is_ci_coverage_near_nominal(replications):
    mu, _, estimates = replications
    covered = np.mean([e.low <= mu <= e.high for e in estimates])
    assert 0.93 <= covered <= 0.97, covered


def test_is_needs_10x_fewer_samples_than_monte_carlo(replications):
    mu, _, estimates = replications
    rates = np.array([e.rate for e in estimates])
    per_sample_var_is = rates.var(ddof=1) * N_PER_REP
    per_sample_var_mc = mu * (1 - mu)
    ratio = per_sample_var_mc / per_sample_var_is  # samples MC needs per IS sample, same CI width
    assert ratio >= 10, ratio
    # the same from the estimators' own CI widths
    n_is = np.median([e.rollouts_for_relative_half_width(0.2) for e in estimates])
    n_mc = 1.96**2 * (1 - mu) / (0.2**2 * mu)  # normal-approx MC sample size for 20% half-width
    assert n_mc / n_is >= 10, (n_mc, n_is)


def test_monte_carlo_uses_exact_binomial_interval():
    from scipy import stats

    failed = torch.zeros(1000)
    failed[:3] = 1
    est = failure_rate(failed)
    ci = stats.binomtest(3, 1000).proportion_ci(method="exact")
    assert est.method == "monte_carlo" and est.rate == 0.003 and est.ess == 1000
    assert (est.low, est.high) == pytest.approx((ci.low, ci.high))
    zero = failure_rate(torch.zeros(100))
    assert zero.low == 0.0 and zero.high > 0.0  # 0 failures still gives an upper bound


def test_monte_carlo_coverage():
    rng = np.random.default_rng(0)
    mu = 0.02
    covered = [
        (lambda e: e.low <= mu <= e.high)(failure_rate(rng.random(500) < mu)) for _ in range(500)
    ]
    assert np.mean(covered) >= 0.94  # Clopper-Pearson is conservative


def test_is_estimate_concrete_and_ess():
    failed = torch.tensor([1, 0, 1, 0])
    log_w = torch.log(torch.tensor([0.5, 2.0, 0.25, 1.0], dtype=torch.float64))
    est = failure_rate(failed, log_w)
    assert est.rate == pytest.approx((0.5 + 0.25) / 4)
    assert est.ess == pytest.approx((3.75**2) / (0.25 + 4 + 0.0625 + 1))
    assert est.n_failures == 2 and est.method == "importance_sampling"


def test_bootstrap_is_seeded():
    failed = torch.bernoulli(torch.full((500,), 0.1), generator=torch.Generator().manual_seed(0))
    log_w = torch.randn(500, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    a, b = failure_rate(failed, log_w, seed=3), failure_rate(failed, log_w, seed=3)
    assert (a.low, a.high) == (b.low, b.high)


def test_bootstrap_matches_index_resampling():
    """The multinomial-count bootstrap has the distribution of plain index resampling."""
    rng = np.random.default_rng(5)
    values = np.where(rng.random(300) < 0.1, rng.exponential(size=300), 0.0)
    est = failure_rate(values > 0, np.log(np.where(values > 0, values, 1.0)), n_boot=20000)
    boot = values[rng.integers(0, 300, size=(20000, 300))].mean(1)
    low, high = np.quantile(boot, [0.025, 0.975])
    assert est.low == pytest.approx(low, rel=0.05) and est.high == pytest.approx(high, rel=0.05)


@pytest.mark.parametrize(
    "args,kwargs,match",
    [
        (([],), {}, "at least one"),
        (([0, 2, 1],), {}, "0/1"),
        (([0, 1], [0.0]), {}, "one per episode"),
        (([0, 1], [0.0, float("nan")]), {}, "finite"),
        (([0, 1],), {"confidence": 1.5}, "confidence"),
    ],
)
def test_bad_input(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        failure_rate(*args, **kwargs)


def test_paired_outcomes_counts_and_mcnemar():
    a = torch.tensor([1, 1, 1, 1, 1, 1, 0, 0, 0, 1])
    b = torch.tensor([0, 0, 0, 0, 0, 1, 0, 1, 0, 1])
    cmp = paired_outcomes(a, b)
    assert (cmp.fail_to_success, cmp.success_to_fail, cmp.both_failed, cmp.both_succeeded) == (5, 1, 2, 2)
    # exact McNemar: two-sided binomial p of 5 successes in 6 at 1/2 = 14/64
    assert cmp.p_value == pytest.approx(14 / 64)
    assert paired_outcomes(a, a).p_value == 1.0
    with pytest.raises(ValueError, match="equal length"):
        paired_outcomes(a, b[:3])


@pytest.mark.parametrize(("failed", "log_weight"), [([1], [0.0]), ([1, 1], [0.0, 0.0]), ([1, 1, 1], [2.0, 2.0, 2.0])])
def test_is_interval_without_spread_is_everything_a_rate_can_be(failed, log_weight):
    est = failure_rate(torch.tensor(failed), torch.tensor(log_weight, dtype=torch.float64))
    assert (est.low, est.high) == (0.0, 1.0)


def test_gamma_midp_interval_of_a_sample_without_failures_is_an_upper_bound():
    from torchrl_crit.core.estimate import gamma_midp_interval

    log_w = torch.log(torch.linspace(0.5, 2.0, 100, dtype=torch.float64))
    est = failure_rate(torch.zeros(100), log_w, interval="gamma_midp")
    assert (est.low, est.high) == gamma_midp_interval(np.zeros(100), np.exp(log_w.numpy()))
    assert est.low == 0.0 and 0.0 < est.high < 0.1  # not [0, 1], as the bootstrap's "no spread" guard gives


def test_is_interval_stays_inside_zero_one():
    est = failure_rate(torch.tensor([1, 0, 0]), torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64))
    assert 0.0 <= est.low <= est.rate and est.high == 1.0  # the bootstrap's upper end was 1.65


def test_gamma_midp_interval_is_the_poisson_mid_p_interval_with_unit_weights():
    from scipy import stats
    from scipy.optimize import brentq

    from torchrl_crit.core.estimate import gamma_midp_interval

    n, alpha = 200, 0.05
    for k in (0, 1, 3, 10):
        values = np.r_[np.ones(k), np.zeros(n - k)]
        low, high = gamma_midp_interval(values, np.ones(n))

        def mid_p_upper_tail(rate, k=k):  # P(X > k) + P(X = k) / 2, X ~ Poisson(n rate)
            return stats.poisson.sf(k, n * rate) + 0.5 * stats.poisson.pmf(k, n * rate)

        expected_low = 0.0 if k == 0 else brentq(lambda r: mid_p_upper_tail(r) - alpha / 2, 1e-12, 1.0)
        expected_high = brentq(lambda r: mid_p_upper_tail(r) - (1 - alpha / 2), 1e-12, 1.0)
        assert low == pytest.approx(expected_low, abs=1e-9)
        assert high == pytest.approx(expected_high, rel=1e-6)
    with pytest.raises(ValueError, match="one entry per trial"):
        gamma_midp_interval(np.zeros(3), np.ones(4))
    with pytest.raises(ValueError, match="interval must be"):
        failure_rate([0, 1], [0.0, 0.0], interval="wald")


def test_gamma_midp_covers_where_the_bootstrap_misses_unseen_heavy_failures():
    """100 trials; q favours 20 hot configurations (fail 0.5) and misses 200 cold ones (fail 0.02,
    W ~ 1 / eps = 10) that carry 29% of mu = 0.014: most samples hold no cold failure."""
    g = torch.Generator().manual_seed(5)
    fail_prob = torch.zeros(K, dtype=torch.float64)
    order = torch.randperm(K, generator=g)
    fail_prob[order[:20]], fail_prob[order[20:220]] = 0.5, 0.02
    mu = float(fail_prob.mean())
    scores = 0.01 * torch.rand(K, generator=g)
    scores[order[:20]] += 0.5
    q = mixture_proposal(scores, epsilon=0.1)
    reps, n = 400, 100
    draw = sample_proposal(q, generator=g, num_samples=reps * n)
    index, log_w = draw.index.reshape(reps, n), draw.log_step_weight.reshape(reps, n)
    failed = torch.bernoulli(fail_prob[index], generator=g)
    coverage, width = {}, {}
    for kind in ("bootstrap", "gamma_midp"):
        est = [failure_rate(failed[r], log_w[r], interval=kind, seed=r, n_boot=500) for r in range(reps)]
        coverage[kind] = np.mean([e.low <= mu <= e.high for e in est])
        width[kind] = np.mean([e.high - e.low for e in est])
    uniform = torch.bernoulli(torch.full((reps, n), mu, dtype=torch.float64), generator=g)
    uniform_width = np.mean([(e := failure_rate(uniform[r])).high - e.low for r in range(reps)])
    # measured (seed 5, 2026-12-21): bootstrap 0.35, gamma mid-p 0.995 at width 0.047; uniform Clopper-Pearson 0.058
    assert coverage["bootstrap"] < 0.8, coverage
    assert coverage["gamma_midp"] >= 0.95, coverage
    assert width["gamma_midp"] < uniform_width, (width, uniform_width)



def _level_shifted_problem(scale: float = 0.6):
    """2,000 configurations; C puts the failures at x > 0.85 (a logistic edge), the truth is 0.6 C:
    C has the failures' shape but over-rates their level, as the fitted real_robot preset did (+40%)."""
    x = np.random.default_rng(0).random(2000)
    scores = 0.3 / (1 + np.exp(-(x - 0.9) / 0.03))
    q = 0.1 / 2000 + 0.9 * scores / scores.sum()  # the eps-mixture, eps 0.1
    return scores, q, np.minimum(1.0, scale * scores)


def test_calibrated_gamma_midp_covers_at_its_nominal_level_where_the_uncalibrated_over_covers():
    """300 plans of 100 trials from q: the tails calibrated under the family p = c C cover ~95% at about
    half the uncalibrated interval's width, which over-covers (its extra event of the mean weight ~1
    stands for a failure where q rarely looks, and here none is)."""
    from torchrl_crit.core.estimate import calibrated_gamma_midp_interval, gamma_midp_interval

    scores, q, fail_prob = _level_shifted_problem()
    truth, intervals, checked = fail_prob.mean(), {"calibrated": [], "gamma_midp": []}, []
    for rep in range(300):
        rng = np.random.default_rng([1, rep])
        picked = rng.choice(scores.size, 100, p=q)
        weights = 1.0 / (scores.size * q[picked])
        values = weights * (rng.random(100) < fail_prob[picked])
        ci = calibrated_gamma_midp_interval(values, weights, candidate_scores=scores, candidate_proposal=q,
                                            simulations=500, seed=rep)
        intervals["calibrated"].append((ci.low, ci.high))
        checked.append(ci.calibrated)
        intervals["gamma_midp"].append(gamma_midp_interval(values, weights))
    coverage = {k: np.mean([lo <= truth <= hi for lo, hi in v]) for k, v in intervals.items()}
    width = {k: np.mean([hi - lo for lo, hi in v]) for k, v in intervals.items()}
    # measured (1,000 simulations): calibrated 0.96 at width 0.022, uncalibrated 0.987 at 0.041
    assert 0.92 <= coverage["calibrated"] <= 0.985, coverage
    assert coverage["gamma_midp"] >= 0.98, coverage
    assert width["calibrated"] < 0.7 * width["gamma_midp"], width
    assert np.mean(checked) > 0.9  # the model check passes where C has the failures' shape (measured 0.957)


def test_calibrated_gamma_midp_falls_back_where_the_failures_lie_where_c_does_not_look():
    """C knows only the hot edge; a second failure region of the same mass lies where C is ~0, seen through
    the eps share of q with weights ~10. The model check refuses C on the plans that saw a cold failure,
    which then get the uncalibrated interval. (On the 84% of plans that saw none, nothing in the data shows
    the cold region: the calibrated CI covers 0.38 of all plans, the uncalibrated 0.925 through its extra
    event; the price of calibrating under C, studies/trials_coverage/README.md.)"""
    from torchrl_crit.core.estimate import calibrated_gamma_midp_interval

    scores, q, fail_prob = _level_shifted_problem()
    x = np.random.default_rng(0).random(2000)
    cold = (x > 0.2) & (x < 0.35)  # C ~ 0 there
    fail_prob = fail_prob + np.where(cold, fail_prob.sum() / cold.sum(), 0.0)
    truth, covered, refused, cold_seen = fail_prob.mean(), [], [], []
    for rep in range(200):
        rng = np.random.default_rng([2, rep])
        picked = rng.choice(scores.size, 100, p=q)
        weights = 1.0 / (scores.size * q[picked])
        failed = rng.random(100) < fail_prob[picked]
        ci = calibrated_gamma_midp_interval(weights * failed, weights, candidate_scores=scores, candidate_proposal=q,
                                            simulations=300, seed=rep)
        covered.append(ci.low <= truth <= ci.high)
        refused.append(not ci.calibrated)
        cold_seen.append(bool((failed & cold[picked]).any()))
    refused, cold_seen, covered = np.array(refused), np.array(cold_seen), np.array(covered)
    assert cold_seen.sum() >= 20 and refused[cold_seen].mean() > 0.9, (cold_seen.sum(), refused[cold_seen].mean())
    assert refused[~cold_seen].mean() < 0.1  # measured 0.05
    assert covered[cold_seen].mean() >= 0.9  # measured 0.935 (the calibrated CI without the check: 0.87)


def test_calibrated_gamma_midp_refuses_what_is_not_a_model_of_the_failures():
    from torchrl_crit.core.estimate import calibrated_gamma_midp_interval

    scores, q, _ = _level_shifted_problem()
    values, weights = np.zeros(10), np.ones(10)
    with pytest.raises(ValueError, match="one entry per candidate"):
        calibrated_gamma_midp_interval(values, weights, candidate_scores=scores, candidate_proposal=q[:-1])
    with pytest.raises(ValueError, match="failure probabilities in"):
        calibrated_gamma_midp_interval(values, weights, candidate_scores=scores * 10, candidate_proposal=q)
    with pytest.raises(ValueError, match="every candidate_score is 0"):
        calibrated_gamma_midp_interval(values, weights, candidate_scores=0 * scores, candidate_proposal=q)
    with pytest.raises(ValueError, match="q > 0"):
        calibrated_gamma_midp_interval(values, weights, candidate_scores=scores, candidate_proposal=0 * q)
    with pytest.raises(ValueError, match="at least 100"):
        calibrated_gamma_midp_interval(values, weights, candidate_scores=scores, candidate_proposal=q, simulations=10)
    ci = calibrated_gamma_midp_interval(values, weights, candidate_scores=scores, candidate_proposal=q)
    assert ci.low == 0.0 and 0.0 < ci.high < 1.0 and ci.calibrated  # no failure seen: an upper bound, not [0, 1]
    with pytest.raises(ValueError, match="model_check_level"):
        calibrated_gamma_midp_interval(values, weights, candidate_scores=scores, candidate_proposal=q,
                                       model_check_level=1.5)

# -- rate_ratio_interval: the CI of a ratio of two independent estimates (the report's change vs baseline) -------
def test_rate_ratio_interval_covers_the_true_ratio_at_its_nominal_level():
    """Two independent Monte Carlo runs (Clopper-Pearson CIs) at 1% and 2%, 2,000 episodes each: the MOVER
    log-ratio interval covers 1 / 2 in 93.5-98% of 2,000 replications (measured 95.65%; the binomial 3-sigma
    band at 2,000 replications is +-1.5%, and Clopper-Pearson errs high, so does the ratio's CI)."""
    from scipy import stats

    from torchrl_crit import rate_ratio_interval

    rng = np.random.default_rng(0)
    p_num, p_den, n, reps = 0.01, 0.02, 2000, 2000

    def clopper_pearson(k):  # failure_rate's Monte Carlo interval, vectorised over replications
        return {"rate": k / n, "low": np.nan_to_num(stats.beta.ppf(0.025, k, n - k + 1)),
                "high": np.nan_to_num(stats.beta.ppf(0.975, k + 1, n - k), nan=1.0)}

    num, den = clopper_pearson(rng.binomial(n, p_num, reps)), clopper_pearson(rng.binomial(n, p_den, reps))
    assert failure_rate(torch.tensor([1.0] * 20 + [0.0] * (n - 20))).low == pytest.approx(
        clopper_pearson(np.array([20]))["low"][0])  # the same interval as failure_rate's
    covered = 0
    for i in range(reps):
        _, low, high = rate_ratio_interval({k: v[i] for k, v in num.items()}, {k: v[i] for k, v in den.items()})
        covered += low <= p_num / p_den <= high
    assert 0.935 <= covered / reps <= 0.98, covered / reps  # Clopper-Pearson errs high: the ratio's CI too


def test_rate_ratio_interval_concrete_values_and_edges():
    from torchrl_crit import rate_ratio_interval

    # symmetric on the log scale: ln U - ln r = sqrt(2) ln(u / r) for two intervals of the same log half-width
    ratio, low, high = rate_ratio_interval({"rate": 0.01, "low": 0.005, "high": 0.02},
                                           {"rate": 0.02, "low": 0.01, "high": 0.04})
    assert ratio == pytest.approx(0.5) and high == pytest.approx(0.5 * 2 ** math.sqrt(2))
    assert low == pytest.approx(0.5 / 2 ** math.sqrt(2))
    # no failure seen: ratio 0, the conservative [l1 / u2, u1 / l2]
    assert rate_ratio_interval({"rate": 0.0, "low": 0.0, "high": 0.01},
                               {"rate": 0.02, "low": 0.01, "high": 0.04}) == (0.0, 0.0, 1.0)
    assert all(math.isnan(v) for v in rate_ratio_interval({"rate": 0.01, "low": 0.0, "high": 0.02},
                                                          {"rate": 0.0, "low": 0.0, "high": 0.01}))
    with pytest.raises(ValueError, match="low <= rate <= high"):
        rate_ratio_interval({"rate": 0.01, "low": 0.02, "high": 0.03}, {"rate": 0.02, "low": 0.01, "high": 0.04})


def test_rate_ratio_interval_projects_an_is_estimate_above_one_onto_its_clipped_interval():
    """An unnormalised IS estimate can exceed 1 while its interval stops at 1 (seen in the ManiSkill
    recipe's tiny run): the estimate is projected onto [0, 1] instead of raising; other bad input still raises."""
    from torchrl_crit.core.estimate import rate_ratio_interval

    ratio, low, high = rate_ratio_interval({"rate": 0.43, "low": 0.04, "high": 0.82},
                                           {"rate": 3.01, "low": 0.03, "high": 1.0})
    assert ratio == pytest.approx(0.43) and 0 < low < ratio < high
    with pytest.raises(ValueError, match="low <= rate <= high"):
        rate_ratio_interval({"rate": 0.9, "low": 0.04, "high": 0.82}, {"rate": 0.5, "low": 0.3, "high": 0.7})


def test_mean_weight_is_one_in_expectation_and_seldom_flagged_under_a_valid_proposal(replications):
    """E_q[W] = 1: over 1,000 replications the mean weight averages 1 and |z| > 3 fires in few of them."""
    _, _, estimates = replications
    mean_weights = np.array([e.mean_weight for e in estimates])
    sigma = mean_weights.std(ddof=1) / math.sqrt(len(mean_weights))
    assert abs(mean_weights.mean() - 1.0) < 3 * sigma, (mean_weights.mean(), sigma)
    flagged = np.mean([e.mean_weight_off_one() for e in estimates])
    assert flagged <= 0.02, flagged  # a normal z at 3: 0.3% nominal (measured 0.3%: 3 of 1,000)


def test_mean_weight_flags_most_of_the_misses_of_degenerate_per_step_weights():
    """100 tilted per-step draws, a failure they do not cause (mu = 0.5): the product weights degenerate,
    the estimate falls to mu * mean(W) and its CI misses mu; the mean-weight check flags most of those misses
    and few of the covering runs.
    """
    rng = np.random.default_rng(3)
    tilt, n, steps = 0.3, 50, 100  # log W = sum_t (-tilt x_t + tilt^2 / 2) with x_t ~ q = N(tilt, 1): var 9
    flagged, missed = [], []
    for r in range(200):
        x = rng.normal(tilt, 1.0, (n, steps))
        log_w = (-tilt * x + tilt**2 / 2).sum(1)
        failed = rng.random(n) < 0.5
        est = failure_rate(torch.tensor(failed), torch.tensor(log_w), n_boot=200, seed=r)
        flagged.append(est.mean_weight_off_one())
        missed.append(not est.low <= 0.5 <= est.high)
    flagged, missed = np.array(flagged), np.array(missed)
    assert missed.mean() > 0.5, missed.mean()  # the failure the check is for (measured 0.655)
    assert flagged[missed].mean() >= 0.65, flagged[missed].mean()  # measured 0.72
    assert flagged[~missed].mean() <= 0.25, flagged[~missed].mean()  # measured 0.19


def test_mean_weight_concrete_values():
    est = failure_rate(torch.tensor([1, 0, 0, 1]), torch.log(torch.tensor([0.5, 2.0, 1.0, 0.5], dtype=torch.float64)))
    assert est.mean_weight == pytest.approx(1.0)
    assert est.mean_weight_std_error == pytest.approx(np.std([0.5, 2.0, 1.0, 0.5], ddof=1) / 2)
    assert est.mean_weight_z == pytest.approx(0.0) and not est.mean_weight_off_one()
    mc = failure_rate(torch.tensor([1, 0, 0]))
    assert (mc.mean_weight, mc.mean_weight_std_error, mc.mean_weight_z) == (1.0, 0.0, 0.0)
    low = failure_rate(torch.tensor([0, 1]), torch.log(torch.tensor([0.25, 0.25])))  # all equal, not 1
    assert low.mean_weight_z == -math.inf and low.mean_weight_off_one()
    from torchrl_crit import SequentialFailureRate
    seq = SequentialFailureRate(min_failures=1)
    seq.update(torch.tensor([1, 0, 0, 1]), torch.log(torch.tensor([0.5, 2.0, 1.0, 0.5], dtype=torch.float64)))
    assert (seq.estimate().mean_weight, seq.estimate().mean_weight_std_error) == (est.mean_weight,
                                                                                  est.mean_weight_std_error)


def _obstacle_strata(horizon=40, p=1.2e-3, flat_hazard=2e-5, obstacle_hazard=0.09):
    """Episodes of ``horizon`` steps, each an obstacle w.p. ``p``: fail w.p. 1 - (1-a)^(H-K) (1-b)^K.

    Returns the exact rate and the strata K = 0..3 with their probabilities and hazards.
    """
    from scipy import stats

    mu = 1.0 - ((1 - p) * (1 - flat_hazard) + p * (1 - obstacle_hazard)) ** horizon  # exact, K ~ Binom(H, p)
    strata = np.arange(4)
    hazards = 1.0 - (1 - flat_hazard) ** (horizon - strata) * (1 - obstacle_hazard) ** strata
    probs = stats.binom.pmf(strata, horizon, p)
    return mu, probs, hazards, 1.0 - probs.sum()


def test_stratified_rate_is_unbiased_and_its_interval_covers_at_the_nominal_level():
    from torchrl_crit.core.estimate import stratified_failure_rate

    mu, probs, hazards, tail = _obstacle_strata()
    episodes = np.array([2000, 600, 100, 20])  # the flat stratum holds almost no failures
    rng = np.random.default_rng(11)
    estimates, covered = [], 0
    reps = 600
    for rep in range(reps):
        failures = rng.binomial(episodes, hazards)
        est = stratified_failure_rate(failures, episodes, probs, tail_prob=tail, draws=20_000, seed=rep)
        estimates.append(est.rate)
        covered += est.low <= mu <= est.high
    estimates = np.asarray(estimates)
    # unbiased (the tail's ~1e-8 is left out of the point estimate): within 3 se of the truth
    assert abs(estimates.mean() - mu) < 3 * estimates.std(ddof=1) / math.sqrt(reps)
    # the se formula matches the spread across replications
    est = stratified_failure_rate(rng.binomial(episodes, hazards), episodes, probs, tail_prob=tail)
    assert est.std_error == pytest.approx(estimates.std(ddof=1), rel=0.2)
    assert 0.93 <= covered / reps <= 0.975, covered / reps  # binomial sd of the share at 0.95: 0.009


def test_stratified_rate_concrete_values_and_bad_input():
    from torchrl_crit.core.estimate import stratified_failure_rate

    est = stratified_failure_rate([0, 9], [5000, 100], [0.95, 0.05])
    assert est.rate == pytest.approx(0.05 * 0.09) and est.method == "stratified_monte_carlo"
    assert est.std_error == pytest.approx(0.05 * math.sqrt(0.09 * 0.91 / 100))
    assert est.n == 5100 and est.n_failures == 9 and est.low < est.rate < est.high
    # a stratum without failures still widens the interval: its Jeffreys posterior has mass above 0
    without = stratified_failure_rate([9], [100], [1.0])
    assert est.high > 0.05 * without.high
    # unsampled strata add their mass to the upper end only
    tailed = stratified_failure_rate([0, 9], [5000, 100], [0.94, 0.05], tail_prob=0.01)
    posterior = np.random.default_rng(0).beta([0.5, 9.5], [5000.5, 91.5], size=(200_000, 2)) @ [0.94, 0.05]
    assert tailed.low == pytest.approx(np.quantile(posterior, 0.025))
    assert tailed.high == pytest.approx(np.quantile(posterior, 0.975) + 0.01)
    assert tailed.rate == pytest.approx(0.05 * 0.09)
    with pytest.raises(ValueError, match="must be 1"):
        stratified_failure_rate([0, 9], [5000, 100], [0.94, 0.05])
    with pytest.raises(ValueError, match="one entry per stratum"):
        stratified_failure_rate([0], [5000, 100], [0.95, 0.05])
    with pytest.raises(ValueError, match="0 <= failures <= episodes"):
        stratified_failure_rate([0, 101], [5000, 100], [0.95, 0.05])
    with pytest.raises(ValueError, match="confidence"):
        stratified_failure_rate([0], [10], [1.0], confidence=1.0)


def test_failure_rate_refuses_what_it_would_have_got_wrong_silently():
    """Issue #51: an overflowing weight (rate inf), n_boot=0 (IndexError), outcomes not one per episode."""
    import torch

    from torchrl_crit.core.estimate import failure_rate

    failed = torch.tensor([1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="overflows"):
        failure_rate(failed, torch.tensor([800.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match="n_boot must be >= 1"):
        failure_rate(failed, torch.zeros(4), n_boot=0)
    with pytest.raises(ValueError, match=r"one outcome per episode \(shape \[N\] or \[N, 1\]\), got shape \[2, 2\]"):
        failure_rate(failed.reshape(2, 2))
    assert failure_rate(failed.reshape(4, 1)).rate == 0.25  # a column of outcomes is one per episode


def test_grid_says_what_points_per_dim_must_be():
    from torchrl_crit.core.space import PerturbationSpace

    for bad in (2.5, [10, 2.5], "11", True):
        with pytest.raises(TypeError, match="points_per_dim must be a whole number"):
            PerturbationSpace.grid(bad, dims=2)
    assert PerturbationSpace.grid(3, dims=2).num_candidates == 9
