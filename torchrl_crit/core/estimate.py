r"""Failure-rate estimators: importance-sampled with a bootstrap CI, or plain Monte Carlo.

Episodes drawn from the proposal ``q`` with log weights ``log W_i`` give the unbiased estimate

.. math::

    \hat\mu_{IS} = \frac{1}{N} \sum_i W_i \, 1_f(s_i), \qquad
    E_q[\hat\mu_{IS}] = \mu \text{ whenever } q > 0 \text{ where } P > 0,

with a percentile bootstrap confidence interval, or a mid-p gamma interval (``interval="gamma_midp"``:
few failures, few trials), whose tails can be calibrated by simulation under the criticality model
(:func:`calibrated_gamma_midp_interval`). Without weights the estimate is the failure
share with an exact (Clopper-Pearson) binomial interval. Monte Carlo within strata of known
probability (:func:`stratified_failure_rate`) gives a reference for rare rates that one
unstratified run would need tens of thousands of episodes for. Paired outcomes of two policies on the
same seeds are compared with McNemar's exact test.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
from scipy import stats
from scipy.special import gammainc

from torchrl_crit.core.weights import effective_sample_size

__all__ = ["CalibratedInterval", "FailureRateEstimate", "PairedComparison", "SequentialFailureRate",
           "calibrated_gamma_midp_interval",
           "failure_rate", "gamma_midp_interval",
           "paired_outcomes", "rate_ratio_interval", "stratified_failure_rate"]


@dataclass(frozen=True)
class FailureRateEstimate:
    """A failure-rate estimate with its confidence interval.

    Attributes:
        rate: the point estimate ``mu_hat``.
        low: lower end of the confidence interval.
        high: upper end of the confidence interval.
        n: number of episodes.
        ess: Kish effective sample size of the weights (``n`` for Monte Carlo).
        n_failures: number of failed episodes.
        std_error: standard error of ``rate``.
        confidence: confidence level of ``[low, high]``.
        method: ``"importance_sampling"``, ``"monte_carlo"`` or ``"stratified_monte_carlo"``.
        mean_weight: ``mean(W_i)`` over all episodes, failed or not (1 for Monte Carlo). Under
            ``q`` its expectation is 1; see :attr:`mean_weight_z`.
        mean_weight_std_error: the standard error of ``mean_weight`` (0 for Monte Carlo).
    """

    rate: float
    low: float
    high: float
    n: int
    ess: float
    n_failures: int
    std_error: float
    confidence: float
    method: Literal["importance_sampling", "monte_carlo", "stratified_monte_carlo"]
    mean_weight: float = 1.0
    mean_weight_std_error: float = 0.0

    @property
    def mean_weight_z(self) -> float:
        r"""How many standard errors the mean weight sits from 1, its expectation under any valid proposal.

        .. math::

            E_q[W] = \textstyle\sum_\tau q(\tau) \tfrac{P(\tau)}{q(\tau)} = 1, \qquad
            z = (\bar W - 1) / \widehat{\mathrm{se}}(\bar W)

        A large negative ``z`` is the signature of degenerate weights: the sample has not reached
        the (rare, heavy-weight) episodes that hold the rest of ``P``'s mass, ``1 - mean_weight``,
        so the estimate can be off by as much as that mass and its CI does not show it (where
        failing does not depend on what the proposal tilts, it is low by the factor
        ``mean_weight``). A large positive ``z`` is rare by chance and more often a proposal or
        log-weight bug. ``0`` for Monte Carlo; ``-inf`` / ``inf`` when the weights are all equal
        but not 1. The check has limited power: it cannot see a missing mass below its own
        standard error (a rare regime's missing failures). See Owen, *Monte Carlo theory,
        methods and examples* (2013), ch. 9, on importance-sampling diagnostics.
        """
        if self.mean_weight_std_error > 0:
            return (self.mean_weight - 1.0) / self.mean_weight_std_error
        return 0.0 if math.isclose(self.mean_weight, 1.0, rel_tol=1e-9) else math.copysign(math.inf,
                                                                                          self.mean_weight - 1.0)

    def mean_weight_off_one(self, z: float = 3.0) -> bool:
        """Whether the mean weight is more than ``z`` standard errors from 1 (see :attr:`mean_weight_z`).

        Examples:
            >>> est = failure_rate(torch.tensor([1, 0, 0, 0]), torch.log(torch.tensor([0.1, 0.1, 0.12, 0.09])))
            >>> round(est.mean_weight, 4), est.mean_weight_off_one()  # W averages 0.1, not 1: mass is missing
            (0.1025, True)
        """
        return abs(self.mean_weight_z) > z

    @property
    def half_width(self) -> float:
        """Half the width of the confidence interval."""
        return 0.5 * (self.high - self.low)

    def rollouts_for_relative_half_width(self, target: float = 0.2) -> float:
        r"""Episodes needed for a CI half-width of ``target * rate`` (width shrinks as 1/sqrt(n)).

        .. math::

            n^* = n \,(h / (\text{target} \cdot \hat\mu))^2

        Returns ``inf`` when the estimate is zero.
        """
        if self.rate <= 0:
            return math.inf
        return self.n * (self.half_width / (target * self.rate)) ** 2

    def as_dict(self) -> dict[str, Any]:
        """Plain-data view (for JSON records)."""
        return asdict(self)


def _bootstrap_weighted_mean(
    values: np.ndarray, *, n_boot: int, confidence: float, rng: np.random.Generator
) -> tuple[float, float]:
    """Percentile bootstrap CI of ``mean(values)`` for values that are mostly zero.

    Resampling ``n`` of ``n`` values with replacement only matters through how often each
    nonzero value is drawn: the counts of the ``m`` nonzero values and of "any zero" are
    ``Multinomial(n, [1/n]*m + [(n-m)/n])``. Drawing those counts is the same bootstrap as
    resampling indices, at ``O(n_boot * m)`` instead of ``O(n_boot * n)`` cost and memory.
    """
    n = values.size
    nonzero = values[values != 0]
    m = nonzero.size
    if m == 0:
        return 0.0, 0.0
    pvals = np.append(np.full(m, 1.0 / n), (n - m) / n)
    counts = rng.multinomial(n, pvals, size=n_boot)[:, :m]
    boot = counts @ nonzero / n
    alpha = 1.0 - confidence
    low, high = np.quantile(boot, [alpha / 2, 1 - alpha / 2])
    return float(low), float(high)


def gamma_midp_interval(values: np.ndarray, weights: np.ndarray, *, confidence: float = 0.95) -> tuple[float, float]:
    r"""Mid-p gamma CI of ``mean(values)`` for ``values = W_i 1_f(s_i)``, a weighted sum of rare events.

    With :math:`y = \bar v`, :math:`s = \sum_i v_i^2 / n^2` and one more failure of the mean weight,
    :math:`w = \bar W / n` (Tiwari et al.), the gamma laws of Fay & Feuer

    .. math::

        G_0 = \Gamma\big(y^2 / s,\ s / y\big), \qquad
        G_1 = \Gamma\big((y + w)^2 / (s + w^2),\ (s + w^2) / (y + w)\big)

    (shape, scale) are averaged, :math:`F = (G_0 + G_1) / 2` (the mid-p form, Fay & Kim), and the
    interval is :math:`[F^{-1}(\alpha/2), F^{-1}(1 - \alpha/2)]` (``G_0`` is a point mass at 0 when no
    trial failed). ``G_1`` stands for the failure a sample of tens of trials may lack, which a
    bootstrap of the sample cannot see.

    Args:
        values: ``W_i 1_f(s_i)`` per trial ``[n]``.
        weights: ``W_i`` of every trial, failed or not ``[n]``.
        confidence: CI level.

    Returns:
        ``(low, high)`` clipped to ``[0, 1]``.

    References:
        Fay & Feuer, "Confidence intervals for directly standardized rates: a method based on the
        gamma distribution", Statistics in Medicine 1997; Tiwari, Clegg & Zou, "Efficient interval
        estimation for age-adjusted cancer rates", SMMR 2006; Fay & Kim, "Confidence intervals for
        directly standardized rates using mid-p gamma intervals", Biometrical Journal 2017.

    Examples:
        >>> low, high = gamma_midp_interval(np.array([0.0] * 95 + [0.5] * 5), np.array([1.0] * 95 + [0.5] * 5))
        >>> round(low, 4), round(high, 4)
        (0.0093, 0.0633)
    """
    from scipy.optimize import brentq

    values = np.asarray(values, dtype=np.float64).reshape(-1)
    weights = np.asarray(weights, dtype=np.float64).reshape(-1)
    if values.size == 0 or values.shape != weights.shape:
        raise ValueError(f"values and weights need one entry per trial each, got {values.size} and {weights.size}")
    alpha = 1.0 - confidence
    y, spread, extra = (float(statistic) for statistic in _gamma_statistics(values, weights))
    with_one_more = stats.gamma((y + extra) ** 2 / (spread + extra**2), scale=(spread + extra**2) / (y + extra))
    if y <= 0:  # G_0 is a point mass at 0: F = 1/2 + G_1 / 2, so the low end is 0
        return 0.0, min(1.0, float(with_one_more.ppf(1.0 - alpha)))
    observed = stats.gamma(y**2 / spread, scale=spread / y)

    def midp(rate: float) -> float:
        return float(_midp_gamma_cdf(rate, y, spread, extra))

    top = float(max(observed.ppf(1 - 1e-12), with_one_more.ppf(1 - 1e-12)))
    low = brentq(lambda rate: midp(rate) - alpha / 2, 0.0, top)
    high = brentq(lambda rate: midp(rate) - (1 - alpha / 2), 0.0, top)
    return max(0.0, float(low)), min(1.0, float(high))


class CalibratedInterval(NamedTuple):
    """:func:`calibrated_gamma_midp_interval`'s result.

    Attributes:
        low / high: the interval.
        calibrated: whether the tails are the calibrated ones (False: the data failed the model check, or
            no scale of ``C`` reproduced them, and this is :func:`gamma_midp_interval`).
        model_check_p: ``P(k <= k_obs)`` under the model at the estimate (1 where no trial failed).
    """

    low: float
    high: float
    calibrated: bool
    model_check_p: float


def _midp_gamma_cdf(rate: float, mean: np.ndarray, spread: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """``F = (G_0 + G_1) / 2`` of :func:`gamma_midp_interval` at ``rate``, for arrays of its three statistics."""
    # gammainc(shape, x / scale) is the gamma cdf, without scipy.stats' per-call overhead
    more_mean, more_spread = mean + extra, spread + extra**2
    with_one_more = gammainc(more_mean**2 / more_spread, rate * more_mean / more_spread)
    seen = mean > 0
    safe_mean, safe_spread = np.where(seen, mean, 1.0), np.where(seen, spread, 1.0)
    observed = np.where(seen, gammainc(safe_mean**2 / safe_spread, rate * safe_mean / safe_spread), 1.0)
    return 0.5 * (observed + with_one_more)  # G_0 is a point mass at 0 where no trial failed


def _gamma_statistics(values: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = values.shape[-1]
    return values.mean(-1), (values**2).sum(-1) / n**2, weights.mean(-1) / n  # y, s, w of gamma_midp_interval


def calibrated_gamma_midp_interval(values: np.ndarray, weights: np.ndarray, *, candidate_scores: np.ndarray,
                                   candidate_proposal: np.ndarray, candidate_natural: np.ndarray | None = None,
                                   confidence: float = 0.95, simulations: int = 1000, seed: int = 0,
                                   model_check_level: float = 0.01) -> CalibratedInterval:
    r"""The mid-p gamma interval calibrated under the criticality model: its tails by simulation, not by ``alpha / 2``.

    The trials are ``n`` draws with replacement from ``K`` candidates by ``q`` (``W = P / q``). The
    model family says candidate ``k`` fails with probability ``p_c(k) = min(1, c\, C_k)`` (the scores
    ``C`` rescaled: right in shape, free in level), a rate :math:`\mu(c) = \sum_k P_k\, p_c(k)`. The root
    is :func:`gamma_midp_interval`'s mid-p distribution function at the rate, :math:`R = F_{data}(\mu)`;
    under ``c`` its law is simulated (``simulations`` plans of ``n`` trials with their outcomes, common
    random numbers across ``c``), and the interval inverts the test (Beran's prepivoting)

    .. math::

        \{\mu(c) :\ Q_c(\alpha/2) \le F_{data}(\mu(c)) \le Q_c(1 - \alpha/2)\},

    ``Q_c`` the quantiles of ``R`` under ``c`` (the run of included scales around the estimate, found on
    a grid of 33 scales and refined by bisection). Where ``C`` has the failures' shape this covers at the
    nominal level; the uncalibrated interval, whose extra event of the mean weight stands for a failure
    the sample lacks anywhere, over-covers when ``q`` steers to where the failures are (0.98-0.99
    where 0.95 was asked, ``benchmarks/README.md``).

    Failures that ``C`` does not see (a shape it gets wrong) are not in the family, so the data are
    checked against it first: at the scale :math:`\hat c` with :math:`\mu(\hat c) = \hat\mu`, a sample
    with as few failures as observed, :math:`P_{\hat c}(k \le k_{obs})`, must not be rarer than
    ``model_check_level`` (failures with heavy weights, where ``q`` seldom looks, give a large
    :math:`\hat\mu` from a small ``k``). Where it is, or where no scale is included, the result is
    :func:`gamma_midp_interval` (conservative), with ``calibrated=False``.

    Args:
        values: ``W_i 1_f(s_i)`` per trial ``[n]``.
        weights: ``W_i`` of every trial ``[n]``.
        candidate_scores: ``C_k`` in ``[0, 1]`` of every candidate the trials were drawn from ``[K]``.
        candidate_proposal: ``q_k`` ``[K]`` (normalised here).
        candidate_natural: ``P_k`` ``[K]`` (default uniform, as ``crit-trials plan`` draws candidates from ``P``).
        confidence: CI level.
        simulations: simulated plans per ``c``.
        seed: seed of the simulation.
        model_check_level: the model check's level (0 turns it off).

    Returns:
        :class:`CalibratedInterval` ``(low, high, calibrated, model_check_p)``: ``low`` and ``high`` in
        ``[0, 1]``; ``calibrated`` False where the uncalibrated interval was returned.

    References:
        Beran, "Prepivoting to reduce level error of confidence sets", Biometrika 1987; Fay & Kim,
        Biometrical Journal 2017 (the root).

    Examples:
        >>> scores = np.linspace(0.0, 0.2, 1000)
        >>> q = 0.1 / 1000 + 0.9 * scores / scores.sum()  # the eps-mixture, eps 0.1
        >>> picked = np.random.default_rng(0).choice(1000, 100, p=q)
        >>> w = 1.0 / (1000 * q[picked])
        >>> failed = np.random.default_rng(1).random(100) < scores[picked]
        >>> ci = calibrated_gamma_midp_interval(w * failed, w, candidate_scores=scores, candidate_proposal=q)
        >>> bool(ci.low < 0.1 < ci.high), ci.calibrated
        (True, True)
    """
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    weights = np.asarray(weights, dtype=np.float64).reshape(-1)
    scores = np.asarray(candidate_scores, dtype=np.float64).reshape(-1)
    proposal = np.asarray(candidate_proposal, dtype=np.float64).reshape(-1)
    natural = np.full(scores.size, 1.0 / scores.size) if candidate_natural is None else \
        np.asarray(candidate_natural, dtype=np.float64).reshape(-1)
    if values.size == 0 or values.shape != weights.shape:
        raise ValueError(f"values and weights need one entry per trial each, got {values.size} and {weights.size}")
    if not (scores.size == proposal.size == natural.size) or scores.size == 0:
        raise ValueError(f"candidate_scores, candidate_proposal and candidate_natural need one entry per candidate, "
                         f"got {scores.size}, {proposal.size} and {natural.size}")
    if not (np.isfinite(scores).all() and scores.min() >= 0 and scores.max() <= 1):
        raise ValueError("candidate_scores must be failure probabilities in [0, 1] (the criticality model's C)")
    if scores.max() <= 0:
        raise ValueError("every candidate_score is 0: the model family p = c C is empty; use gamma_midp_interval")
    if not (proposal.min() > 0 and np.isfinite(proposal).all()):
        raise ValueError("candidate_proposal must be > 0 everywhere (q > 0 where P > 0 keeps the weights finite)")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    if simulations < 100:
        raise ValueError(f"simulations={simulations}: at least 100 are needed for the tail quantiles")
    if not 0.0 <= model_check_level < 1.0:
        raise ValueError(f"model_check_level must lie in [0, 1), got {model_check_level}")
    proposal, natural = proposal / proposal.sum(), natural / natural.sum()
    n, alpha = values.size, 1.0 - confidence
    rng = np.random.default_rng(seed)
    picked = rng.choice(scores.size, size=(simulations, n), p=proposal)
    sim_weights = natural[picked] / proposal[picked]  # W = P / q of each simulated trial
    uniforms, picked_scores = rng.random((simulations, n)), scores[picked]
    data = _gamma_statistics(values, weights)

    def at(log_scale: float) -> tuple[float, float, float, float]:
        """``mu(c)``, ``F_data(mu(c))`` and the root's two tail quantiles under ``c = exp(log_scale)``."""
        scale = math.exp(log_scale)
        rate = float(natural @ np.minimum(1.0, scale * scores))  # mu(c) = sum_k P_k min(1, c C_k)
        failed = uniforms < np.minimum(1.0, scale * picked_scores)
        root = _midp_gamma_cdf(rate, *_gamma_statistics(sim_weights * failed, sim_weights))
        low_q, high_q = np.quantile(root, [alpha / 2, 1 - alpha / 2])
        return rate, float(_midp_gamma_cdf(rate, *data)), float(low_q), float(high_q)

    def uncalibrated(check_p: float) -> CalibratedInterval:
        return CalibratedInterval(*gamma_midp_interval(values, weights, confidence=confidence), False, check_p)

    bracket = math.log(1e-9 / float(natural @ scores)), math.log(1.0 / scores[scores > 0].min())  # mu ~ 1e-9 .. 1
    observed_failures, estimate = int((values > 0).sum()), float(data[0][()])
    check_p = 1.0
    if observed_failures and model_check_level > 0:  # the model check at c_hat: mu(c_hat) = the estimate
        lo, hi = bracket
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if natural @ np.minimum(1.0, math.exp(mid) * scores) < estimate else (lo, mid)
        counts = (uniforms < np.minimum(1.0, math.exp(0.5 * (lo + hi)) * picked_scores)).sum(-1)
        check_p = float(np.mean(counts <= observed_failures))  # P_c_hat(k <= k_obs)
        if check_p < model_check_level:  # too few failures for the estimate: they lie where C does not look
            return uncalibrated(check_p)

    def included(point: tuple[float, float, float, float]) -> bool:
        _, root, low_q, high_q = point
        return low_q <= root <= high_q

    def inside(log_scale: float) -> bool:
        return included(at(log_scale))

    def crossing(inner: float, outer: float) -> float:
        """Bisect between an included ``log c`` and an excluded one; the edge's ``mu(c)``."""
        while abs(outer - inner) > 1e-3:  # c to 0.1%, so mu(c) to better than 0.1%
            mid = 0.5 * (inner + outer)
            inner, outer = (mid, outer) if inside(mid) else (inner, mid)
        return at(0.5 * (inner + outer))[0]

    # log c from mu ~ 1e-9 to every candidate failing, on a grid; the interval is the run of included
    # scales around the point estimate (far out, the root compares gamma laws the data do not fit either)
    grid = np.linspace(*bracket, 33)
    points = [at(g) for g in grid]
    rates = np.array([point[0] for point in points])
    inclusion = np.array([included(point) for point in points])
    if not inclusion.any():  # no scale of C reproduces the data's root: C is not a model of these failures
        return uncalibrated(check_p)
    candidates = np.flatnonzero(inclusion)
    centre = candidates[np.argmin(np.abs(np.log(np.maximum(rates[candidates], 1e-300)) -
                                         math.log(max(estimate, 1e-300))))]
    first, last = centre, centre
    while first > 0 and inclusion[first - 1]:
        first -= 1
    while last < grid.size - 1 and inclusion[last + 1]:
        last += 1
    low = 0.0 if first == 0 else crossing(grid[first], grid[first - 1])
    high = 1.0 if last == grid.size - 1 else crossing(grid[last], grid[last + 1])
    return CalibratedInterval(max(0.0, low), min(1.0, high), True, check_p)


def failure_rate(
    failed: Any,
    log_weight: Any = None,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
    interval: Literal["bootstrap", "gamma_midp"] = "bootstrap",
) -> FailureRateEstimate:
    """Estimate the failure rate ``mu = E_P[1_f]`` from episode outcomes.

    With ``log_weight`` (``log W_i`` of episodes drawn from ``q``) it returns
    ``mu_IS = mean(W_i 1_f(s_i))`` with a percentile bootstrap CI clipped to ``[0, 1]`` (``[0, 1]``
    itself where the sample has no spread: one episode, or all ``W_i 1_f`` equal); without, the
    failure share with the exact Clopper-Pearson interval.

    Args:
        failed: per-episode outcomes (1/True = failure), shape ``[N]``.
        log_weight: per-episode ``log W``, shape ``[N]``, or ``None`` for Monte Carlo.
        confidence: confidence level of the interval.
        n_boot: bootstrap resamples (importance sampling only).
        interval: the importance-sampling CI: ``"bootstrap"`` (percentile) or ``"gamma_midp"``
            (:func:`gamma_midp_interval`: for tens of trials with a handful of failures, where
            the bootstrap cannot see the failures a sample lacks and under-covers).
        seed: seed of the bootstrap.

    Returns:
        A :class:`FailureRateEstimate`.

    Raises:
        ValueError: on an empty input, outcomes outside ``{0, 1}``, non-finite log weights,
            mismatched lengths, or ``confidence`` outside ``(0, 1)``.

    Examples:
        >>> est = failure_rate(torch.tensor([0, 0, 0, 1]))
        >>> round(est.rate, 3), est.method
        (0.25, 'monte_carlo')
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    if interval not in ("bootstrap", "gamma_midp"):
        raise ValueError(f"interval must be 'bootstrap' or 'gamma_midp', got {interval!r}")
    failed_np = np.asarray(torch.as_tensor(failed).cpu(), dtype=np.float64).reshape(-1)
    n = failed_np.size
    if n == 0:
        raise ValueError("failure_rate needs at least one episode outcome")
    if not np.isin(failed_np, (0.0, 1.0)).all():
        raise ValueError("failed must hold 0/1 (or bool) outcomes per episode")
    n_failures = int(failed_np.sum())
    if log_weight is None:
        rate = n_failures / n
        ci = stats.binomtest(n_failures, n).proportion_ci(confidence_level=confidence, method="exact")
        return FailureRateEstimate(
            rate=rate, low=float(ci.low), high=float(ci.high), n=n, ess=float(n),
            n_failures=n_failures, std_error=math.sqrt(rate * (1 - rate) / n),
            confidence=confidence, method="monte_carlo",
        )
    log_w = np.asarray(torch.as_tensor(log_weight, dtype=torch.float64).cpu()).reshape(-1)
    if log_w.shape != failed_np.shape:
        raise ValueError(f"log_weight has {log_w.size} entries but failed has {n}: one per episode")
    if not np.isfinite(log_w).all():
        raise ValueError("log_weight must be finite (a -inf/NaN weight means q was 0 or broken)")
    weights = np.exp(log_w)
    values = weights * failed_np  # W_i 1_f(s_i)
    rate = float(values.mean())
    if interval == "gamma_midp":  # its extra event gives an interval even where no trial failed
        low, high = gamma_midp_interval(values, weights, confidence=confidence)
    elif n < 2 or values.min() == values.max():
        # no spread to resample (one episode, or all W_i 1_f equal): the data say nothing about
        # the error, so the interval is everything a rate can be
        low, high = 0.0, 1.0
    else:
        low, high = _bootstrap_weighted_mean(
            values, n_boot=n_boot, confidence=confidence, rng=np.random.default_rng(seed)
        )
        low, high = max(0.0, low), min(1.0, high)  # a rate's interval stays inside [0, 1]
    std_error = float(values.std(ddof=1) / math.sqrt(n)) if n > 1 else math.inf
    return FailureRateEstimate(
        rate=rate, low=low, high=high, n=n, ess=effective_sample_size(torch.from_numpy(log_w)),
        n_failures=n_failures, std_error=std_error, confidence=confidence,
        method="importance_sampling", **_mean_weight(weights),
    )


def stratified_failure_rate(
    failures: Any,
    episodes: Any,
    stratum_probs: Any,
    *,
    tail_prob: float = 0.0,
    confidence: float = 0.95,
    draws: int = 200_000,
    seed: int = 0,
) -> FailureRateEstimate:
    r"""The failure rate from Monte Carlo within strata whose probabilities under ``P`` are known.

    .. math::

        \hat\mu = \sum_k \pi_k \hat h_k, \quad \hat h_k = f_k / n_k, \qquad
        \widehat{\mathrm{Var}} = \sum_k \pi_k^2 \hat h_k (1 - \hat h_k) / n_k

    (unbiased: ``E[h_k_hat] = h_k = P(fail | stratum k)``). The interval is the equal-tailed one of
    ``sum_k pi_k h_k`` under independent Jeffreys posteriors ``h_k ~ Beta(f_k + 1/2, n_k - f_k + 1/2)``
    (drawn ``draws`` times): unlike the normal interval it stays honest for strata without a failure
    (a stratum of 0 / n still adds its uncertainty); without any failure the lower end is 0. Strata never sampled, of total probability
    ``tail_prob``, may fail always: their mass is added to the upper end only. E.g. episodes stratified
    by how many rare obstacles they meet (Binomial probabilities), each stratum run with exactly that
    many: the common, harmless stratum is cheap to bound and the rare ones are sampled as often as needed.

    Args:
        failures: ``[K]`` failed episodes per sampled stratum.
        episodes: ``[K]`` episodes per sampled stratum (each ``>= 1``).
        stratum_probs: ``[K]`` probabilities ``pi_k`` of the sampled strata under ``P``.
        tail_prob: ``P``'s mass outside the sampled strata (``1 - sum pi_k`` up to rounding).
        confidence: level of the interval.
        draws: posterior draws for the interval.
        seed: seed of the draws.

    Returns:
        A :class:`FailureRateEstimate` (``method="stratified_monte_carlo"``; ``ess`` is the Kish
        size of the per-episode weights ``pi_k / n_k``).

    Raises:
        ValueError: on mismatched lengths, failures outside ``[0, n_k]``, probabilities outside
            ``[0, 1]`` or not summing with ``tail_prob`` to 1.

    Examples:
        >>> est = stratified_failure_rate([0, 8], [4000, 100], [0.96, 0.04])
        >>> round(est.rate, 4), est.low < est.rate < est.high  # 0.04 * 8 / 100
        (0.0032, True)

    References:
        Cochran, *Sampling Techniques* (1977), ch. 5 (stratified estimation); Brown, Cai & DasGupta,
        "Interval estimation for a binomial proportion", *Statistical Science* 16 (2001) (Jeffreys).
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    f = np.asarray(failures, dtype=np.float64).reshape(-1)
    n = np.asarray(episodes, dtype=np.float64).reshape(-1)
    pi = np.asarray(stratum_probs, dtype=np.float64).reshape(-1)
    if not f.size == n.size == pi.size or f.size == 0:
        raise ValueError(f"failures, episodes and stratum_probs need one entry per stratum, got {f.size}, "
                         f"{n.size}, {pi.size}")
    if (n < 1).any() or (f < 0).any() or (f > n).any() or not np.all(f == np.round(f)):
        raise ValueError(f"each stratum needs >= 1 episode and 0 <= failures <= episodes, got failures "
                         f"{f.tolist()} of {n.tolist()}")
    if (pi < 0).any() or (pi > 1).any() or not 0.0 <= tail_prob <= 1.0:
        raise ValueError(f"stratum_probs and tail_prob must lie in [0, 1], got {pi.tolist()} and {tail_prob}")
    if not math.isclose(float(pi.sum()) + tail_prob, 1.0, abs_tol=1e-6):
        raise ValueError(f"stratum_probs sum to {pi.sum():.8g} and tail_prob is {tail_prob:.8g}: together they "
                         "must be 1 (give the unsampled strata's mass as tail_prob)")
    h = f / n
    rate = float(pi @ h)
    std_error = math.sqrt(float((pi**2 * h * (1 - h) / n).sum()))
    posterior = np.random.default_rng(seed).beta(f + 0.5, n - f + 0.5, size=(draws, f.size))  # Jeffreys
    alpha = 1.0 - confidence
    low, high = np.quantile(posterior @ pi, [alpha / 2, 1 - alpha / 2])
    if f.sum() == 0:
        low = 0.0  # no failure anywhere: the interval starts at 0 (Brown, Cai & DasGupta's x = 0 rule)
    # Kish ESS of the per-episode weights pi_k / n_k (n_k episodes each): (sum pi_k)^2 / sum pi_k^2 / n_k
    ess = float(pi.sum() ** 2 / (pi**2 / n).sum())
    return FailureRateEstimate(
        rate=rate, low=float(low), high=min(1.0, float(high) + tail_prob), n=int(n.sum()), ess=ess,
        n_failures=int(f.sum()), std_error=std_error, confidence=confidence, method="stratified_monte_carlo",
    )


def _mean_weight(weights: np.ndarray) -> dict[str, float]:
    """``mean_weight`` and its standard error (``inf`` from one episode: nothing to judge it by)."""
    n = weights.size
    std_error = float(weights.std(ddof=1) / math.sqrt(n)) if n > 1 else math.inf  # se(W-bar) = s_W / sqrt(n)
    return {"mean_weight": float(weights.mean()), "mean_weight_std_error": std_error}


class SequentialFailureRate:
    r"""Importance-sampled failure rate accumulated batch by batch, with a stopping rule.

    .. math::

        \hat\mu_n = \tfrac1n \textstyle\sum_i W_i F_i, \qquad
        \hat\mu_n \pm z\, s_n / \sqrt{n}, \qquad
        \text{stop once } z\, s_n / \sqrt{n} \le d\, \hat\mu_n,\ \textstyle\sum F_i \ge f_{\min}
        \text{ and } n \ge n_{\min}

    (``s_n`` the sample standard deviation of ``W F``; the interval is clipped to ``[0, 1]``).
    Stopping on the estimate's own half-width biases coverage a little low when few failures
    carry most of the weight; ``min_failures`` guards against stopping on a lucky early batch, and
    ``min_episodes`` against stopping before the rare heavy-weight failures had a chance to appear
    (a pilot budget set beforehand; Go2 flat_obstacles: stopping at 380-800 episodes averaged 6% low,
    1,200 fixed episodes 1% low, benchmarks/README.md). No correction is applied: ``benchmarks/is_efficiency.py`` measures the coverage it gets.
    Below ``min_failures`` failures (a run the episode cap stopped) the normal interval is not
    trusted: :meth:`estimate` gives the mid-p gamma interval (:func:`gamma_midp_interval`) instead
    (one failure in 160 unit-weight episodes: normal ``[0, 1.85%]``, gamma ``[0.03%, 3.08%]``).

    Args:
        rel_half_width: target relative half-width ``d`` (> 0).
        confidence: confidence level of the normal interval.
        min_failures: failures required before the rule may stop.
        max_episodes: stop after this many episodes whatever the half-width.
        min_episodes: episodes required before the rule may stop (0: none; ``max_episodes`` still stops).

    Examples:
        >>> seq = SequentialFailureRate(rel_half_width=0.5, min_failures=2)
        >>> seq.update(torch.tensor([1, 0, 1, 1]), torch.log(torch.tensor([0.1, 1.0, 0.1, 0.1])))
        >>> seq.done, round(seq.rate, 3)  # 4 episodes: the half-width is still too wide
        (False, 0.075)
    """

    def __init__(self, *, rel_half_width: float = 0.2, confidence: float = 0.95, min_failures: int = 10,
                 max_episodes: int | None = None, min_episodes: int = 0) -> None:
        if not (isinstance(rel_half_width, int | float) and math.isfinite(rel_half_width) and rel_half_width > 0):
            raise ValueError(f"rel_half_width must be a positive number (e.g. 0.2 for +-20%), got {rel_half_width!r}")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
        if min_failures < 1:
            raise ValueError(f"min_failures must be >= 1, got {min_failures}")
        if max_episodes is not None and max_episodes < 1:
            raise ValueError(f"max_episodes must be >= 1 or None, got {max_episodes}")
        if isinstance(min_episodes, bool) or not isinstance(min_episodes, int) or min_episodes < 0:
            raise ValueError(f"min_episodes must be an int >= 0 (episodes before the rule may stop), got {min_episodes!r}")
        if max_episodes is not None and min_episodes > max_episodes:
            raise ValueError(f"min_episodes ({min_episodes}) exceeds max_episodes ({max_episodes}): the cap would "
                             "stop every run first; lower min_episodes or raise max_episodes")
        self.min_episodes = int(min_episodes)
        self.rel_half_width = float(rel_half_width)
        self.confidence = float(confidence)
        self.min_failures = int(min_failures)
        self.max_episodes = max_episodes
        self._z = float(stats.norm.ppf(0.5 + self.confidence / 2))
        self.values: list[np.ndarray] = []
        self.log_weights: list[np.ndarray] = []
        self.failed: list[np.ndarray] = []

    def update(self, failed: Any, log_weight: Any) -> None:
        """Add a batch of episodes (outcomes and ``log W``)."""
        failed_np = np.asarray(torch.as_tensor(failed).cpu(), dtype=np.float64).reshape(-1)
        log_w = np.asarray(torch.as_tensor(log_weight, dtype=torch.float64).cpu()).reshape(-1)
        if failed_np.shape != log_w.shape:
            raise ValueError(f"failed has {failed_np.size} entries, log_weight {log_w.size}: one per episode")
        if not np.isfinite(log_w).all():
            raise ValueError("log_weight must be finite (a -inf/NaN weight means q was 0 or broken)")
        self.values.append(np.exp(log_w) * failed_np)  # W_i F_i
        self.log_weights.append(log_w)
        self.failed.append(failed_np)

    @property
    def n(self) -> int:
        return int(sum(v.size for v in self.values))

    @property
    def n_failures(self) -> int:
        return int(sum(f.sum() for f in self.failed))

    @property
    def rate(self) -> float:
        return float(np.concatenate(self.values).mean()) if self.values else 0.0

    @property
    def half_width(self) -> float:
        if self.n < 2:
            return math.inf
        return float(self._z * np.concatenate(self.values).std(ddof=1) / math.sqrt(self.n))

    @property
    def target_reached(self) -> bool:
        """Whether the relative half-width target is met with ``min_failures`` failures and ``min_episodes`` episodes."""
        return (self.n >= self.min_episodes and self.n_failures >= self.min_failures
                and self.half_width <= self.rel_half_width * self.rate)

    @property
    def done(self) -> bool:
        """Whether the target is reached or the episode cap is hit."""
        return (self.max_episodes is not None and self.n >= self.max_episodes) or self.target_reached

    def estimate(self) -> FailureRateEstimate:
        """The current estimate with its normal interval clipped to ``[0, 1]`` (the mid-p gamma interval
        below ``min_failures`` failures).
        """
        if not self.values:
            raise ValueError("no episodes yet: call update() first")
        rate, half = self.rate, self.half_width
        log_w = np.concatenate(self.log_weights)
        low, high = max(0.0, rate - half), min(1.0, rate + half)
        if self.n_failures < self.min_failures:  # too few failures for the normal approximation
            low, high = gamma_midp_interval(np.concatenate(self.values), np.exp(log_w), confidence=self.confidence)
        return FailureRateEstimate(
            rate=rate, low=low, high=high, n=self.n,
            ess=effective_sample_size(torch.from_numpy(log_w)), n_failures=self.n_failures,
            std_error=half / self._z, confidence=self.confidence,
            method="importance_sampling", **_mean_weight(np.exp(log_w)),
        )

    def max_weight_share(self) -> float:
        """The largest ``W_i F_i`` as a share of their sum (1: one episode carries the estimate)."""
        values = np.concatenate(self.values) if self.values else np.zeros(0)
        total = values.sum()
        return float(values.max() / total) if total > 0 else math.nan


@dataclass(frozen=True)
class PairedComparison:
    """Outcome transitions between policy A and policy B on the same seeds.

    Attributes:
        n: number of paired episodes.
        fail_to_success: A failed, B succeeded.
        success_to_fail: A succeeded, B failed.
        both_failed: both failed.
        both_succeeded: both succeeded.
        p_value: McNemar's exact two-sided p-value on the discordant pairs.
    """

    n: int
    fail_to_success: int
    success_to_fail: int
    both_failed: int
    both_succeeded: int
    p_value: float

    def as_dict(self) -> dict[str, Any]:
        """Plain-data view (for JSON records)."""
        return asdict(self)


def paired_outcomes(failed_a: Any, failed_b: Any) -> PairedComparison:
    r"""Count F->S and S->F transitions from policy A to policy B; McNemar's exact test.

    .. math::

        p = \text{BinomTest}(b;\ b + c,\ 1/2), \quad b = \#F{\to}S,\ c = \#S{\to}F

    Args:
        failed_a: outcomes of A per shared seed, shape ``[N]``.
        failed_b: outcomes of B on the same seeds, shape ``[N]``.

    Returns:
        A :class:`PairedComparison`.
    """
    a = np.asarray(torch.as_tensor(failed_a).cpu()).astype(bool).reshape(-1)
    b = np.asarray(torch.as_tensor(failed_b).cpu()).astype(bool).reshape(-1)
    if a.shape != b.shape or a.size == 0:
        raise ValueError(
            f"paired outcomes need two non-empty arrays of equal length (got {a.size} and {b.size})"
        )
    f2s, s2f = int((a & ~b).sum()), int((~a & b).sum())
    p_value = 1.0 if f2s + s2f == 0 else float(stats.binomtest(f2s, f2s + s2f, 0.5).pvalue)
    return PairedComparison(
        n=int(a.size), fail_to_success=f2s, success_to_fail=s2f, both_failed=int((a & b).sum()),
        both_succeeded=int((~a & ~b).sum()), p_value=p_value,
    )


def rate_ratio_interval(numerator: dict[str, float] | FailureRateEstimate,
                        denominator: dict[str, float] | FailureRateEstimate) -> tuple[float, float, float]:
    r"""Confidence interval of the ratio of two independently estimated failure rates, from their own intervals.

    MOVER on the log scale (Zou & Donner, "Construction of confidence limits about effect measures: a
    general approach", Statistics in Medicine 2008): each estimate's interval gives the variance of
    its log on either side, so asymmetric intervals (bootstrap, mid-p gamma, Clopper-Pearson) keep
    their shape. With :math:`\hat\theta_1 / \hat\theta_2` and intervals :math:`[l_i, u_i]`,

    .. math::

        \ln L = \ln\frac{\hat\theta_1}{\hat\theta_2} - \sqrt{\ln^2\frac{\hat\theta_1}{l_1}
                 + \ln^2\frac{u_2}{\hat\theta_2}}, \qquad
        \ln U = \ln\frac{\hat\theta_1}{\hat\theta_2} + \sqrt{\ln^2\frac{u_1}{\hat\theta_1}
                 + \ln^2\frac{\hat\theta_2}{l_2}}

    at the intervals' own confidence level. Where a rate is 0 the log scale has no room, and the
    interval falls back to the conservative :math:`[l_1 / u_2, u_1 / l_2]`. A relative change is
    ``ratio - 1`` with ``[L - 1, U - 1]``.

    Args:
        numerator: ``{"rate", "low", "high"}`` (or a :class:`FailureRateEstimate`) of the policy compared.
        denominator: the same of the reference policy (e.g. the baseline), estimated on other episodes.

    Returns:
        ``(ratio, low, high)``; all NaN where the denominator's rate is 0.

    Examples:
        >>> ratio, low, high = rate_ratio_interval({"rate": 0.01, "low": 0.008, "high": 0.0125},
        ...                                        {"rate": 0.02, "low": 0.016, "high": 0.025})
        >>> round(ratio, 3), round(low, 3), round(high, 3)
        (0.5, 0.365, 0.686)
    """
    def parts(est) -> tuple[float, float, float]:
        if isinstance(est, FailureRateEstimate):
            return est.rate, est.low, est.high
        return float(est["rate"]), float(est["low"]), float(est["high"])

    def rounded_in(rate: float, low: float, high: float) -> tuple[float, float, float]:
        # an unnormalised IS estimate can exceed 1 while its interval stops at the probability's edge 1:
        # project the estimate onto [0, 1] as the interval already is (seen: rate 3.01, interval [0.03, 1.0])
        rate = min(rate, 1.0) if high == 1.0 else rate
        # an interval's bound can sit a rounding error inside its rate (a bootstrap of equal values): clamp that much
        slack = 1e-9 * abs(rate)
        return rate, (min(low, rate) if low - rate <= slack else low), (max(high, rate) if rate - high <= slack else high)

    rate1, low1, high1 = rounded_in(*parts(numerator))
    rate2, low2, high2 = rounded_in(*parts(denominator))
    if not (0.0 <= low1 <= rate1 <= high1 and 0.0 <= low2 <= rate2 <= high2):
        raise ValueError(f"rate_ratio_interval needs low <= rate <= high, all >= 0 (got numerator {low1, rate1, high1}, "
                         f"denominator {low2, rate2, high2})")
    if rate2 <= 0.0:
        return math.nan, math.nan, math.nan
    ratio = rate1 / rate2
    if rate1 <= 0.0 or low2 <= 0.0:  # no log-scale room: the conservative quotient of the bounds
        return ratio, low1 / high2 if high2 > 0 else 0.0, high1 / low2 if low2 > 0 else math.inf
    log_ratio = math.log(ratio)
    low = -math.inf if low1 <= 0.0 else log_ratio - math.hypot(math.log(rate1 / low1), math.log(high2 / rate2))
    high = log_ratio + math.hypot(math.log(high1 / rate1), math.log(rate2 / low2))
    return ratio, math.exp(low), math.exp(high)
