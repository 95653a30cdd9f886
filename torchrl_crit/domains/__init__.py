"""Domains: one module per simulator (env, perturbation space and applier, failure, labels).

Domains import their simulator inside the functions that need it and never import each other.
"""

from torchrl_crit.core.lazy import lazy_dir, lazy_getattr

_LAZY = {
    "PerturbationDomain": "torchrl_crit.domains.base",
    "criticality_inputs": "torchrl_crit.domains.base",
    "GymForceConfig": "torchrl_crit.domains.gym_force",
    "GymForceDomain": "torchrl_crit.domains.gym_force",
    "Go2Config": "torchrl_crit.domains.go2",
    "Go2Domain": "torchrl_crit.domains.go2",
    "ManiSkillConfig": "torchrl_crit.domains.maniskill",
    "ManiSkillDomain": "torchrl_crit.domains.maniskill",
    "PendulumConfig": "torchrl_crit.domains.pendulum",
    "PendulumDomain": "torchrl_crit.domains.pendulum",
}

__getattr__ = lazy_getattr("torchrl_crit.domains", _LAZY)
__dir__ = lazy_dir(globals(), _LAZY)
__all__ = list(_LAZY)
