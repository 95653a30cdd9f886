r"""Two policies on the same seeds: outcome transitions, McNemar's exact test, the ratio of two rates."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from scipy import stats

from torchrl_crit.core.estimate.rate import FailureRateEstimate

__all__ = ["PairedComparison", "paired_outcomes", "rate_ratio_interval"]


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
