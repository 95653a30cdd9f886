"""``lerobot-crit-train``: ``lerobot-train`` with episodes drawn by a selection manifest.

Accepts every ``lerobot-train`` flag, plus:

- ``--crit.manifest=PATH``: the selection manifest (default: ``<dataset.root>/meta/crit_manifest.json``
  when it exists); its multiplicities weight the episodes (see
  :class:`~lerobot_ext.sampler.WeightedEpisodeSampler`);
- ``--crit.replay_fraction=F``: share of draws replayed uniformly from all frames (default: the
  manifest's, e.g. 0.1 for the RoboTwin recipe);
- ``--crit.trace=PATH``: append every sampled frame index to ``PATH`` (for audits and tests).

It swaps ``lerobot.scripts.lerobot_train.EpisodeAwareSampler`` for a weighted subclass bound to
the manifest, so everything else (drop_n_last_frames, (seed, epoch) order, resume) is
lerobot-train's own code path. ``--sample_weighting.type=crit`` additionally enables
:class:`~lerobot_ext.weighting.CritSampleWeighter` for policies with per-sample losses.
"""

from __future__ import annotations

import functools
import sys
from pathlib import Path

from lerobot_ext.sampler import WeightedEpisodeSampler, episode_weights_for
from lerobot_ext.selection import MANIFEST_NAME, Selection

__all__ = ["main", "make_bound_sampler", "split_crit_args"]

_CRIT_FLAGS = ("manifest", "replay_fraction", "trace")

CRIT_HELP = """torchrl-crit options (lerobot-crit-train; every lerobot-train option below works as well):
  --crit.manifest PATH         selection manifest whose multiplicities weight the episodes
                               (default: <dataset.root>/meta/crit_manifest.json when it exists)
  --crit.replay_fraction F     share of draws replayed uniformly from all frames, in [0, 1)
                               (default: the manifest's)
  --crit.trace PATH            append every sampled frame index to PATH (audits, tests)
  --sample_weighting.type=crit weigh per-sample losses by the manifest instead (policies whose
                               forward takes reduction=...: SmolVLA, pi0; ACT does not)
"""


def split_crit_args(argv: list[str]) -> tuple[dict[str, str], list[str]]:
    """Separate ``--crit.*`` flags from the ``lerobot-train`` flags.

    Raises:
        ValueError: on an unknown ``--crit.`` flag.
    """
    crit, rest = {}, []
    it = iter(argv)
    for token in it:
        if token.startswith("--crit."):
            key, sep, value = token[len("--crit."):].partition("=")
            if not sep:
                value = next(it, "")
            if key not in _CRIT_FLAGS:
                raise ValueError(f"unknown flag --crit.{key}; known: {[f'--crit.{k}' for k in _CRIT_FLAGS]}")
            crit[key] = value
        else:
            rest.append(token)
    return crit, rest


def _flag(argv: list[str], name: str) -> str | None:
    for i, token in enumerate(argv):
        if token.startswith(f"--{name}="):
            return token.split("=", 1)[1]
        if token == f"--{name}" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def make_bound_sampler(selection: Selection, *, curated: bool, replay_fraction: float | None = None,
                       trace: str | None = None) -> type[WeightedEpisodeSampler]:
    """A ``WeightedEpisodeSampler`` subclass with the manifest's weights bound in."""
    weights = episode_weights_for(selection, curated=curated)
    rho = selection.replay_fraction if replay_fraction is None else float(replay_fraction)

    class ManifestSampler(WeightedEpisodeSampler):
        __init__ = functools.partialmethod(WeightedEpisodeSampler.__init__, episode_weights=weights,
                                           replay_fraction=rho)

        def _iter_epoch(self, epoch, start):
            if trace is None:
                yield from super()._iter_epoch(epoch, start)
                return
            with open(trace, "a") as handle:
                for index in super()._iter_epoch(epoch, start):
                    handle.write(f"{index}\n")
                    handle.flush()
                    yield index

    return ManifestSampler


def _check_dataset(selection: Selection, repo_id: str, root: str | None, *, curated: bool) -> None:
    """Stop (exit 2) when the dataset to train on is not the manifest's (episode-list hash)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    try:
        meta = LeRobotDatasetMetadata(repo_id, root=root)
    except Exception:  # noqa: BLE001 - not readable here (e.g. on the hub only): lerobot-train reports it
        return
    try:
        selection.check_dataset(meta, curated=curated, name=f"--dataset.repo_id={repo_id}"
                                + (f" --dataset.root={root}" if root else ""))
    except ValueError as err:
        print(f"lerobot-crit-train: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv: list[str] | None = None) -> None:
    """Console entry point ``lerobot-crit-train``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "-h" in argv or "--help" in argv:  # ours first; lerobot-train then prints its own and exits
        print(CRIT_HELP)
    crit, rest = split_crit_args(argv)
    manifest = crit.get("manifest")
    root = _flag(rest, "dataset.root")
    if manifest is None and root is not None and (Path(root) / "meta" / MANIFEST_NAME).exists():
        manifest = str(Path(root) / "meta" / MANIFEST_NAME)
    from lerobot.scripts import lerobot_train

    from lerobot_ext.weighting import install_sample_weighter

    if manifest is not None:
        selection = Selection.load(manifest)
        repo_id = _flag(rest, "dataset.repo_id")
        curated = selection.curated_episode_index is not None and (
            repo_id is None or repo_id != selection.source.get("repo_id"))
        if repo_id is not None:
            _check_dataset(selection, repo_id, root, curated=curated)
        lerobot_train.EpisodeAwareSampler = make_bound_sampler(
            selection, curated=curated, replay_fraction=crit.get("replay_fraction"), trace=crit.get("trace"))
        install_sample_weighter(selection, curated=curated)
    sys.argv = ["lerobot-crit-train", *rest]
    lerobot_train.main()


if __name__ == "__main__":
    main()
