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
from typing import Any, Literal

import numpy as np
import torch
from scipy import stats

from torchrl_crit.core.estimate.intervals import (
    _bootstrap_weighted_mean,
    gamma_midp_interval,
)
from torchrl_crit.core.weights import effective_sample_size

__all__ = ["FailureRateEstimate", "failure_rate"]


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




_MAX_LOG_WEIGHT = 700.0  # exp(700) ~ 1e304, below float64's largest (exp(709.8))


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
        ValueError: on an empty input, outcomes outside ``{0, 1}`` or not one per episode, non-finite or
            overflowing log weights, mismatched lengths, ``n_boot < 1``, or ``confidence`` outside ``(0, 1)``.

    Examples:
        >>> est = failure_rate(torch.tensor([0, 0, 0, 1]))
        >>> round(est.rate, 3), est.method
        (0.25, 'monte_carlo')
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    if interval not in ("bootstrap", "gamma_midp"):
        raise ValueError(f"interval must be 'bootstrap' or 'gamma_midp', got {interval!r}")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1 bootstrap resamples, got {n_boot}")
    failed_np = np.asarray(torch.as_tensor(failed).cpu(), dtype=np.float64)
    if failed_np.ndim > 2 or (failed_np.ndim == 2 and failed_np.shape[1] != 1):
        raise ValueError(f"failed must hold one outcome per episode (shape [N] or [N, 1]), got shape "
                         f"{list(failed_np.shape)}: flatten it yourself if its entries are episodes")
    failed_np = failed_np.reshape(-1)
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
    if log_w.max() > _MAX_LOG_WEIGHT:  # exp overflows float64: q ~ 0 where P is not
        raise ValueError(f"log_weight {log_w.max():.4g} overflows (W = exp(log W) > 1e304): an episode drawn where "
                         "q is ~0 and P is not; the proposal's eps share of P bounds W by 1 / eps per step")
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




def _mean_weight(weights: np.ndarray) -> dict[str, float]:
    """``mean_weight`` and its standard error (``inf`` from one episode: nothing to judge it by)."""
    n = weights.size
    std_error = float(weights.std(ddof=1) / math.sqrt(n)) if n > 1 else math.inf  # se(W-bar) = s_W / sqrt(n)
    return {"mean_weight": float(weights.mean()), "mean_weight_std_error": std_error}
