"""Importance weights kept in log space: accumulation, per-episode sums, normalisation, ESS.

A step weight is ``w_t = P(s_t) / q(s_t)`` and an episode weight ``W = prod_t w_t``; with
``w ~ 1e-3`` a 100-step product is ``1e-300`` and the next one underflows, so every function
here takes and returns ``log w`` / ``log W``.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "accumulate_log_weight",
    "effective_sample_size",
    "episode_log_weights",
    "frame_probabilities",
    "normalized_weights",
]


def accumulate_log_weight(
    episode_log_weight: torch.Tensor,
    log_step_weight: torch.Tensor,
    *,
    is_init: torch.Tensor | None = None,
) -> torch.Tensor:
    r"""Running episode log weight after one step, restarted where an episode begins.

    .. math::

        \log W_t = [\text{not init}] \log W_{t-1} + \log w_t

    Args:
        episode_log_weight: ``log W_{t-1}`` per env, shape ``[...]``.
        log_step_weight: ``log w_t`` per env, shape ``[...]``.
        is_init: bool mask of envs whose episode starts at this step (their sum restarts).

    Returns:
        ``log W_t`` (float64).
    """
    previous = episode_log_weight.to(torch.float64)
    if is_init is not None:
        previous = torch.where(is_init.reshape(previous.shape), torch.zeros_like(previous), previous)
    return previous + log_step_weight.to(torch.float64)


def episode_log_weights(
    log_step_weight: torch.Tensor, episode_index: torch.Tensor, num_episodes: int | None = None
) -> torch.Tensor:
    """Sum the log step weights of each episode: ``log W_e = sum_{t in e} log w_t``.

    Args:
        log_step_weight: ``log w`` of every stored step, shape ``[N]``.
        episode_index: integer episode id of every step in ``[0, num_episodes)``, shape ``[N]``.
        num_episodes: number of episodes (default ``episode_index.max() + 1``).

    Returns:
        ``log W`` per episode, float64, shape ``[num_episodes]``.

    Examples:
        >>> episode_log_weights(torch.tensor([-1.0, -2.0, 0.5]), torch.tensor([0, 0, 1]))
        tensor([-3.0000,  0.5000], dtype=torch.float64)
    """
    if log_step_weight.shape != episode_index.shape or log_step_weight.ndim != 1:
        raise ValueError(
            f"log_step_weight {tuple(log_step_weight.shape)} and episode_index "
            f"{tuple(episode_index.shape)} must be 1-D of the same length"
        )
    if num_episodes is None:
        num_episodes = int(episode_index.max().item()) + 1 if episode_index.numel() else 0
    out = torch.zeros(num_episodes, dtype=torch.float64, device=log_step_weight.device)
    return out.index_add_(0, episode_index.long(), log_step_weight.to(torch.float64))


def normalized_weights(log_weight: torch.Tensor) -> torch.Tensor:
    """Self-normalised weights ``W_i / sum_j W_j``, computed as a softmax over ``log W``.

    Args:
        log_weight: ``log W`` of each sample, shape ``[N]``.

    Returns:
        Weights summing to 1 (float64); stable for ``log W`` values that differ by thousands.
    """
    return torch.softmax(log_weight.to(torch.float64), dim=-1)


def effective_sample_size(log_weight: torch.Tensor) -> float:
    r"""Kish effective sample size of importance weights given in log space.

    .. math::

        \mathrm{ESS} = (\sum_i W_i)^2 / \sum_i W_i^2
        = \exp(2\,\mathrm{lse}(\log W) - \mathrm{lse}(2 \log W))

    Args:
        log_weight: ``log W`` of each sample, shape ``[N]``.

    Returns:
        ESS in ``[1, N]`` (``N`` for equal weights); ``0.0`` for an empty input.
    """
    log_weight = log_weight.to(torch.float64).reshape(-1)
    if log_weight.numel() == 0:
        return 0.0
    lse = torch.logsumexp(log_weight, 0)
    lse2 = torch.logsumexp(2 * log_weight, 0)
    return float(math.exp(2 * lse.item() - lse2.item()))


def frame_probabilities(log_weight: torch.Tensor, lengths: torch.Tensor | None = None, *,
                        replay_fraction: float = 0.0) -> torch.Tensor:
    r"""Probability of drawing a frame of each unit (an episode of ``L_e`` frames, or one transition).

    Every frame of unit ``e`` weighs ``W_e``; a share ``rho`` of the draws is uniform over frames:

    .. math::

        p_e = (1 - \rho)\, \frac{L_e W_e}{\sum_f L_f W_f} + \rho\, \frac{L_e}{\sum_f L_f}
            = (1 - \rho)\, \mathrm{softmax}_e(\log W_e + \log L_e) + \rho\, \frac{L_e}{\sum_f L_f}

    The softmax keeps ``log W`` values thousands apart finite. Shared by the TorchRL replay
    sampler (one unit per transition, ``L = 1``) and LeRobot's weighted episode sampler.

    Args:
        log_weight: ``log W_e`` per unit, ``[E]`` (``-inf``: weight 0).
        lengths: frames per unit ``L_e``, ``[E]`` (default 1).
        replay_fraction: ``rho`` in ``[0, 1)``.

    Returns:
        ``[E]`` float64 probabilities summing to 1.

    Examples:
        >>> frame_probabilities(torch.tensor([0.0, float("-inf")]), torch.tensor([2, 2]), replay_fraction=0.5)
        tensor([0.7500, 0.2500], dtype=torch.float64)
    """
    if not 0.0 <= replay_fraction < 1.0:
        raise ValueError(f"replay_fraction must lie in [0, 1), got {replay_fraction}")
    log_mass = log_weight.to(torch.float64)
    if lengths is not None:
        lengths = torch.as_tensor(lengths, dtype=torch.float64)
        log_mass = log_mass + lengths.log()
    if not bool(torch.isfinite(log_mass).any()):
        if replay_fraction == 0.0:
            raise ValueError("every weight is 0 and there is no replay: nothing to sample")
        weighted = torch.zeros_like(log_mass)
    else:
        weighted = torch.softmax(log_mass, 0)
    if replay_fraction == 0.0:
        return weighted
    uniform = lengths / lengths.sum() if lengths is not None else torch.full_like(log_mass, 1 / log_mass.numel())
    return (1 - replay_fraction) * weighted + replay_fraction * uniform
