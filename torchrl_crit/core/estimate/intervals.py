r"""Confidence intervals of a weighted failure rate: percentile bootstrap, mid-p gamma, and the mid-p gamma
interval calibrated by simulation under the criticality model.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import stats
from scipy.special import gammainc

__all__ = ["gamma_midp_interval", "CalibratedInterval", "calibrated_gamma_midp_interval"]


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
    where 0.95 was asked, ``studies/trials_coverage/README.md``).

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
