r"""Choosing demonstrations by criticality of their initial state, with importance weights.

Demonstration-level proposal (METHOD.md), per task ``t`` with ``N_t`` demos:

.. math::

    q_t(i) = \epsilon / N_t + (1 - \epsilon)\, \kappa(C(s_0^i)) / \textstyle\sum_{j \in t} \kappa(C(s_0^j)),
    \qquad q(i) = \frac{N_t}{N} q_t(i), \qquad w_i = \frac{1/N}{q(i)}

Per-task stratification allocates the draws to tasks in proportion to their demos, so that no
task dominates; without it ``q`` is one mixture over all demos. The random-control arm draws
the same number uniformly without replacement, stratified the same way (so the two arms hold the
same number of demos of every task). A per-task split's remainder goes to tasks by a seeded draw
among the tied ones, not always the first. The manifest records a hash of the source dataset's
episode list and tasks (and of the curated dataset's), and training refuses a dataset whose hash
differs.

RoboTwin variant: ``score = (1 - alpha) C + alpha f_fail`` with ``f_fail`` a per-task normalised
nearest-neighbour failure density; priorities ``1 + strength * sigmoid((score - center) / T)``
capped at ``max_ratio`` times the bucket's smallest; per-task buckets mix a uniform floor
(35%) with the priorities; training replays the full dataset 10% of the time.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_ext.initial_state import EpisodeInitialStates
from torchrl_crit.core.io import atomic_write_json
from torchrl_crit.core.proposal import ProposalConfig, mixture_proposal

__all__ = [
    "MANIFEST_NAME",
    "episode_list_hash",
    "RoboTwinConfig",
    "Selection",
    "SelectionConfig",
    "audit_seed_disjoint",
    "demonstration_proposal",
    "failure_density",
    "random_selection",
    "robotwin_priorities",
    "robotwin_selection",
    "select_demonstrations",
]

#: File name of a selection manifest inside a curated dataset's ``meta/`` folder.
MANIFEST_NAME = "crit_manifest.json"


def episode_list_hash(meta: Any) -> str:
    """sha256 of a LeRobot dataset's episode list: every episode's index, tasks and length.

    Args:
        meta: a ``LeRobotDatasetMetadata`` (``dataset.meta``).

    Returns:
        A hex digest; equal for two datasets with the same episodes and tasks in the same order.
    """
    import hashlib

    episodes = meta.episodes
    rows = [[int(e), list(t) if isinstance(t, (list, tuple)) else [str(t)], int(b) - int(a)]
            for e, t, a, b in zip(episodes["episode_index"], episodes["tasks"], episodes["dataset_from_index"],
                                  episodes["dataset_to_index"], strict=True)]
    return hashlib.sha256(json.dumps(rows, sort_keys=True).encode()).hexdigest()


@dataclass
class SelectionConfig:
    """Settings of criticality-guided demonstration selection (LIBERO defaults).

    Args:
        num_demos: demonstrations to draw (LIBERO: ~1,000).
        proposal: ``epsilon`` (uniform floor of ``q``), ``kappa`` and ``beta`` of the mixture;
            the gate, guard and value settings are per-step and do not apply to a one-shot draw.
        stratify: allocate draws per task in proportion to its demos.
        replacement: draw with replacement (multiplicities > 1 possible).
        seed: seed of the draws.
    """

    num_demos: int = 1000
    # epsilon 0.1, not ProposalConfig's per-step 0.01: the paper gives 0.1 for its real-robot pool;
    # LIBERO does not state one, so the same value is used
    proposal: ProposalConfig = field(default_factory=lambda: ProposalConfig(epsilon=0.1))
    stratify: bool = True
    replacement: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if self.num_demos < 1:
            raise ValueError("num_demos must be >= 1")
        p = self.proposal
        if p.kappa == "value" or any(v is not None for v in (p.gate_threshold, p.gate_ratio, p.guard_threshold)):
            raise ValueError("demonstration selection uses only epsilon, kappa ('identity'/'exp') and beta of the "
                             f"proposal; drop the per-step settings from {p}")


@dataclass
class RoboTwinConfig:
    """The RoboTwin selection recipe; defaults are the paper's.

    Args:
        num_demos: demonstrations in the selected subset (paper: 5,000-episode IS subset).
        alpha: weight of the failure density in the score (0.5).
        n_neighbors: neighbours for the failure density (not given by the paper: 5).
        temperature: sigmoid temperature (0.15).
        center: priority centre (0.5).
        strength: priority strength (4.0): priorities span ``[1, 1 + strength]``.
        max_weight_ratio: cap of a priority relative to the bucket's smallest (5x).
        uniform_floor: share of every task bucket drawn uniformly (35%).
        replay_fraction: share of training samples replayed from the full dataset (10%).
        replacement: draw with replacement.
        seed: seed of the draws.
    """

    num_demos: int = 5000
    alpha: float = 0.5
    n_neighbors: int = 5
    temperature: float = 0.15
    center: float = 0.5
    strength: float = 4.0
    max_weight_ratio: float = 5.0
    uniform_floor: float = 0.35
    replay_fraction: float = 0.1
    replacement: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError("alpha must lie in [0, 1]")
        if not 0.0 < self.uniform_floor <= 1.0:
            raise ValueError("uniform_floor must lie in (0, 1]")
        if not 0.0 <= self.replay_fraction < 1.0:
            raise ValueError("replay_fraction must lie in [0, 1)")
        if self.max_weight_ratio < 1.0 or self.temperature <= 0:
            raise ValueError("max_weight_ratio must be >= 1 and temperature > 0")


@dataclass
class Selection:
    """Selected demonstrations with their scores, proposal and weights (a manifest's content).

    Attributes:
        episode_index: selected episodes of the source dataset (unique).
        multiplicity: times each was drawn.
        task: task of each.
        s0_hash: hash of each initial state.
        score: criticality score used for the proposal.
        q: proposal probability of each over the whole pool.
        weight: importance weight ``P(i) / q(i)`` with ``P`` uniform over the pool.
        arm: ``"criticality"``, ``"random"`` or ``"robotwin"``.
        config: the settings that produced it.
        replay_fraction: share of training samples replayed uniformly from the full dataset.
        source: source dataset description (repo id, revision, episodes).
        pool_size: number of demonstrations scored.
        curated_episode_index: index of each episode in the curated dataset, once written.
        curated_episodes_sha256: :func:`episode_list_hash` of the curated dataset, once written
            (the source's is ``source["episodes_sha256"]``).
    """

    episode_index: np.ndarray
    multiplicity: np.ndarray
    task: list[str]
    s0_hash: list[str]
    score: np.ndarray
    q: np.ndarray
    weight: np.ndarray
    arm: str
    config: dict[str, Any]
    replay_fraction: float = 0.0
    source: dict[str, Any] = field(default_factory=dict)
    pool_size: int = 0
    curated_episode_index: np.ndarray | None = None
    curated_episodes_sha256: str | None = None

    @property
    def num_draws(self) -> int:
        return int(self.multiplicity.sum())

    def episode_weights(self) -> dict[int, float]:
        """``{episode_index: multiplicity}``: how often a training sampler should draw each."""
        return {int(e): float(m) for e, m in zip(self.episode_index, self.multiplicity, strict=True)}

    def to_dict(self) -> dict[str, Any]:
        """The manifest as plain data."""
        episodes = [
            {"episode_index": int(e), "task": t, "s0_hash": h, "score": float(s), "q": float(q),
             "weight": float(w), "multiplicity": int(m)}
            for e, t, h, s, q, w, m in zip(self.episode_index, self.task, self.s0_hash, self.score, self.q,
                                           self.weight, self.multiplicity, strict=True)
        ]
        if self.curated_episode_index is not None:
            for entry, c in zip(episodes, self.curated_episode_index, strict=True):
                entry["curated_episode_index"] = int(c)
        return {
            "format": "torchrl-crit/selection-manifest/v1",
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "arm": self.arm, "config": self.config, "replay_fraction": self.replay_fraction,
            "source": self.source, "pool_size": self.pool_size, "num_draws": self.num_draws,
            **({"curated_episodes_sha256": self.curated_episodes_sha256} if self.curated_episodes_sha256 else {}),
            "episodes": episodes,
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the manifest JSON atomically."""
        return atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> Selection:
        """Read a manifest written by :meth:`save`."""
        data = json.loads(Path(path).read_text())
        if data.get("format") != "torchrl-crit/selection-manifest/v1":
            raise ValueError(f"{path} is not a torchrl-crit selection manifest")
        eps = data["episodes"]

        def col(name, dtype=None):
            values = [e[name] for e in eps]
            return np.asarray(values, dtype=dtype) if dtype is not None else values

        return cls(
            episode_index=col("episode_index", np.int64), multiplicity=col("multiplicity", np.int64),
            task=col("task"), s0_hash=col("s0_hash"), score=col("score", np.float64), q=col("q", np.float64),
            weight=col("weight", np.float64), arm=data["arm"], config=data["config"],
            replay_fraction=float(data.get("replay_fraction", 0.0)), source=data.get("source", {}),
            pool_size=int(data.get("pool_size", 0)),
            curated_episode_index=(col("curated_episode_index", np.int64)
                                   if eps and "curated_episode_index" in eps[0] else None),
            curated_episodes_sha256=data.get("curated_episodes_sha256"),
        )

    def check_dataset(self, meta: Any, *, curated: bool, name: str = "the dataset") -> None:
        """Refuse a dataset that is not the one this manifest was drawn from (or written to).

        Args:
            meta: the ``LeRobotDatasetMetadata`` of the dataset about to be trained on.
            curated: whether it is the curated dataset (else the source).
            name: how to name it in the message.

        Raises:
            ValueError: naming both datasets, when the episode-list hashes differ (a manifest
                without a hash, from an older version, is accepted).
        """
        expected = self.curated_episodes_sha256 if curated else self.source.get("episodes_sha256")
        if expected is None:
            return
        got = episode_list_hash(meta)
        if got != expected:
            drawn_from = self.source.get("repo_id", "an unnamed dataset")
            kind = "curated dataset written from" if curated else "dataset"
            raise ValueError(
                f"the selection manifest belongs to the {kind} {drawn_from!r} (episode list sha256 "
                f"{expected[:12]}...), but {name} ({int(meta.total_episodes)} episodes, sha256 {got[:12]}...) "
                "has other episodes or tasks: select again on this dataset, or train on the one it was drawn from")


def _task_groups(tasks: Sequence[str]) -> dict[str, np.ndarray]:
    groups: dict[str, list[int]] = {}
    for i, t in enumerate(tasks):
        groups.setdefault(t, []).append(i)
    return {t: np.asarray(v) for t, v in groups.items()}


def _allocate(total: int, sizes: Sequence[int], generator: torch.Generator | None = None) -> np.ndarray:
    """Split ``total`` draws in proportion to ``sizes`` (largest remainder; ties broken by a seeded draw)."""
    sizes = np.asarray(sizes, dtype=np.float64)
    exact = total * sizes / sizes.sum()
    base = np.floor(exact).astype(np.int64)
    remainder = total - base.sum()
    shuffle = (torch.randperm(len(sizes), generator=generator).numpy() if generator is not None
               else np.arange(len(sizes)))
    fraction = np.round(exact - base, 12)  # equal remainders compare equal
    order = shuffle[np.argsort(-fraction[shuffle], kind="stable")]  # largest first, ties in shuffled order
    base[order[:remainder]] += 1
    return base


def _check_pool(pool: EpisodeInitialStates, num_demos: int, stratify: bool) -> None:
    if len(pool) == 0:
        raise ValueError("the pool holds no demonstrations: extract_initial_states found no episodes to select from")
    if isinstance(num_demos, bool) or int(num_demos) != num_demos or num_demos < 1:
        raise ValueError(f"num_demos must be a whole number >= 1, got {num_demos!r}")
    tasks = len(set(pool.task))
    if stratify and num_demos < tasks:
        raise ValueError(f"num_demos={num_demos} is smaller than the pool's {tasks} tasks: a stratified draw gives "
                         "every task at least one demonstration; raise num_demos or pass stratify=False")


def demonstration_proposal(
    scores: torch.Tensor, tasks: Sequence[str], *, proposal: ProposalConfig, stratify: bool = True,
) -> torch.Tensor:
    """``q(i)`` over all demos: per task ``(N_t / N) q_t(i)`` (stratified) or one mixture.

    Args:
        scores: ``C(s0)`` per demo, ``[N]``.
        tasks: task of each demo.
        proposal: the mixture's ``epsilon`` (uniform floor), ``kappa``, ``beta`` and ``defensive_weight``
            (over demos ``P`` is uniform, so ``P_tau = P``: the defensive share adds to the floor).
        stratify: per-task stratification.

    Returns:
        ``[N]`` float64 probabilities summing to 1.
    """
    scores = torch.as_tensor(scores, dtype=torch.float64).reshape(-1)
    if len(tasks) != scores.numel():
        raise ValueError(f"{len(tasks)} tasks for {scores.numel()} scores: one task per demonstration")
    mixture = {"epsilon": proposal.epsilon, "kappa": proposal.kappa, "beta": proposal.beta,
               "defensive_weight": proposal.defensive_weight}
    if not stratify:
        return mixture_proposal(scores, **mixture)
    q = torch.zeros_like(scores)
    n = scores.numel()
    for members in _task_groups(tasks).values():
        idx = torch.as_tensor(members)
        q_t = mixture_proposal(scores[idx], **mixture)
        q[idx] = (len(members) / n) * q_t  # q(i) = (N_t / N) q_t(i)
    return q


def _draw_within(
    probs: torch.Tensor, count: int, *, replacement: bool, generator: torch.Generator
) -> torch.Tensor:
    if count == 0:
        return torch.empty(0, dtype=torch.long)
    if not replacement and count > int((probs > 0).sum()):
        raise ValueError(
            f"cannot draw {count} demonstrations without replacement from {int((probs > 0).sum())}: "
            "lower num_demos or draw with replacement"
        )
    return torch.multinomial(probs, count, replacement=replacement, generator=generator)


def _source_info(dataset: Any | None) -> dict[str, Any]:
    if dataset is None:
        return {}
    meta = dataset.meta
    info_path = Path(meta.root) / "meta" / "info.json"
    import hashlib

    fingerprint = hashlib.sha1(info_path.read_bytes()).hexdigest()[:16] if info_path.exists() else None
    return {"repo_id": dataset.repo_id, "revision": getattr(dataset, "revision", None),
            "info_sha1": fingerprint, "total_episodes": int(meta.total_episodes),
            "total_frames": int(meta.total_frames), "episodes_sha256": episode_list_hash(meta)}


def _selection_from_draws(
    pool: EpisodeInitialStates, draws: torch.Tensor, scores: torch.Tensor, q: torch.Tensor, *,
    arm: str, config: dict, dataset: Any | None, replay_fraction: float = 0.0,
) -> Selection:
    counts = torch.bincount(draws, minlength=len(pool))
    chosen = torch.nonzero(counts).squeeze(-1)
    hashes = pool.hashes()
    n = len(pool)
    return Selection(
        episode_index=pool.episode_index[chosen.numpy()],
        multiplicity=counts[chosen].numpy().astype(np.int64),
        task=[pool.task[i] for i in chosen.tolist()],
        s0_hash=[hashes[i] for i in chosen.tolist()],
        score=scores[chosen].numpy().astype(np.float64),
        q=q[chosen].numpy(),
        weight=((1.0 / n) / q[chosen]).numpy(),  # w = P(i) / q(i), P uniform over the pool
        arm=arm, config=config, replay_fraction=replay_fraction, source=_source_info(dataset), pool_size=n,
    )


def _stratified_draws(pool, within: dict[str, torch.Tensor], total: int, replacement: bool,
                      generator: torch.Generator) -> torch.Tensor:
    groups = _task_groups(pool.task)
    counts = _allocate(total, [len(m) for m in groups.values()], generator)
    draws = []
    for (task, members), count in zip(groups.items(), counts, strict=True):
        local = _draw_within(within[task], int(count), replacement=replacement, generator=generator)
        draws.append(torch.as_tensor(members)[local])
    return torch.cat(draws)


def select_demonstrations(
    pool: EpisodeInitialStates,
    criticality: Callable[[torch.Tensor], torch.Tensor] | torch.Tensor,
    config: SelectionConfig | None = None,
    *,
    dataset: Any | None = None,
) -> Selection:
    """Draw demonstrations by ``q(i)`` (criticality arm).

    Args:
        pool: initial states and tasks of the candidate demos.
        criticality: ``C(s0)`` per demo (``[N]``), or a callable mapping states ``[N, D]`` to it
            (e.g. ``lambda s: torch.sigmoid(model(s))``).
        config: selection settings.
        dataset: the source dataset (recorded in the manifest).

    Returns:
        The :class:`Selection`.
    """
    config = config or SelectionConfig()
    _check_pool(pool, config.num_demos, config.stratify)
    scores = criticality if isinstance(criticality, torch.Tensor) else criticality(pool.states)
    scores = torch.as_tensor(scores, dtype=torch.float64).reshape(-1).detach()
    if scores.numel() != len(pool):
        raise ValueError(f"{scores.numel()} scores for {len(pool)} demonstrations")
    q = demonstration_proposal(scores, pool.task, proposal=config.proposal, stratify=config.stratify)
    generator = torch.Generator().manual_seed(config.seed)
    if config.stratify:
        within = {t: q[torch.as_tensor(m)] / q[torch.as_tensor(m)].sum() for t, m in _task_groups(pool.task).items()}
        draws = _stratified_draws(pool, within, config.num_demos, config.replacement, generator)
    else:
        draws = _draw_within(q, config.num_demos, replacement=config.replacement, generator=generator)
    return _selection_from_draws(pool, draws, scores, q, arm="criticality", config=asdict(config), dataset=dataset)


def random_selection(
    pool: EpisodeInitialStates, num_demos: int, *, seed: int = 0, dataset: Any | None = None, stratify: bool = True,
) -> Selection:
    """The random-control arm: ``num_demos`` demos uniformly without replacement.

    ``stratify`` (default, as :class:`SelectionConfig`) allocates them to tasks exactly as the
    criticality arm does (in proportion to each task's demos), then draws uniformly within each
    task; ``q(i) = (N_t / N)(1 / N_t) = 1 / N`` either way, so every weight is 1.

    Raises:
        ValueError: on an empty pool, ``num_demos < 1``, more demos than the pool (or a task)
            holds, or fewer demos than tasks when stratified.
    """
    _check_pool(pool, num_demos, stratify)
    n = len(pool)
    if num_demos > n:
        raise ValueError(f"cannot draw {num_demos} of {n} demonstrations without replacement")
    q = torch.full((n,), 1.0 / n, dtype=torch.float64)
    generator = torch.Generator().manual_seed(seed)
    if stratify:
        within = {t: torch.full((len(m),), 1.0 / len(m), dtype=torch.float64) for t, m in _task_groups(pool.task).items()}
        draws = _stratified_draws(pool, within, num_demos, False, generator)
    else:
        draws = torch.randperm(n, generator=generator)[:num_demos]
    return _selection_from_draws(pool, draws, torch.zeros(n, dtype=torch.float64), q, arm="random",
                                 config={"num_demos": num_demos, "seed": seed, "stratify": stratify}, dataset=dataset)


def failure_density(
    states: torch.Tensor, tasks: Sequence[str], failed_states: torch.Tensor, failed_tasks: Sequence[str],
    *, n_neighbors: int = 5,
) -> torch.Tensor:
    r"""Per-task normalised failure density of each state, in ``[0, 1]``.

    ``d_i`` is the mean distance of ``s0_i`` to its ``k`` nearest failed-rollout states of the same
    task (scikit-learn ``NearestNeighbors``); within each task
    :math:`f_i = (d_{max} - d_i) / (d_{max} - d_{min})`, so the demo closest to failures gets 1.
    Tasks without failures get 0.
    """
    from sklearn.neighbors import NearestNeighbors

    states = torch.as_tensor(states, dtype=torch.float64).numpy()
    failed = torch.as_tensor(failed_states, dtype=torch.float64).numpy()
    out = np.zeros(len(states))
    failed_groups = _task_groups(failed_tasks)
    for task, members in _task_groups(tasks).items():
        if task not in failed_groups:
            continue
        ref = failed[failed_groups[task]]
        knn = NearestNeighbors(n_neighbors=min(n_neighbors, len(ref))).fit(ref)
        dist = knn.kneighbors(states[members])[0].mean(1)
        span = dist.max() - dist.min()
        out[members] = (dist.max() - dist) / span if span > 0 else 1.0
    return torch.from_numpy(out)


def robotwin_priorities(score: torch.Tensor, tasks: Sequence[str], config: RoboTwinConfig) -> torch.Tensor:
    """Capped-sigmoid priorities ``1 + strength * sigmoid((score - center) / T)``, ratio-capped per task."""
    score = torch.as_tensor(score, dtype=torch.float64)
    priority = 1.0 + config.strength * torch.sigmoid((score - config.center) / config.temperature)
    for members in _task_groups(tasks).values():
        idx = torch.as_tensor(members)
        floor = priority[idx].min()
        priority[idx] = priority[idx].clamp(max=config.max_weight_ratio * floor)  # max / min <= ratio
    return priority


def robotwin_selection(
    pool: EpisodeInitialStates,
    criticality: torch.Tensor,
    failed_states: torch.Tensor,
    failed_tasks: Sequence[str],
    config: RoboTwinConfig | None = None,
    *,
    dataset: Any | None = None,
) -> Selection:
    r"""The RoboTwin recipe: score mix, capped-sigmoid priorities, per-task buckets with a floor.

    Within task bucket ``t``: :math:`q_t(i) = \text{floor}/N_t + (1 - \text{floor})\, p_i / \sum_t p`.
    """
    config = config or RoboTwinConfig()
    crit = torch.as_tensor(criticality, dtype=torch.float64).reshape(-1)
    density = failure_density(pool.states, pool.task, failed_states, failed_tasks, n_neighbors=config.n_neighbors)
    score = (1 - config.alpha) * crit + config.alpha * density
    priority = robotwin_priorities(score, pool.task, config)
    n = len(pool)
    q = torch.zeros(n, dtype=torch.float64)
    within = {}
    for task, members in _task_groups(pool.task).items():
        idx = torch.as_tensor(members)
        q_t = config.uniform_floor / len(members) + (1 - config.uniform_floor) * priority[idx] / priority[idx].sum()
        within[task] = q_t
        q[idx] = (len(members) / n) * q_t
    generator = torch.Generator().manual_seed(config.seed)
    draws = _stratified_draws(pool, within, config.num_demos, config.replacement, generator)
    return _selection_from_draws(pool, draws, score, q, arm="robotwin", config=asdict(config), dataset=dataset,
                                 replay_fraction=config.replay_fraction)


def audit_seed_disjoint(train: Iterable[tuple[str, int]], evaluation: Iterable[tuple[str, int]]) -> None:
    """Fail loudly if any ``(task, seed)`` is used for both training and evaluation.

    Raises:
        ValueError: listing the overlapping pairs.
    """
    overlap = sorted(set(map(tuple, train)) & set(map(tuple, evaluation)))
    if overlap:
        raise ValueError(
            f"{len(overlap)} (task, seed) pairs are in both the training and the evaluation set, "
            f"e.g. {overlap[:5]}: training seeds must be disjoint from evaluation seeds"
        )
