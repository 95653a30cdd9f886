r"""Offline finetuning of a policy on merged rollouts, transitions drawn by episode weight.

The data are time-ordered episodes (all rounds of an arm merged). The sparse reward is
``r_t = failure_reward * 1[t is a failure]``; the value target is its discounted return-to-go
(:func:`~torchrl_crit.objectives.episode_returns`); the objective adds the keys it reads
(:func:`~torchrl_crit.evolve.builders.make_loss`: e.g. AWR's ``crash`` flags). Minibatches come from a TorchRL replay buffer whose
:class:`~torchrl_crit.data.samplers.EpisodeWeightSampler` draws transition ``i`` with probability
``w_e(i) / sum_j w_e(j)`` (``w_e = exp(episode_final_log_weight)``), so the loss itself is unweighted.
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import LazyMemmapStorage, RandomSampler, TensorDictReplayBuffer
from tqdm.auto import tqdm

from torchrl_crit.config.schema import OptimSchema, group_config
from torchrl_crit.data.samplers import EpisodeWeightSampler
from torchrl_crit.domains.base import PerturbationDomain
from torchrl_crit.evolve.builders import make_loss
from torchrl_crit.objectives import episode_returns

__all__ = ["finetune"]


def finetune(start: nn.Module, data: TensorDictBase, *, episode_id: torch.Tensor, domain: PerturbationDomain,
             loss: Any, optim: OptimSchema | Any, value_hidden: tuple[int, ...], seed: int, scratch_dir: Path,
             logger: Any = None, tag: str = "finetune", progress: bool = False) -> tuple[nn.Module, dict[str, Any]]:
    """Finetune a copy of ``start`` on ``data`` with the objective of the ``loss`` group.

    Args:
        start: the policy to start from (not changed).
        data: time-ordered transitions with ``observation``, ``action``, ``("next", "terminated")``
            and ``episode_final_log_weight``.

    Keyword Args:
        episode_id: a distinct id per episode of ``data``, ``[N]``.
        domain: gives the value network, the action bounds and (offline PPO) the task ids.
        loss: the ``loss`` group (``failure_reward``, ``gamma`` and the objective's own; its schema's
            dataclass or a config it is built from, :func:`~torchrl_crit.config.schema.group_config`).
        optim: the ``optim`` group (``lr``, ``steps``, ``batch_size``, ``critic_warmup``).
        value_hidden: hidden widths of the value network.
        seed: seeds the value network's initialisation and the minibatch draws.
        scratch_dir: the replay buffer's memory-mapped storage (removed before and after).
        logger: a TorchRL logger for ``{tag}/loss_policy`` (optional).
        tag: the log's prefix and the progress bar's label.
        progress: show a progress bar.

    Returns:
        The finetuned policy and ``{"transitions", "history", **loss metadata}``.
    """
    loss, optim = group_config("loss", loss), group_config("optim", optim)
    data = data.copy()
    terminated = data["next", "terminated"].reshape(-1).float()
    data["value_target"] = episode_returns(episode_id, terminated * loss.failure_reward, loss.gamma).unsqueeze(-1)
    low, high = domain.action_low, domain.action_high  # TanhNormal log-prob is -inf at the bounds
    data["action"] = data["action"].clamp(low + 1e-3 * (high - low), high - 1e-3 * (high - low))
    torch.manual_seed(seed)
    actor = copy.deepcopy(start)
    value = domain.make_value(value_hidden)
    loss_fn, data, metadata, sampling, target_updater = make_loss(loss, actor, value, domain, data, start,
                                                                   episode_id=episode_id)
    if sampling not in ("episode_weight", "uniform"):
        raise ValueError(f"loss.sampling={sampling!r}: use 'episode_weight' or 'uniform'")
    shutil.rmtree(scratch_dir, ignore_errors=True)  # left over by a run killed mid-training
    rb = TensorDictReplayBuffer(storage=LazyMemmapStorage(data.numel(), scratch_dir=scratch_dir),
                                sampler=EpisodeWeightSampler() if sampling == "episode_weight" else RandomSampler(),
                                batch_size=optim.batch_size, generator=torch.Generator().manual_seed(seed))
    rb.extend(data)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=optim.lr)
    history = []
    warmup = optim.critic_warmup  # steps that train everything but the policy term
    # a loss with a critic sub-loss computes only that one in the warmup (TorchRL's TD3 scripts call
    # value_loss alone between actor updates): the policy term's pass over every candidate is not wasted
    critic_loss = getattr(loss_fn, "qvalue_loss", None)
    for step in tqdm(range(optim.steps), desc=tag, disable=not progress, leave=False):
        batch = rb.sample()
        if step < warmup and critic_loss is not None:
            loss_q, meta_q = critic_loss(batch)
            out = {"loss_qvalue": loss_q, **{k: torch.as_tensor(v).detach().float() for k, v in meta_q.items()}}
        else:
            out = loss_fn(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_") and (step >= warmup or k != "loss_policy"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        if target_updater is not None:
            target_updater.step()
        if step % 50 == 0 or step == optim.steps - 1:
            history.append({"step": step, **{k: float(v.detach()) for k, v in out.items() if v.numel() == 1}})
            if logger is not None and "loss_policy" in out:
                logger.log_scalar(f"{tag}/loss_policy", out["loss_policy"].item(), step=step)
    shutil.rmtree(scratch_dir, ignore_errors=True)
    return actor, {"transitions": int(data.numel()), "history": history, **metadata}
