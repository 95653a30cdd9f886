"""Whole-episode records from TorchRL collectors: outcome, log W and the states seen.

Collectors cut trajectories at batch boundaries; the loop and the evaluations need complete
episodes with their outcome and final ``log W``, gathered so that the sample is not biased
toward short episodes. :func:`collect_episodes` returns them as :class:`EpisodeRecords`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from torchrl_crit.core import keys

__all__ = ["EpisodeRecords", "collect_episodes"]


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


def _env_rows(batch: TensorDictBase) -> list[TensorDictBase]:
    """The batch as one time-ordered row per sub-env.

    Collectors return ``[T]`` (one env), ``[B, T]`` (a batched env) or, from several collectors
    stacked in a fixed order (``RayCollector(sync=True)``), ``[C, T]`` / ``[C, B, T]``: time is
    always the last dim, so every leading index is one env.
    """
    if batch.ndim == 1:
        return [batch]
    flat = batch.reshape(-1, batch.shape[-1])
    return [flat[b] for b in range(flat.shape[0])]


def collect_episodes(
    collector_factory: Callable[[int], object],
    episodes: int,
    failed_fn: Callable[[TensorDictBase], bool],
    *,
    keep_steps: bool = True,
    progress: bool = True,
    desc: str = "episodes",
) -> EpisodeRecords:
    """Run a collector until ``episodes`` complete episodes are gathered, without selection bias.

    Trajectories that cross batch boundaries are stitched together. Every sub-env contributes
    its *first* ``ceil(episodes / B)`` episodes (then the list is cut to ``episodes`` in a fixed
    env-major order): stopping at the first ``episodes`` to *finish* would favour short ones
    (failures finish early), and dropping trajectories cut by a batch edge would favour them too.

    Args:
        collector_factory: ``f(total_frames) -> collector``; called with ``-1`` (run until stopped).
        episodes: number of complete episodes wanted.
        failed_fn: the domain's failure rule on one episode's transitions.
        keep_steps: keep the transitions (for labels and replay), else only outcomes.
        progress: show a tqdm bar.
        desc: the bar's label.

    Returns:
        :class:`EpisodeRecords`.
    """
    collector = collector_factory(-1)
    per_env: list[list[tuple[TensorDictBase, bool, float]]] | None = None
    partial: list[list[TensorDictBase]] = []
    quota = 0
    bar = tqdm(total=episodes, desc=desc, disable=not progress, leave=False)
    try:
        for batch in collector:
            rows = _env_rows(batch)
            if per_env is None:
                per_env = [[] for _ in rows]
                partial = [[] for _ in rows]
                quota = -(-episodes // len(rows))
            for b, row in enumerate(rows):
                done = row["next", "done"].reshape(-1)
                start = 0
                for end in (torch.nonzero(done).reshape(-1) + 1).tolist():
                    pieces = [*partial[b], row[start:end]]
                    partial[b] = []
                    start = end
                    if len(per_env[b]) < quota:
                        episode = torch.cat(pieces) if len(pieces) > 1 else pieces[0]
                        log_w = float(episode["next", keys.EPISODE_LOG_WEIGHT][-1]) if (
                            "next", keys.EPISODE_LOG_WEIGHT) in episode.keys(True) else 0.0
                        per_env[b].append((episode if keep_steps else None, bool(failed_fn(episode)), log_w,
                                           int(episode.numel())))
                if start < row.shape[0]:
                    partial[b].append(row[start:])
            bar.n = min(episodes, sum(len(e) for e in per_env))
            bar.refresh()
            if all(len(e) >= quota for e in per_env):
                break
    finally:
        collector.shutdown()
        bar.close()
    if per_env is None:
        raise RuntimeError(f"the collector yielded no batch (check its total_frames); {episodes} episodes wanted")
    gathered = [ep for env_eps in per_env for ep in env_eps][:episodes]
    failed = torch.tensor([g[1] for g in gathered], dtype=torch.bool)
    log_w = torch.tensor([g[2] for g in gathered], dtype=torch.float64)
    length = torch.tensor([g[3] for g in gathered], dtype=torch.long)
    steps = None
    if keep_steps and gathered:
        parts = []
        for i, (episode, _, _, _) in enumerate(gathered):
            episode = episode.exclude("collector").clone()
            episode.set("episode", torch.full((episode.numel(),), i, dtype=torch.long))
            episode.set("step", torch.arange(episode.numel()))
            episode.set(keys.EPISODE_FINAL_LOG_WEIGHT,
                        torch.full((episode.numel(),), float(log_w[i]), dtype=torch.float64))
            parts.append(episode)
        steps = torch.cat(parts)
    return EpisodeRecords(failed=failed, log_weight=log_w, length=length, steps=steps)
