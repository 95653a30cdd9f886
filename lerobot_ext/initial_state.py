"""The initial state ``s0`` and task of every episode of a LeRobotDataset.

Initial-condition policies (IL/VLA) are scored by ``C(s0)``: the state at an episode's first
frame (a dataset feature, by default ``observation.environment_state`` when the dataset has it,
else ``observation.state``), or a simulator state from an external table keyed by episode (e.g.
recovered from the episode's env seed), right-padded to a global dimension (LIBERO: 92).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchrl_crit.core.labels import right_pad

__all__ = ["DEFAULT_STATE_FEATURES", "EpisodeInitialStates", "extract_initial_states", "state_hash"]

#: Features tried, in order, when none is named.
DEFAULT_STATE_FEATURES = ("observation.environment_state", "observation.state")


def state_hash(state: torch.Tensor | np.ndarray) -> str:
    """A short stable hash of a state vector (float32 bytes), for manifests and audits."""
    array = np.ascontiguousarray(np.asarray(state, dtype=np.float32))
    return hashlib.sha1(array.tobytes()).hexdigest()[:16]


@dataclass
class EpisodeInitialStates:
    """Per episode: index, task, and initial state.

    Attributes:
        episode_index: ``[N]`` episode indices of the dataset.
        task: ``N`` task strings (the episode's first task).
        states: ``[N, D]`` float32 initial states (padded when asked).
        source: the feature name, or ``"table"`` for an external table.
    """

    episode_index: np.ndarray
    task: list[str]
    states: torch.Tensor
    source: str

    def __len__(self) -> int:
        return len(self.task)

    def hashes(self) -> list[str]:
        """:func:`state_hash` of every state."""
        return [state_hash(s) for s in self.states]

    def tasks(self) -> list[str]:
        """The distinct tasks, in first-seen order."""
        return list(dict.fromkeys(self.task))


def _first_task(tasks: Any) -> str:
    if isinstance(tasks, (list, tuple)):
        return str(tasks[0]) if tasks else ""
    return str(tasks)


def extract_initial_states(
    dataset: Any,
    *,
    feature: str | None = None,
    table: Mapping[int, Any] | None = None,
    pad_to: int | None = None,
) -> EpisodeInitialStates:
    """Initial state and task of every episode of ``dataset``.

    Args:
        dataset: a ``LeRobotDataset`` (format v3.0) loaded with all its episodes.
        feature: the state feature read at each episode's first frame; default: the first of
            :data:`DEFAULT_STATE_FEATURES` the dataset has.
        table: instead of a feature, ``{episode_index: state}`` for every episode.
        pad_to: right-pad states with zeros to this many features.

    Returns:
        :class:`EpisodeInitialStates`.

    Raises:
        ValueError: if the feature is missing (the message lists the dataset's features), the
            table misses episodes, or a state is wider than ``pad_to``.
    """
    meta = dataset.meta
    episodes = meta.episodes
    episode_index = np.asarray(episodes["episode_index"], dtype=np.int64)
    tasks = [_first_task(t) for t in episodes["tasks"]]
    if table is not None:
        missing = [int(e) for e in episode_index if int(e) not in table]
        if missing:
            raise ValueError(f"the state table has no entry for episodes {missing[:10]} (of {len(missing)})")
        states = torch.stack([torch.as_tensor(np.asarray(table[int(e)]), dtype=torch.float32).reshape(-1)
                              for e in episode_index])
        source = "table"
    else:
        features = list(meta.features)
        if feature is None:
            feature = next((f for f in DEFAULT_STATE_FEATURES if f in meta.features), None)
            if feature is None:
                raise ValueError(
                    f"the dataset has none of the default state features {list(DEFAULT_STATE_FEATURES)}; "
                    f"pass feature=... (its features are {features}) or a table of states"
                )
        elif feature not in meta.features:
            raise ValueError(f"the dataset has no feature {feature!r}; its features are {features}")
        first = np.asarray(episodes["dataset_from_index"], dtype=np.int64)
        mapping = getattr(dataset, "absolute_to_relative_idx", None)
        rows = [int(mapping[i]) if mapping is not None else int(i) for i in first]
        column = dataset.hf_dataset.select_columns([feature])
        states = torch.stack([torch.as_tensor(np.asarray(column[r][feature]), dtype=torch.float32).reshape(-1)
                              for r in rows])
        source = feature
    if pad_to is not None:
        states = right_pad(states, pad_to)
    return EpisodeInitialStates(episode_index=episode_index, task=tasks, states=states, source=source)
