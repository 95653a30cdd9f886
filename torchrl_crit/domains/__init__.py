"""Domains: one module (or subpackage, where it has several parts) per simulator: env, perturbation space and
applier, failure, labels.

``gym_force`` is one module; ``pendulum``, ``go2`` and ``maniskill`` are subpackages. Domains import their
simulator inside the functions (or the modules) that need it and never import each other.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.domains.base": ["PerturbationDomain", "SUB_ENV_SEED_STRIDE", "TaskHeads", "criticality_inputs",
                                  "sub_env_seed"],
    "torchrl_crit.domains.gym_force": ["GymForceConfig", "GymForceDomain"],
    "torchrl_crit.domains.go2.domain": ["Go2Config", "Go2Domain", "go2_natural"],
    "torchrl_crit.domains.maniskill.domain": ["ManiSkillConfig", "ManiSkillDomain"],
    "torchrl_crit.domains.maniskill.batched": ["ManiSkillBatchedEnv"],
    "torchrl_crit.domains.pendulum.dynamics": ["PendulumConfig"],
    "torchrl_crit.domains.pendulum.domain": ["PendulumDomain"],
})
