"""The recorded trial episodes that may teach the policy: successes only, as a curated LeRobotDataset.

The paper's rule for imitation-learned policies: a failed rollout trains the criticality model
only, never as action supervision. :func:`curate_trial_episodes` therefore writes the episodes of
the **successful** trials (of one policy) into a new LeRobotDataset with a selection manifest
(:func:`lerobot_ext.hub.write_curated_dataset`: the source's normalisation statistics, an episode
list hash), ready for ``lerobot-crit-train``; the failed ones are returned for the criticality
refit (``crit-trials fit``) and cannot be selected.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lerobot_ext.trials.features import FEATURE_NAMES
from lerobot_ext.trials.plan import TrialPlan

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["curate_trial_episodes"]


def curate_trial_episodes(dataset: Any, plan: TrialPlan, outcomes: pd.DataFrame, episodes: pd.DataFrame,
                          output_dir: str | Path, *, repo_id: str, policy: str | None = None) -> tuple[Any, list[int]]:
    """Write the successful trials' episodes of ``dataset`` as a curated dataset; return it and the failed ones.

    Args:
        dataset: the recording (``LeRobotDataset``), one episode per trial run.
        plan: the plan the trials came from (weights ``w`` and scores ``C`` go into the manifest).
        outcomes: validated outcomes (:func:`~lerobot_ext.trials.outcomes.read_outcomes`).
        episodes: ``trial_id`` and ``episode_index`` (and ``policy`` where several were recorded):
            which recorded episode ran which trial.
        output_dir: root of the curated dataset (must not exist).
        repo_id: its repo id (not the recording's).
        policy: whose trials (default: the only policy in ``outcomes``).

    Returns:
        ``(curated dataset, failed episode indices)``: the failures are for the criticality refit only.

    Raises:
        ValueError: a trial without an episode, an episode mapped twice, no successful trial, or an
            ambiguous policy.
    """
    from lerobot_ext.hub import write_curated_dataset
    from lerobot_ext.initial_state import state_hash
    from lerobot_ext.selection import Selection

    policies = sorted(outcomes["policy"].astype(str).unique())
    if policy is None:
        if len(policies) != 1:
            raise ValueError(f"outcomes hold the policies {policies}: say whose trials to curate (policy=...)")
        policy = policies[0]
    mine = outcomes[outcomes["policy"].astype(str) == policy]
    if mine.empty:
        raise ValueError(f"no outcomes of policy {policy!r} (outcomes hold {policies})")
    mapping = episodes if "policy" not in episodes else episodes[episodes["policy"].astype(str) == policy]
    for column in ("trial_id", "episode_index"):
        if column not in mapping:
            raise ValueError(f"the episodes table needs a {column!r} column (it has {list(episodes.columns)})")
    if mapping["episode_index"].duplicated().any():
        raise ValueError(f"episodes {mapping.loc[mapping['episode_index'].duplicated(), 'episode_index'].tolist()} "
                         "are mapped to more than one trial")
    episode_of = dict(zip(mapping["trial_id"].astype(int), mapping["episode_index"].astype(int), strict=True))
    missing = [int(t) for t in mine["trial_id"] if int(t) not in episode_of]
    if missing:
        raise ValueError(f"trials {missing[:10]} of {policy!r} have no recorded episode in the episodes table")
    rows = plan.table.set_index("trial_id")
    succeeded = mine[~mine["failed"].astype(bool)]
    failed = sorted(episode_of[int(t)] for t in mine.loc[mine["failed"].astype(bool), "trial_id"])
    if succeeded.empty:
        raise ValueError(f"no trial of {policy!r} succeeded: nothing may go to behaviour cloning")
    trials = succeeded["trial_id"].astype(int).to_numpy()
    tasks = dataset.meta.episodes["tasks"]
    episode_index = np.array([episode_of[t] for t in trials])
    selection = Selection(
        episode_index=episode_index, multiplicity=np.ones(len(trials), dtype=np.int64),
        task=[str(tasks[int(e)][0] if isinstance(tasks[int(e)], list) else tasks[int(e)]) for e in episode_index],
        s0_hash=[state_hash(rows.loc[t, [f"f_{n}" for n in FEATURE_NAMES]].to_numpy(np.float32)) for t in trials],
        score=np.nan_to_num(rows.loc[trials, "C"].to_numpy(float), nan=0.0), q=rows.loc[trials, "q"].to_numpy(float),
        weight=rows.loc[trials, "w"].to_numpy(float), arm="criticality" if plan.settings.get("guided") else "random",
        config={"rule": "successful real-robot trials only; failures go to the criticality refit",
                "plan": {k: plan.settings[k] for k in ("num_trials", "num_candidates", "epsilon", "seed")},
                "policy": policy, "failed_episodes": failed},
        source={"repo_id": str(dataset.repo_id)}, pool_size=int(plan.settings["num_candidates"]))
    curated = write_curated_dataset(dataset, selection, output_dir, repo_id=repo_id)
    return curated, failed
