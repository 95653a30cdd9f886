"""Whole-episode records from TorchRL collectors: outcome, log W and the states seen.

Collectors cut trajectories at batch boundaries; the loop and the evaluations need complete
episodes with their outcome and final ``log W``. :func:`collect_episodes` runs a collector
until enough episodes have *started and ended* inside the collected batches and returns them
as :class:`EpisodeRecords`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from torchrl_crit.core import keys

__all__ = ["EpisodeRecords", "collect_episodes", "split_episodes"]


@dataclass
class EpisodeRecords:
    """Per-episode outcomes and weights, plus the per-step data of every episode.

    Attributes:
        failed: ``[E]`` bool outcome of each episode.
        log_weight: ``[E]`` float64 final ``log W``.
        length: ``[E]`` steps of each episode.
        steps: the episodes' transitions concatenated (``[sum(length)]``), with
            ``"episode"`` (0..E-1) and ``"step"`` (time index) entries added.
    """

    failed: torch.Tensor
    log_weight: torch.Tensor
    length: torch.Tensor
    steps: TensorDictBase | None = None
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.failed.numel())


def split_episodes(
    batch: TensorDictBase,
    failed_fn: Callable[[TensorDictBase], bool],
    *,
    traj_key=("collector", "traj_ids"),
    step_count_key: str | None = "step_count",
) -> list[tuple[TensorDictBase, bool, float]]:
    """Complete episodes of a collected batch as ``(transitions, failed, log W)``.

    An episode counts when its last stored transition is ``done`` and (with ``step_count_key``)
    its first one has step count 0; partial trajectories at the batch edges are dropped.
    """
    batch = batch.reshape(-1)
    traj = batch.get(traj_key)
    out = []
    for tid in torch.unique(traj):
        episode = batch[traj == tid]
        if not bool(episode["next", "done"][-1]):
            continue
        if step_count_key is not None and step_count_key in episode.keys() and int(episode[step_count_key][0]) != 0:
            continue
        log_w = float(episode["next", keys.EPISODE_LOG_WEIGHT][-1]) if (
            "next", keys.EPISODE_LOG_WEIGHT) in episode.keys(True) else 0.0
        out.append((episode, bool(failed_fn(episode)), log_w))
    return out


def collect_episodes(
    collector_factory: Callable[[int], object],
    episodes: int,
    failed_fn: Callable[[TensorDictBase], bool],
    *,
    keep_steps: bool = True,
    progress: bool = True,
    desc: str = "episodes",
) -> EpisodeRecords:
    """Run a collector until ``episodes`` complete episodes are gathered.

    Args:
        collector_factory: ``f(total_frames) -> collector`` (e.g. a ``torchrl.collectors.Collector``).
        episodes: number of complete episodes wanted.
        failed_fn: the domain's failure rule on one episode's transitions.
        keep_steps: keep the transitions (for labels and replay), else only outcomes.
        progress: show a tqdm bar.
        desc: the bar's label.

    Returns:
        The first ``episodes`` complete episodes, as :class:`EpisodeRecords`.
    """
    gathered: list[tuple[TensorDictBase, bool, float]] = []
    collector = collector_factory(-1)
    bar = tqdm(total=episodes, desc=desc, disable=not progress, leave=False)
    try:
        for batch in collector:
            found = split_episodes(batch, failed_fn)
            gathered.extend(found[: episodes - len(gathered)])
            bar.update(min(len(found), bar.total - bar.n))
            if len(gathered) >= episodes:
                break
    finally:
        collector.shutdown()
        bar.close()
    failed = torch.tensor([g[1] for g in gathered], dtype=torch.bool)
    log_w = torch.tensor([g[2] for g in gathered], dtype=torch.float64)
    length = torch.tensor([g[0].numel() for g in gathered], dtype=torch.long)
    steps = None
    if keep_steps and gathered:
        parts = []
        for i, (episode, _, _) in enumerate(gathered):
            episode = episode.clone()
            episode.set("episode", torch.full((episode.numel(),), i, dtype=torch.long))
            episode.set("step", torch.arange(episode.numel()))
            parts.append(episode.exclude("collector"))
        steps = torch.cat(parts)
    return EpisodeRecords(failed=failed, log_weight=log_w, length=length, steps=steps)
