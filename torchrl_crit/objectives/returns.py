"""Monte-Carlo returns and crash flags of flat, time-ordered episodes (what the offline objectives read)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule
from torchrl.objectives.value.functional import reward2go

__all__ = ["monte_carlo_return", "episode_returns", "crash_steps"]


def monte_carlo_return(
    rollout: TensorDictBase,
    *,
    gamma: float,
    reward_key: NestedKey = ("next", "reward"),
    done_key: NestedKey = ("next", "done"),
    out_key: NestedKey = "value_target",
) -> TensorDictBase:
    """Write the discounted return-to-go ``R_t = sum_k gamma^k r_{t+k}`` (TorchRL's ``reward2go``).

    Args:
        rollout: ``[..., T]`` transitions with time along the last batch dim.
        gamma: discount factor.
        reward_key: per-step reward (``[..., T, 1]``).
        done_key: per-step episode end (``[..., T, 1]``).
        out_key: where ``R`` is written (``[..., T, 1]``).

    Returns:
        ``rollout`` with ``out_key`` set.
    """
    reward = rollout.get(reward_key)
    done = rollout.get(done_key).clone()
    done[..., -1, :] = True  # close every trajectory at the end of the batch
    rollout.set(out_key, reward2go(reward, done, gamma, time_dim=-2).reshape(reward.shape))
    return rollout


def _value_and_return(loss: LossModule, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """``V(s)`` from the loss's value network and the stored return ``R``, both flat ``[N]``."""
    value = loss.value_network(tensordict.copy()).get(loss.tensor_keys.value).reshape(-1)
    return value, tensordict.get(loss.tensor_keys.value_target).reshape(-1).to(value.dtype)


def episode_returns(episode_id: torch.Tensor, reward: torch.Tensor, gamma: float) -> torch.Tensor:
    """Discounted return-to-go per step of flat, time-ordered episodes (an episode ends where the id changes).

    :func:`monte_carlo_return` on a ``[N]`` batch whose ``done`` marks each episode's last step.

    Args:
        episode_id: ``[N]`` episode id of every step.
        reward: ``[N]`` per-step reward.
        gamma: discount factor.

    Returns:
        ``[N]`` returns-to-go.

    Examples:
        >>> episode_returns(torch.tensor([0, 0, 1]), torch.tensor([0.0, -1.0, -1.0]), 0.5).tolist()
        [-0.5, -1.0, -1.0]
    """
    last = torch.ones_like(episode_id, dtype=torch.bool)
    last[:-1] = episode_id[1:] != episode_id[:-1]
    steps = TensorDict({("next", "reward"): reward.unsqueeze(-1), ("next", "done"): last.unsqueeze(-1)},
                       [episode_id.numel()])
    return monte_carlo_return(steps, gamma=gamma)["value_target"].reshape(-1)


def crash_steps(episode_id: torch.Tensor, terminated: torch.Tensor, k: int) -> torch.Tensor:
    """Flag the last ``k`` transitions of every failed episode (those that led to the crash).

    Args:
        episode_id: episode id of every transition of time-ordered episodes, ``[N]``.
        terminated: the per-transition failure flag, ``[N]`` (any dtype; non-zero is a failure).
        k: transitions flagged per failure (``k <= 0``: none).

    Returns:
        ``[N]`` bool, the ``crash`` key :class:`AWRBCLoss` reads with ``filter_crashes``.

    Examples:
        >>> crash_steps(torch.tensor([0, 0, 0, 1, 1]), torch.tensor([0, 0, 1, 0, 0]), 2).tolist()
        [False, True, True, False, False]
    """
    crash = torch.zeros(episode_id.numel(), dtype=torch.bool)
    if k <= 0:
        return crash
    for end in torch.nonzero(terminated.reshape(-1) > 0).reshape(-1).tolist():
        start = end
        while start > 0 and end - start + 1 < k and episode_id[start - 1] == episode_id[end]:
            start -= 1
        crash[start:end + 1] = True
    return crash
