r"""Threshold routing between a base and a finetuned policy, and the sweep that picks ``tau``.

.. math::

    \pi_{routed}(s) = \pi_{ft}(s) \text{ if } \max_{s' \in S} C(s') \ge \tau
    \text{ else } \pi_{base}(s)

On held-out per-episode records (criticality, outcome of each policy, optional ``log W``)
the routed outcome of an episode is the finetuned one when its criticality reaches ``tau`` and
the base one otherwise; the sweep returns the ``tau`` of lowest routed failure rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

__all__ = ["DEFAULT_THRESHOLDS", "RoutingSweep", "best_threshold", "route", "sweep_routing_threshold"]

#: Default grid of thresholds: 0, 0.05, ..., 1 (tau = 0 always routes to the finetuned policy).
DEFAULT_THRESHOLDS = tuple(round(0.05 * i, 2) for i in range(21))


def route(criticality: torch.Tensor, tau: float) -> torch.Tensor:
    """Bool mask: ``True`` where the finetuned policy acts (``criticality >= tau``)."""
    return criticality >= tau


def best_threshold(thresholds: Any, failure_rates: Any) -> int:
    """Index of the threshold of lowest routed failure rate; the smallest such threshold on ties.

    The one rule that picks ``tau``, from validation records (:func:`sweep_routing_threshold`)
    or from routed rollouts per threshold (the TorchRL loop).

    Examples:
        >>> best_threshold([0.5, 0.0, 1.0], [0.1, 0.1, 0.3])
        1
    """
    grid = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    rates = np.asarray(failure_rates, dtype=np.float64).reshape(-1)
    if grid.size == 0 or grid.size != rates.size:
        raise ValueError(f"need one failure rate per threshold, got {grid.size} thresholds and {rates.size} rates")
    order = np.lexsort((grid, rates))  # by rate, then by threshold
    return int(order[0])


@dataclass(frozen=True)
class RoutingSweep:
    """Routed failure rate over a grid of thresholds.

    Attributes:
        tau: the threshold of lowest routed failure rate (smallest such tau on ties).
        failure_rate: routed failure rate at ``tau``.
        thresholds: the grid.
        failure_rates: routed failure rate at each threshold.
        finetuned_share: share of episodes routed to the finetuned policy at each threshold.
        base_failure_rate: failure rate of the base policy alone on the same records.
        finetuned_failure_rate: failure rate of the finetuned policy alone.
    """

    tau: float
    failure_rate: float
    thresholds: tuple[float, ...]
    failure_rates: tuple[float, ...]
    finetuned_share: tuple[float, ...]
    base_failure_rate: float
    finetuned_failure_rate: float

    def as_dict(self) -> dict[str, Any]:
        """Plain-data view (for JSON records)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


def _as_1d(name: str, value: Any, dtype: np.dtype) -> np.ndarray:
    array = np.asarray(torch.as_tensor(value).cpu(), dtype=dtype).reshape(-1)
    if array.size == 0:
        raise ValueError(f"{name} is empty: the sweep needs per-episode validation records")
    return array


def sweep_routing_threshold(
    criticality: Any,
    base_failed: Any,
    finetuned_failed: Any,
    log_weight: Any = None,
    *,
    thresholds: Any = None,
) -> RoutingSweep:
    r"""Pick ``tau`` minimising the routed failure rate on validation records.

    .. math::

        \hat\mu(\tau) = \frac{1}{N} \sum_i W_i \big[1_{c_i \ge \tau} f^{ft}_i
            + 1_{c_i < \tau} f^{base}_i\big]

    Args:
        criticality: per episode, ``max C`` over candidates (or ``C(s0)``), shape ``[N]``.
        base_failed: outcome of the base policy per episode, shape ``[N]``.
        finetuned_failed: outcome of the finetuned policy on the same episodes, ``[N]``.
        log_weight: optional ``log W`` per episode (episodes drawn from ``q``); default 1.
        thresholds: grid of ``tau`` (default :data:`DEFAULT_THRESHOLDS`).

    Returns:
        A :class:`RoutingSweep`.

    Raises:
        ValueError: on empty or mismatched inputs, NaN criticality, or an empty grid.

    Examples:
        >>> sweep = sweep_routing_threshold([0.1, 0.9], [0, 1], [1, 0], thresholds=[0, 0.5, 1])
        >>> sweep.tau, sweep.failure_rate
        (0.5, 0.0)
    """
    crit = _as_1d("criticality", criticality, np.float64)
    base = _as_1d("base_failed", base_failed, np.float64)
    fine = _as_1d("finetuned_failed", finetuned_failed, np.float64)
    if not crit.size == base.size == fine.size:
        raise ValueError(
            f"criticality ({crit.size}), base_failed ({base.size}) and finetuned_failed "
            f"({fine.size}) must have one entry per episode"
        )
    if np.isnan(crit).any():
        raise ValueError("criticality contains NaN")
    if log_weight is None:
        weight = np.ones_like(crit)
    else:
        weight = np.exp(_as_1d("log_weight", log_weight, np.float64))
        if weight.size != crit.size:
            raise ValueError("log_weight must have one entry per episode")
    grid = np.sort(np.asarray(DEFAULT_THRESHOLDS if thresholds is None else thresholds, dtype=np.float64))
    if grid.ndim != 1 or grid.size == 0:
        raise ValueError("thresholds must be a non-empty 1-D grid")
    routed_to_ft = crit[None, :] >= grid[:, None]  # [T, N]
    routed_failed = np.where(routed_to_ft, fine[None, :], base[None, :])
    rates = (routed_failed * weight[None, :]).mean(1)  # (1/N) sum_i W_i f_i(tau)
    best = best_threshold(grid, rates)
    return RoutingSweep(
        tau=float(grid[best]),
        failure_rate=float(rates[best]),
        thresholds=tuple(float(t) for t in grid),
        failure_rates=tuple(float(r) for r in rates),
        finetuned_share=tuple(float(s) for s in routed_to_ft.mean(1)),
        base_failure_rate=float((base * weight).mean()),
        finetuned_failure_rate=float((fine * weight).mean()),
    )
