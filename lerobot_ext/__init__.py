"""LeRobot side of torchrl-crit: demonstration selection, samplers, routed policy, hub export, LIBERO,
real-robot trials.

Builds on :mod:`torchrl_crit.core` only (never on the TorchRL adapters). Modules that import
LeRobot load on first use, so ``import lerobot_ext`` stays light.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "lerobot_ext.initial_state": ["EpisodeInitialStates", "extract_initial_states", "state_hash"],
    "lerobot_ext.selection": ["RoboTwinConfig", "Selection", "SelectionConfig", "audit_seed_disjoint",
                              "demonstration_proposal", "episode_list_hash", "failure_density", "random_selection",
                              "robotwin_selection", "select_demonstrations"],
    "lerobot_ext.hub": ["push_curated_dataset", "write_curated_dataset"],
    "lerobot_ext.sampler": ["WeightedEpisodeSampler"],
    "lerobot_ext.weighting": ["CritSampleWeighter"],
    "lerobot_ext.policies.crit_routed.configuration_crit_routed": ["CritRoutedConfig"],
    "lerobot_ext.policies.crit_routed.modeling_crit_routed": ["CritRoutedPolicy"],
    "lerobot_ext.libero.env": ["CritLiberoEnv", "make_libero_vector_env", "official_initial_states"],
    "lerobot_ext.libero.pool": ["InitialStatePool", "audit_pool", "generate_initial_state_pool"],
    "lerobot_ext.libero.demos": ["ScriptedPickPlace", "record_demonstrations"],
    "lerobot_ext.libero.rollout": ["LiberoRolloutRunner", "RolloutJob"],
    "lerobot_ext.libero.recipe": ["LiberoRecipeConfig"],
    "lerobot_ext.trials.features": ["FEATURE_NAMES", "FeatureConfig", "FrameFeatures", "HSVRange",
                                    "dataset_first_frames", "extract_features", "features_table", "folder_frames",
                                    "write_overlay"],
    "lerobot_ext.trials.synthetic": ["SceneSpec", "random_scene", "render_scene", "write_synthetic_dataset"],
    "lerobot_ext.trials.plan": ["CONFIG_NAMES", "TrialPlan", "Workspace", "configuration_features", "draw_plan",
                                "load_plan", "sample_candidates", "write_plan", "write_plan_sheet"],
    "lerobot_ext.trials.outcomes": ["OUTCOMES", "estimate_trials", "outcomes_from_flags", "read_outcomes",
                                    "record_interactive", "write_outcomes"],
    "lerobot_ext.trials.criticality": ["fit_trial_criticality"],
    "lerobot_ext.trials.curate": ["curate_trial_episodes"],
})
