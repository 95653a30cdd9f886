"""Data pieces (``torchrl.data``'s counterpart): the replay sampler that draws transitions by
episode weight, and episode collection from collectors.

- :mod:`~torchrl_crit.data.samplers`: :class:`EpisodeWeightSampler`, :func:`assign_episode_log_weight`;
- :mod:`~torchrl_crit.data.rollouts`: :func:`collect_episodes`, :class:`EpisodeRecords`.
"""

from torchrl_crit.core.lazy import lazy_dir, lazy_getattr

_LAZY = {
    "EPISODE_FINAL_LOG_WEIGHT": "torchrl_crit.data.samplers",
    "EpisodeWeightSampler": "torchrl_crit.data.samplers",
    "assign_episode_log_weight": "torchrl_crit.data.samplers",
    "EpisodeRecords": "torchrl_crit.data.rollouts",
    "collect_episodes": "torchrl_crit.data.rollouts",
}

__getattr__ = lazy_getattr("torchrl_crit.data", _LAZY)
__dir__ = lazy_dir(globals(), _LAZY)
__all__ = list(_LAZY)
