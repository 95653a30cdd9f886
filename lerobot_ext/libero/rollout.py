r"""Roll out any LeRobot policy on LIBERO from given initial states, resumably.

Each job is one episode: ``(suite, task_id, source, state_index, seed)`` plus the state itself.
Jobs of one task run in batches of a gymnasium vector env of :class:`CritLiberoEnv` through
lerobot's own ``rollout`` (``lerobot.scripts.lerobot_eval``: the env processor of lerobot's LIBERO
config, then the policy's pre/post-processors), so what runs here is what ``lerobot-eval`` runs.
Every finished batch is appended to a JSON-lines file (rewritten through a temp file and a
rename), and a restarted run skips the jobs already recorded.

A record: ``suite, task_id, source, state_index, seed, success, steps, initial_state``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["LiberoRolloutRunner", "RolloutJob", "jobs_for_states", "load_policy_with_processors",
           "read_records"]


@dataclass(frozen=True)
class RolloutJob:
    """One episode to run.

    Attributes:
        suite: suite name.
        task_id: task index.
        source: where the state comes from (``"official"``, ``"pool"``, ...).
        state_index: index of the state in its source.
        seed: env seed of the episode.
        state: the initial state ``[D]``.
    """

    suite: str
    task_id: int
    source: str
    state_index: int
    seed: int
    state: np.ndarray = field(compare=False, repr=False)

    @property
    def key(self) -> tuple[str, int, str, int, int]:
        return (self.suite, int(self.task_id), self.source, int(self.state_index), int(self.seed))


def jobs_for_states(suite: str, task_id: int, states: np.ndarray, *, source: str, seeds: Sequence[int] | None = None,
                    repeats: int = 1) -> list[RolloutJob]:
    """One job per state (and per repeat): seed ``r * len(states) + i`` unless ``seeds`` are given."""
    states = np.asarray(states, dtype=np.float64)
    jobs = []
    for r in range(repeats):
        for i, state in enumerate(states):
            seed = int(seeds[i]) + r * 1_000_003 if seeds is not None else r * len(states) + i
            jobs.append(RolloutJob(suite, int(task_id), source, i, seed, state))
    return jobs


def read_records(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of a JSON-lines file (an empty list when it does not exist)."""
    path = Path(path)
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _record_key(record: dict[str, Any]) -> tuple[str, int, str, int, int]:
    return (record["suite"], int(record["task_id"]), record["source"], int(record["state_index"]), int(record["seed"]))


def _write_records(path: Path, records: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in records))
    os.replace(tmp, path)


def load_policy_with_processors(path: str | os.PathLike, *, device: str = "cpu") -> tuple[Any, Any, Any]:
    """A LeRobot policy and its pre/post-processors from a ``pretrained_model`` folder."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    config = PreTrainedConfig.from_pretrained(path)
    config.device = device
    policy = get_policy_class(config.type).from_pretrained(path, config=config)
    policy.eval()
    overrides = {"device_processor": {"device": device}}
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(path),
                                                           preprocessor_overrides=overrides)
    return policy, preprocessor, postprocessor


class LiberoRolloutRunner:
    """Run a LeRobot policy on LIBERO jobs and record outcomes.

    Args:
        policy: any LeRobot ``PreTrainedPolicy`` (including ``crit_routed``).
        preprocessor: the policy's input pipeline (``make_pre_post_processors``).
        postprocessor: the policy's output pipeline.
        records_path: JSON-lines file of records (appended per batch; read on restart).
        num_envs: sub-envs per batch.
        cameras: render images (``False`` for state-only policies: ~10x faster).
        camera_size: image size.
        episode_length: step limit (default lerobot's per suite).
        pad_to: right-pad the ``observation.initial_state`` seen by the policy.
        use_async: ``AsyncVectorEnv`` (one process per sub-env) instead of ``SyncVectorEnv``.
        progress: show a tqdm bar over episodes.
    """

    def __init__(self, policy: Any, preprocessor: Any, postprocessor: Any, *, records_path: str | os.PathLike,
                 num_envs: int = 4, cameras: bool = True, camera_size: int = 128, episode_length: int | None = None,
                 pad_to: int | None = None, use_async: bool = False, progress: bool = True) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.policy = policy
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.records_path = Path(records_path)
        self.num_envs = int(num_envs)
        self.env_kwargs = dict(cameras=cameras, camera_size=camera_size, episode_length=episode_length, pad_to=pad_to)
        self.use_async = use_async
        self.progress = progress

    def _env_processors(self, suite: str) -> tuple[Any, Any]:
        from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig

        return LiberoEnvConfig(task=suite).get_env_processors()

    def _run_batch(self, env: Any, jobs: list[RolloutJob], rows: list[int],
                   env_processors: tuple[Any, Any]) -> list[dict[str, Any]]:
        """Run ``jobs`` at once; sub-env ``i`` starts from row ``rows[i]`` of its ``initial_states``."""
        import torch
        from lerobot.scripts.lerobot_eval import rollout

        padded = jobs + [jobs[-1]] * (env.num_envs - len(jobs))
        env.set_attr("state_index", rows + [rows[-1]] * (env.num_envs - len(jobs)))
        out = rollout(env, self.policy, env_processors[0], env_processors[1], self.preprocessor, self.postprocessor,
                      seeds=[j.seed for j in padded])
        done = out["done"].bool()
        steps = torch.where(done.any(1), done.float().argmax(1) + 1, torch.full((len(padded),), done.shape[1]))
        success = out["success"].bool().any(1)
        return [dict(suite=j.suite, task_id=int(j.task_id), source=j.source, state_index=int(j.state_index),
                     seed=int(j.seed), success=bool(success[i]), steps=int(steps[i]),
                     initial_state=[float(x) for x in j.state])
                for i, j in enumerate(jobs)]

    def run(self, jobs: Iterable[RolloutJob]) -> list[dict[str, Any]]:
        """Run the jobs not yet recorded; return the records of all ``jobs`` (in order)."""
        from tqdm.auto import tqdm

        from lerobot_ext.libero.env import make_libero_vector_env

        jobs = list(jobs)
        records = read_records(self.records_path)
        done_keys = {_record_key(r) for r in records}
        todo: dict[tuple[str, int], list[RolloutJob]] = {}
        for job in jobs:
            if job.key not in done_keys:
                todo.setdefault((job.suite, int(job.task_id)), []).append(job)
        bar = tqdm(total=sum(len(v) for v in todo.values()), desc="LIBERO rollouts", disable=not self.progress)
        for (suite, task_id), task_jobs in todo.items():
            states = np.stack([j.state for j in task_jobs])
            env = make_libero_vector_env(suite, task_id, min(self.num_envs, len(task_jobs)), initial_states=states,
                                         use_async=self.use_async, **self.env_kwargs)
            processors = self._env_processors(suite)
            try:
                for start in range(0, len(task_jobs), env.num_envs):
                    batch = task_jobs[start:start + env.num_envs]
                    rows = list(range(start, start + len(batch)))  # job k's state is row k of ``states``
                    records.extend(self._run_batch(env, batch, rows, processors))
                    _write_records(self.records_path, records)
                    bar.update(len(batch))
            finally:
                env.close()
        bar.close()
        by_key = {_record_key(r): r for r in records}
        return [by_key[j.key] for j in jobs]
