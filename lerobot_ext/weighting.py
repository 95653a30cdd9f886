r"""A LeRobot ``SampleWeighter`` that weighs each frame's loss by its episode's manifest weight.

For policies with per-sample losses (``forward(batch, reduction="none")``: SmolVLA, pi0),
training on the full dataset with uniform frames and the weighted loss
:math:`\sum_i w_i \ell_i / \sum_i w_i` has the expected gradient of sampling frames by
:class:`~lerobot_ext.sampler.WeightedEpisodeSampler`:

.. math::

    w(\text{frame of } e) = \frac{p(\text{frame})}{1 / N_{frames}} = (1 - \rho) \frac{m_e}{\bar m} + \rho,
    \qquad \bar m = \frac{1}{N_{frames}} \sum_f m_{e(f)}

Enable it with ``lerobot-crit-train ... --sample_weighting.type=crit``.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from lerobot.utils.sample_weighting import SampleWeighter

from lerobot_ext.sampler import episode_weights_for
from lerobot_ext.selection import Selection

__all__ = ["CritSampleWeighter", "check_per_sample_loss", "install_sample_weighter"]


class CritSampleWeighter(SampleWeighter):
    """Per-frame loss weights from episode weights (see the module docstring).

    Args:
        episode_weights: ``{episode_index: m_e}``; missing episodes weigh 0.
        episode_lengths: ``{episode_index: frames}`` of the dataset trained on.
        replay_fraction: ``rho``.
        device: where the weights are returned.
    """

    def __init__(self, episode_weights: Mapping[int, float], episode_lengths: Mapping[int, int], *,
                 replay_fraction: float = 0.0, device: torch.device | str = "cpu") -> None:
        total_frames = sum(episode_lengths.values())
        mass = sum(float(episode_weights.get(e, 0.0)) * n for e, n in episode_lengths.items())
        if mass <= 0 and replay_fraction == 0:
            raise ValueError("all episode weights are 0 and there is no replay")
        mean_weight = mass / total_frames  # m-bar, frame-weighted
        size = max(episode_lengths) + 1
        table = torch.full((size,), replay_fraction, dtype=torch.float32)
        for e in episode_lengths:
            m = float(episode_weights.get(e, 0.0))
            table[e] = (1 - replay_fraction) * (m / mean_weight if mean_weight > 0 else 0.0) + replay_fraction
        self.table = table.to(device)
        self.replay_fraction = replay_fraction

    def compute_batch_weights(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """Weights ``[B]`` for ``batch["episode_index"]``."""
        episode = torch.as_tensor(batch["episode_index"]).reshape(-1).long().to(self.table.device)
        weights = self.table[episode]
        return weights, {"crit_weight_mean": float(weights.mean()), "crit_weight_max": float(weights.max())}

    def get_stats(self) -> dict:
        """Global statistics of the weight table."""
        return {"crit_weight_table_max": float(self.table.max()), "replay_fraction": self.replay_fraction}


def check_per_sample_loss(policy: object) -> None:
    """Raise unless ``policy.forward`` takes ``reduction=`` (LeRobot's per-sample losses).

    Raises:
        ValueError: naming the policy and the way on (the manifest's sampler alone).
    """
    import inspect

    forward = getattr(policy, "forward", None)
    parameters = inspect.signature(forward).parameters if forward is not None else {}
    if "reduction" not in parameters and not any(p.kind is p.VAR_KEYWORD for p in parameters.values()):
        raise ValueError(
            f"--sample_weighting.type=crit weighs per-sample losses, which needs a policy whose forward takes "
            f"reduction= (SmolVLA, pi0); {type(policy).__name__}.forward does not. Drop the flag: "
            "lerobot-crit-train's sampler already draws the episodes by the manifest's weights")


def install_sample_weighter(selection: Selection, *, curated: bool) -> None:
    """Teach ``lerobot.utils.sample_weighting.make_sample_weighter`` the type ``"crit"``."""
    import lerobot.utils.sample_weighting as sw

    original = getattr(sw.make_sample_weighter, "__wrapped_original__", sw.make_sample_weighter)
    weights = episode_weights_for(selection, curated=curated)

    def make_sample_weighter(config, policy, device, dataset_root=None, dataset_repo_id=None):
        if config is None or config.type != "crit":
            return original(config, policy, device, dataset_root=dataset_root, dataset_repo_id=dataset_repo_id)
        check_per_sample_loss(policy)
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        meta = LeRobotDatasetMetadata(dataset_repo_id, root=dataset_root)
        lengths = {int(e): int(n) for e, n in zip(meta.episodes["episode_index"], meta.episodes["length"], strict=True)}
        return CritSampleWeighter(weights, lengths, replay_fraction=selection.replay_fraction, device=device)

    make_sample_weighter.__wrapped_original__ = original
    sw.make_sample_weighter = make_sample_weighter
