r"""Monte Carlo within strata of known probability: a reference for rare rates."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from torchrl_crit.core.estimate.rate import FailureRateEstimate

__all__ = ["stratified_failure_rate"]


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
