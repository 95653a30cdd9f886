r"""Expanded LIBERO initial-state pools, disjoint from the 50 official evaluation states.

For each seed ``k`` the task's env is seeded and reset: LIBERO's placement samplers draw the
object layout and robosuite adds Gaussian noise (``magnitude`` 0.02 rad, as in the official
states) to the robot's joints; the flattened MuJoCo state after the reset is pool state ``k``.
The audit checks that every pool state is valid (finite, the task's size, reproduced by
``set_init_state``), that the pool has no duplicates, and that no pool state lies within
``tolerance`` (max-abs distance, scikit-learn kNN) of an official state.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_ext.libero.env import make_control_env, official_initial_states
from torchrl_crit.core.io import atomic_path

__all__ = ["InitialStatePool", "PoolAudit", "audit_pool", "generate_initial_state_pool"]

#: Robot joint noise of robosuite's default initialisation (matches the official states).
ROBOT_INIT_NOISE = {"magnitude": 0.02, "type": "gaussian"}


@dataclass
class InitialStatePool:
    """Initial states of one task with the seeds that produced them.

    Attributes:
        suite: suite name.
        task_id: task index in the suite.
        seeds: ``[N]`` int64 env seeds.
        states: ``[N, D]`` float64 states (time + qpos + qvel).
    """

    suite: str
    task_id: int
    seeds: np.ndarray
    states: np.ndarray

    def __len__(self) -> int:
        return len(self.seeds)

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``.npz`` atomically (temp file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:  # a file object: savez adds no suffix
            np.savez(f, suite=self.suite, task_id=self.task_id, seeds=self.seeds, states=self.states)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> InitialStatePool:
        """Read a pool written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            return cls(suite=str(data["suite"]), task_id=int(data["task_id"]), seeds=data["seeds"].astype(np.int64),
                       states=data["states"].astype(np.float64))


def generate_initial_state_pool(suite: str, task_id: int, num_states: int, *, first_seed: int = 100_000,
                                progress: bool = True, **env_kwargs: Any) -> InitialStatePool:
    """Draw ``num_states`` initial states by seeding and resetting the task's env.

    Args:
        suite: suite name, e.g. ``"libero_object"``.
        task_id: task index.
        num_states: pool size (paper: ~1,000 per task).
        first_seed: seeds are ``first_seed, first_seed + 1, ...`` (keep them apart from the seeds
            used elsewhere, e.g. evaluation).
        progress: show a tqdm bar.
        env_kwargs: passed to LIBERO's ``ControlEnv`` (default robot joint noise:
            :data:`ROBOT_INIT_NOISE`).

    Returns:
        :class:`InitialStatePool`.
    """
    from tqdm.auto import tqdm

    if num_states < 1:
        raise ValueError(f"num_states must be >= 1, got {num_states}")
    env_kwargs.setdefault("initialization_noise", ROBOT_INIT_NOISE)
    env = make_control_env(suite, task_id, cameras=False, **env_kwargs)
    seeds = np.arange(first_seed, first_seed + num_states, dtype=np.int64)
    states = []
    try:
        for seed in tqdm(seeds, desc=f"pool {suite}/{task_id}", disable=not progress):
            env.seed(int(seed))
            env.reset()
            states.append(np.asarray(env.sim.get_state().flatten(), dtype=np.float64))
    finally:
        env.close()
    return InitialStatePool(suite=suite, task_id=int(task_id), seeds=seeds, states=np.stack(states))


@dataclass
class PoolAudit:
    """What :func:`audit_pool` measured.

    Attributes:
        num_states: pool size.
        num_distinct: distinct pool states (exact).
        min_distance_to_official: smallest max-abs distance from a pool state to an official one.
        min_distance_within_pool: smallest max-abs distance between two pool states.
        max_replay_error: largest deviation after ``set_init_state`` of a checked state.
    """

    num_states: int
    num_distinct: int
    min_distance_to_official: float
    min_distance_within_pool: float
    max_replay_error: float


def _nearest(reference: np.ndarray, query: np.ndarray, *, exclude_self: bool) -> np.ndarray:
    from sklearn.neighbors import NearestNeighbors

    k = 2 if exclude_self else 1
    nn = NearestNeighbors(n_neighbors=min(k, len(reference)), metric="chebyshev").fit(reference)
    distance, _ = nn.kneighbors(query)
    return distance[:, -1] if exclude_self else distance[:, 0]


def audit_pool(pool: InitialStatePool, *, tolerance: float = 1e-6, replay_checks: int = 5) -> PoolAudit:
    """Check that a pool is valid, duplicate-free and disjoint from the official states.

    Args:
        pool: the pool to audit.
        tolerance: states closer than this (max-abs) count as the same state.
        replay_checks: how many pool states to set in the env and read back.

    Returns:
        :class:`PoolAudit`.

    Raises:
        ValueError: on a wrong state size, non-finite values, duplicates, a state within
            ``tolerance`` of an official one, or a state the env does not reproduce.
    """
    official = official_initial_states(pool.suite, pool.task_id)
    states = np.asarray(pool.states, dtype=np.float64)
    where = f"pool of {pool.suite} task {pool.task_id}"
    if states.ndim != 2 or states.shape[1] != official.shape[1]:
        raise ValueError(f"{where}: states have shape {states.shape}, the task's states are {official.shape[1]}-D")
    if not np.isfinite(states).all():
        raise ValueError(f"{where}: states contain NaN or inf")
    if len(np.unique(pool.seeds)) != len(pool.seeds):
        raise ValueError(f"{where}: repeated seeds")
    distinct = len(np.unique(states, axis=0))
    within = _nearest(states, states, exclude_self=True) if len(states) > 1 else np.array([np.inf])
    if distinct < len(states) or within.min() <= tolerance:
        raise ValueError(f"{where}: {len(states) - distinct} exact duplicates, closest pair {within.min():.2e} "
                         f"<= tolerance {tolerance}; regenerate with other seeds")
    to_official = _nearest(official, states, exclude_self=False)
    if to_official.min() <= tolerance:
        bad = np.flatnonzero(to_official <= tolerance)
        raise ValueError(f"{where}: states {bad[:10].tolist()} coincide with official evaluation states "
                         f"(distance <= {tolerance}); drop them or use other seeds")
    replay_error = 0.0
    if replay_checks > 0:
        env = make_control_env(pool.suite, pool.task_id, cameras=False)
        try:
            env.reset()
            for state in states[np.linspace(0, len(states) - 1, min(replay_checks, len(states))).astype(int)]:
                env.set_init_state(state)
                replay_error = max(replay_error, float(np.abs(env.sim.get_state().flatten() - state).max()))
        finally:
            env.close()
        if replay_error > tolerance:
            raise ValueError(f"{where}: set_init_state reproduces a state only to {replay_error:.2e}")
    return PoolAudit(num_states=len(states), num_distinct=distinct, min_distance_to_official=float(to_official.min()),
                     min_distance_within_pool=float(within.min()), max_replay_error=replay_error)
