"""LeRobot side of torchrl-crit: demonstration selection, samplers, routed policy, hub export, LIBERO.

Builds on :mod:`torchrl_crit.core` only (never on the TorchRL adapters). Modules that import
LeRobot load on first use, so ``import lerobot_ext`` stays light.
"""

from torchrl_crit.core.lazy import lazy_dir, lazy_getattr

#: Public name -> module.
_LAZY = {
    "EpisodeInitialStates": "lerobot_ext.initial_state",
    "extract_initial_states": "lerobot_ext.initial_state",
    "state_hash": "lerobot_ext.initial_state",
    "RoboTwinConfig": "lerobot_ext.selection",
    "Selection": "lerobot_ext.selection",
    "SelectionConfig": "lerobot_ext.selection",
    "audit_seed_disjoint": "lerobot_ext.selection",
    "demonstration_proposal": "lerobot_ext.selection",
    "failure_density": "lerobot_ext.selection",
    "random_selection": "lerobot_ext.selection",
    "robotwin_selection": "lerobot_ext.selection",
    "select_demonstrations": "lerobot_ext.selection",
    "push_curated_dataset": "lerobot_ext.hub",
    "write_curated_dataset": "lerobot_ext.hub",
    "WeightedEpisodeSampler": "lerobot_ext.sampler",
    "CritSampleWeighter": "lerobot_ext.weighting",
    "CritRoutedConfig": "lerobot_ext.policies.crit_routed.configuration_crit_routed",
    "CritRoutedPolicy": "lerobot_ext.policies.crit_routed.modeling_crit_routed",
    "CritLiberoEnv": "lerobot_ext.libero.env",
    "make_libero_vector_env": "lerobot_ext.libero.env",
    "official_initial_states": "lerobot_ext.libero.env",
    "InitialStatePool": "lerobot_ext.libero.pool",
    "audit_pool": "lerobot_ext.libero.pool",
    "generate_initial_state_pool": "lerobot_ext.libero.pool",
    "ScriptedPickPlace": "lerobot_ext.libero.demos",
    "record_demonstrations": "lerobot_ext.libero.demos",
    "LiberoRolloutRunner": "lerobot_ext.libero.rollout",
    "RolloutJob": "lerobot_ext.libero.rollout",
    "LiberoRecipeConfig": "lerobot_ext.libero.recipe",
}


__getattr__ = lazy_getattr("lerobot_ext", _LAZY)
__dir__ = lazy_dir(globals(), _LAZY)

__all__ = list(_LAZY)
