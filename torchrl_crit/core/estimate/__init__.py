r"""Failure-rate estimators: importance-sampled with a bootstrap or mid-p gamma CI, or plain Monte Carlo.

- :mod:`~torchrl_crit.core.estimate.rate`: :func:`failure_rate` and :class:`FailureRateEstimate`;
- :mod:`~torchrl_crit.core.estimate.intervals`: the bootstrap, mid-p gamma and calibrated intervals;
- :mod:`~torchrl_crit.core.estimate.stratified`: Monte Carlo within strata of known probability;
- :mod:`~torchrl_crit.core.estimate.sequential`: the batch-by-batch estimate and its stopping rule;
- :mod:`~torchrl_crit.core.estimate.paired`: two policies on shared seeds (McNemar, rate ratios).
"""

from torchrl_crit.core.estimate.intervals import (
    CalibratedInterval,
    calibrated_gamma_midp_interval,
    gamma_midp_interval,
)
from torchrl_crit.core.estimate.paired import PairedComparison, paired_outcomes, rate_ratio_interval
from torchrl_crit.core.estimate.rate import FailureRateEstimate, failure_rate
from torchrl_crit.core.estimate.sequential import SequentialFailureRate
from torchrl_crit.core.estimate.stratified import stratified_failure_rate

__all__ = ["CalibratedInterval", "FailureRateEstimate", "PairedComparison", "SequentialFailureRate",
           "calibrated_gamma_midp_interval",
           "failure_rate", "gamma_midp_interval",
           "paired_outcomes", "rate_ratio_interval", "stratified_failure_rate"]
