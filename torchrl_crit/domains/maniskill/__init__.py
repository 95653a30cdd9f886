"""The ManiSkill domain: StackCube / PegInsertionSide under 3-D forces, in three parts.

- :mod:`~torchrl_crit.domains.maniskill.domain`: :class:`ManiSkillDomain`, :class:`ManiSkillConfig`,
  the force applier and the padded multi-task observation;
- :mod:`~torchrl_crit.domains.maniskill.batched`: :class:`ManiSkillBatchedEnv`, parallel simulations
  of each task as one TorchRL env;
- :mod:`~torchrl_crit.domains.maniskill.experts`: scripted experts and the joint-delta labeler.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.domains.maniskill.domain": ["OBJECTS", "PADDED_OBS_DIM", "ManiSkillConfig", "ManiSkillDomain",
                                              "ManiSkillForce", "ManiSkillTask", "pad_observation"],
    "torchrl_crit.domains.maniskill.batched": ["ManiSkillBatchedEnv"],
    "torchrl_crit.domains.maniskill.experts": ["EXPERTS", "JointDeltaLabeler", "insertion_standoff",
                                               "peg_insertion_expert", "stack_cube_expert"],
})
