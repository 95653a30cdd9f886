"""Curated datasets: the selected episodes as a new LeRobotDataset, with manifest and card.

The subset is written by LeRobot's own ``dataset_tools.delete_episodes`` (every episode that
was not selected is dropped), so data, videos, episode metadata and statistics are handled the
way LeRobot does it. The manifest goes to ``meta/crit_manifest.json`` (with each episode's index
in the curated dataset) and a dataset card (``README.md``) says how the subset was selected.
Pushing uses ``LeRobotDataset.push_to_hub``; the token is read from the environment only.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Literal

from lerobot_ext.selection import MANIFEST_NAME, Selection, episode_list_hash
from torchrl_crit.core.io import atomic_write_json, atomic_write_text

__all__ = ["TOKEN_ENV_VARS", "dataset_card", "push_curated_dataset", "write_curated_dataset"]

#: Environment variables the hub token is read from, in order.
TOKEN_ENV_VARS = ("HF_TOKEN", "HUGGING_FACE_HUB_TOKEN")


_FRONT_MATTER = "---\nlicense: apache-2.0\ntags: [LeRobot, torchrl-crit, criticality-guided-selection]\n---\n"


def dataset_card(selection: Selection, repo_id: str) -> str:
    """The markdown description of a curated dataset (how it was selected)."""
    tasks = sorted(set(selection.task))
    lines = [
        f"# {repo_id}",
        "",
        f"Curated by torchrl-crit from `{selection.source.get('repo_id', 'unknown')}` "
        f"(revision {selection.source.get('revision')}, info sha1 {selection.source.get('info_sha1')}).",
        "",
        f"- arm: **{selection.arm}**; {len(selection.episode_index)} distinct episodes "
        f"({selection.num_draws} draws) out of a pool of {selection.pool_size}",
        f"- tasks: {len(tasks)}",
        f"- replay of the full source dataset during training: {selection.replay_fraction:.0%}",
        "- proposal: q(i) = eps/N_t + (1 - eps) kappa(C(s0_i)) / sum_t kappa(C(s0_j)) per task, "
        "importance weight w_i = (1/N) / q(i)",
        "",
        "Selection settings:",
        "",
        "```json",
        *[f"{k}: {v}" for k, v in selection.config.items()],
        "```",
        "",
        f"Per-episode scores, proposal probabilities, weights and multiplicities: `meta/{MANIFEST_NAME}`.",
        "",
    ]
    return "\n".join(lines)


def write_curated_dataset(
    dataset: Any, selection: Selection, output_dir: str | os.PathLike, *, repo_id: str,
    stats: Literal["source", "subset"] = "source",
) -> Any:
    """Write the selected episodes as a new LeRobotDataset with its manifest and card.

    Args:
        dataset: the source ``LeRobotDataset``.
        selection: which episodes to keep.
        output_dir: root of the new dataset (must not exist yet).
        repo_id: the new dataset's repo id.
        stats: normalisation statistics of the curated dataset: ``"source"`` keeps the source
            dataset's (``lerobot-train --policy.path=BASE`` normalises with the dataset's stats, so
            a policy finetuned on the subset keeps the base policy's input scaling), ``"subset"``
            recomputes them over the kept episodes (LeRobot's ``delete_episodes``).

    Returns:
        The curated ``LeRobotDataset`` (reloaded from disk).

    Raises:
        ValueError: if ``output_dir`` exists, ``repo_id`` is the source dataset's, or the selection
            names unknown episodes.
    """
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    output_dir = Path(output_dir)
    if stats not in ("source", "subset"):
        raise ValueError(f"stats must be 'source' or 'subset', got {stats!r}")
    if output_dir.exists():
        raise ValueError(f"{output_dir} exists: choose a new folder for the curated dataset")
    source_ids = {str(dataset.repo_id), str(selection.source.get("repo_id", dataset.repo_id))}
    if repo_id in source_ids:
        raise ValueError(
            f"repo_id {repo_id!r} is the source dataset's: a curated subset needs a repo id of its own "
            f"(e.g. {repo_id + '_crit'!r}), or it would overwrite the source on the hub and lerobot-crit-train "
            "could no longer tell the subset from the full dataset")
    total = int(dataset.meta.total_episodes)
    keep = sorted(int(e) for e in selection.episode_index)
    unknown = [e for e in keep if not 0 <= e < total]
    if unknown:
        raise ValueError(f"the selection names episodes {unknown[:10]} that the dataset ({total} episodes) lacks")
    drop = sorted(set(range(total)) - set(keep))
    staging = output_dir.with_name(f".{output_dir.name}.partial")
    if staging.exists():
        shutil.rmtree(staging)
    try:
        if drop:
            delete_episodes(dataset, episode_indices=drop, output_dir=staging, repo_id=repo_id)
        else:
            shutil.copytree(dataset.meta.root, staging)
        source_stats = Path(dataset.meta.root) / "meta" / "stats.json"
        if stats == "source" and source_stats.exists():
            shutil.copy2(source_stats, staging / "meta" / "stats.json")
        manifest = selection.to_dict()
        position = {old: new for new, old in enumerate(keep)}  # delete_episodes keeps the order
        for entry in manifest["episodes"]:
            entry["curated_episode_index"] = position[entry["episode_index"]]
        manifest["curated_repo_id"] = repo_id
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        manifest["curated_episodes_sha256"] = episode_list_hash(LeRobotDatasetMetadata(repo_id, root=staging))
        atomic_write_json(staging / "meta" / MANIFEST_NAME, manifest)
        atomic_write_text(staging / "README.md", _FRONT_MATTER + dataset_card(selection, repo_id))
        os.replace(staging, output_dir)  # the curated dataset appears whole, or not at all
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return LeRobotDataset(repo_id, root=output_dir)


def _token_from_env() -> str | None:
    for name in TOKEN_ENV_VARS:
        value = os.environ.get(name)
        if value:
            return value
    return None


def push_curated_dataset(
    dataset: Any, *, private: bool | None = None, tags: list[str] | None = None, branch: str | None = None
) -> None:
    """Upload a curated dataset with ``LeRobotDataset.push_to_hub``.

    The token comes from ``HF_TOKEN`` (or ``HUGGING_FACE_HUB_TOKEN``) in the environment and is
    handed to ``huggingface_hub`` through that environment only: it is never written to a file
    or a log by this function.

    Raises:
        RuntimeError: if no token is set.
    """
    if _token_from_env() is None:
        raise RuntimeError(
            f"no Hugging Face token in the environment: set one of {list(TOKEN_ENV_VARS)} "
            "(never put the token in a config file or on the command line)"
        )
    readme = Path(dataset.root) / "README.md"
    description = readme.read_text().removeprefix(_FRONT_MATTER) if readme.exists() else None
    dataset.push_to_hub(
        branch=branch, tags=["torchrl-crit", *(tags or [])], private=private, license="apache-2.0",
        push_videos=True, dataset_description=description,  # keeps the selection card on the hub
    )
