r"""The importance-sampled failure rate accumulated batch by batch, with its stopping rule."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from scipy import stats

from torchrl_crit.core.estimate.intervals import gamma_midp_interval
from torchrl_crit.core.estimate.rate import FailureRateEstimate, _mean_weight
from torchrl_crit.core.weights import effective_sample_size

__all__ = ["SequentialFailureRate"]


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
    1,200 fixed episodes 1% low, studies/go2_evaluator/README.md). No correction is applied: ``studies/is_efficiency/is_efficiency.py`` measures the coverage it gets.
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
