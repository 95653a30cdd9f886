"""Data pieces (``torchrl.data``'s counterpart): the replay sampler that draws transitions by
episode weight, and episode collection from collectors.

- :mod:`~torchrl_crit.data.samplers`: :class:`EpisodeWeightSampler`, :func:`assign_episode_log_weight`;
- :mod:`~torchrl_crit.data.rollouts`: :func:`collect_episodes`, :class:`EpisodeRecords`.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.data.samplers": ["EPISODE_FINAL_LOG_WEIGHT", "EpisodeWeightSampler", "assign_episode_log_weight"],
    "torchrl_crit.data.rollouts": ["EpisodeRecords", "collect_episodes"],
})
