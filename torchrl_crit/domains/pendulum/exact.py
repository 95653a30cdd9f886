r"""The pendulum's exact Monte Carlo: the dynamics without TorchRL, ``2^20`` episodes per batch, and the push scale of a rate."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.domains.pendulum.dynamics import (
    TIME_LEFT,
    PendulumConfig,
    _advance_streak,
    _initial_state,
    _observation,
    pendulum_natural,
    pendulum_step,
)

__all__ = ["monte_carlo_failure_rate", "monte_carlo_outcomes", "find_push_scale"]

PolicyFn = Callable[[torch.Tensor], torch.Tensor]

#: Episodes per random-number block of :func:`monte_carlo_outcomes`.
_BLOCK = 1024


def monte_carlo_failure_rate(config: PendulumConfig, episodes: int, **kwargs: Any) -> tuple[int, int]:
    """``(failures, episodes)`` of :func:`monte_carlo_outcomes` (same arguments)."""
    failed = monte_carlo_outcomes(config, episodes, **kwargs)
    return int(failed.sum()), int(failed.numel())


@torch.no_grad()
def monte_carlo_outcomes(
    config: PendulumConfig,
    episodes: int,
    *,
    policy: PolicyFn | TensorDictModuleBase | None = None,
    criticality: nn.Module | None = None,
    seed: int = 0,
    batch: int = 1 << 16,
    progress: bool = False,
) -> torch.Tensor:
    """Plain Monte Carlo of the pendulum under ``P``, without the env (the truth of the domain).

    Args:
        config: the domain settings.
        episodes: episodes to run.
        policy: ``observation [N, 2] -> residual action [N]`` (or ``[N, 1]``), or a TorchRL policy
            (a ``TensorDictModuleBase``: it reads ``observation`` / ``time_left`` and writes
            ``action``, deterministically); None: zero residual.
        criticality: a criticality model on ``[theta, omega, time_left, push, weakness]`` whose
            ``max_criticality`` over the candidates the policy reads (a
            :class:`~torchrl_crit.modules.RoutedPolicy`); None: not computed.
        seed: seed of the initial states and perturbations.
        batch: episodes simulated at once (rounded to whole blocks of 1,024; it changes the speed,
            not the episodes).
        progress: show a tqdm bar.

    Returns:
        ``[episodes]`` bool outcomes. Episode ``i``'s initial state and perturbations depend only
        on ``seed`` (one generator per block of 1,024 episodes), not on the policy, the batch or
        ``episodes``: policies run with the same seed are compared on common random numbers
        (paired outcomes; a shorter run is a prefix of a longer one).
    """
    from tqdm.auto import tqdm

    space = pendulum_natural(config)
    cdf = space.natural_probs().cumsum(0)
    act = _policy_function(policy, config, space, criticality)
    blocks_per_batch = max(1, batch // _BLOCK)
    num_blocks = -(-episodes // _BLOCK)
    outcomes = []
    bar = tqdm(total=episodes, desc="pendulum MC", disable=not progress, leave=False)
    for first in range(0, num_blocks, blocks_per_batch):
        # one generator per block of _BLOCK episodes, seeded by (seed, block): episode i is the
        # same whatever the batch, the episode count or the policy (common random numbers)
        generators = [torch.Generator().manual_seed(seed * 1_000_003 + b)
                      for b in range(first, min(first + blocks_per_batch, num_blocks))]
        num = _BLOCK * len(generators)
        state = torch.cat([_initial_state(_BLOCK, config, g) for g in generators])
        theta, omega = state[:, 0], state[:, 1]
        streak = torch.zeros(num, dtype=torch.long)  # consecutive saturated steps (the trip's counter)
        failed = torch.zeros(num, dtype=torch.bool)
        for step in range(config.horizon):
            uniform = torch.cat([torch.rand(_BLOCK, dtype=torch.float64, generator=g) for g in generators])
            index = torch.searchsorted(cdf, uniform, right=True)
            push = space.candidates[index.clamp_max_(space.num_candidates - 1)]
            action = act(_observation(theta, omega, streak, config), step).reshape(num)
            theta, omega, saturated = pendulum_step(theta, omega, action, push, config, return_saturated=True)
            streak, tripped = _advance_streak(streak, saturated, config)
            failed |= (theta.abs() > config.fail_angle) | tripped
            # a failed pendulum is frozen: its episode has ended
            theta = torch.where(failed, torch.zeros_like(theta), theta)
            omega = torch.where(failed, torch.zeros_like(omega), omega)
        outcomes.append(failed)
        bar.update(num)
    bar.close()
    return torch.cat(outcomes)[:episodes] if outcomes else torch.zeros(0, dtype=torch.bool)


def _policy_function(policy: PolicyFn | TensorDictModuleBase | None, config: PendulumConfig,
                     space: PerturbationSpace, criticality: nn.Module | None) -> Callable[[torch.Tensor, int], torch.Tensor]:
    """``(observation [N, observation_dim], step) -> action`` of any accepted ``policy`` argument."""
    if policy is None:
        return lambda observation, step: torch.zeros(observation.shape[0])
    if not isinstance(policy, TensorDictModuleBase):
        return lambda observation, step: policy(observation)
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_crit.core import keys
    from torchrl_crit.core.criticality.scoring import CandidateScorer

    scorer = CandidateScorer(criticality, space.candidates) if criticality is not None else None

    def act(observation: torch.Tensor, step: int) -> torch.Tensor:
        n = observation.shape[0]
        time_left = torch.full((n, 1), (config.horizon - step) / config.horizon)
        td = TensorDict({"observation": observation, TIME_LEFT: time_left}, [n])
        if scorer is not None:  # max_x C(s, x), as CriticalPerturbation writes it
            td[keys.MAX_CRITICALITY] = torch.sigmoid(scorer.logits(torch.cat([observation, time_left], -1))).max(-1).values
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return policy(td)["action"]

    return act


def find_push_scale(
    config: PendulumConfig,
    target_rate: float,
    *,
    policy: PolicyFn | None = None,
    low: float = 1.0,
    high: float = 200.0,
    iterations: int = 14,
    seed: int = 0,
    min_failures: int = 400,
) -> float:
    """The ``push_scale`` whose Monte Carlo failure rate is ``target_rate`` (bisection in log scale).

    Each probe runs ``min_failures / target_rate`` episodes (a ~5% relative error on the rate),
    on common random numbers (the same ``seed``), so the rate is monotone in the scale probe to probe.

    Raises:
        ValueError: if the target is not between the rates at ``low`` and ``high``.
    """
    if not 0.0 < target_rate < 1.0:
        raise ValueError(f"target_rate must lie in (0, 1), got {target_rate}")
    episodes = int(math.ceil(min_failures / target_rate))

    def rate(scale: float) -> float:
        failures, n = monte_carlo_failure_rate(replace(config, push_scale=scale), episodes, policy=policy, seed=seed)
        return failures / n

    if not rate(low) <= target_rate <= rate(high):
        raise ValueError(
            f"target_rate {target_rate} is not reached between push_scale {low} and {high}: widen the range"
        )
    for _ in range(iterations):
        mid = math.sqrt(low * high)
        if rate(mid) < target_rate:
            low = mid
        else:
            high = mid
    return math.sqrt(low * high)
