"""Real-robot trials (banana on a plate): scene features from camera frames, and synthetic frames to test them.

- :mod:`~lerobot_ext.trials.features`: the 8-D scene features of a frame, a table of many, overlays;
- :mod:`~lerobot_ext.trials.synthetic`: frames with known poses, written into a LeRobotDataset;
- :mod:`~lerobot_ext.trials.plan`: candidate configurations, the eps-mixture draw of trials, plan files;
- :mod:`~lerobot_ext.trials.outcomes`: recorded outcomes (validated, interactive), the IS estimate;
- :mod:`~lerobot_ext.trials.criticality`: the ``real_robot`` preset fitted on features and outcomes;
- :mod:`~lerobot_ext.trials.cli`: ``crit-trials``.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "lerobot_ext.trials.features": ["FEATURE_NAMES", "FeatureConfig", "FrameFeatures", "HSVRange",
                                    "dataset_first_frames", "extract_features", "features_table", "folder_frames",
                                    "write_overlay"],
    "lerobot_ext.trials.synthetic": ["SceneSpec", "random_scene", "render_scene", "write_synthetic_dataset"],
    "lerobot_ext.trials.plan": ["CONFIG_NAMES", "TrialPlan", "Workspace", "configuration_features", "draw_plan",
                                "load_plan", "sample_candidates", "write_plan", "write_plan_sheet"],
    "lerobot_ext.trials.outcomes": ["OUTCOMES", "estimate_trials", "outcomes_from_flags", "read_outcomes",
                                    "record_interactive", "write_outcomes"],
    "lerobot_ext.trials.criticality": ["fit_trial_criticality"],
})
