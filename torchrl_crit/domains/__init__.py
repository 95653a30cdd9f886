"""Domains: one module per simulator (env, perturbation space and applier, failure, labels).

Domains import their simulator inside the functions that need it and never import each other.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.domains.base": ["PerturbationDomain", "SUB_ENV_SEED_STRIDE", "TaskHeads", "criticality_inputs",
                                  "sub_env_seed"],
    "torchrl_crit.domains.gym_force": ["GymForceConfig", "GymForceDomain"],
    "torchrl_crit.domains.go2": ["Go2Config", "Go2Domain", "go2_natural"],
    "torchrl_crit.domains.maniskill": ["ManiSkillConfig", "ManiSkillDomain"],
    "torchrl_crit.domains.maniskill_batched": ["ManiSkillBatchedEnv"],
    "torchrl_crit.domains.pendulum": ["PendulumConfig", "PendulumDomain"],
})
