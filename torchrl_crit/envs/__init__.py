"""TorchRL env pieces (``torchrl.envs``'s counterpart): the transforms that draw and apply
perturbations, and the appliers that act on a simulator.

- :mod:`~torchrl_crit.envs.transforms`: :class:`CriticalPerturbation`, :class:`ApplyPerturbation`;
- :mod:`~torchrl_crit.envs.appliers`: :class:`PerturbationApplier` and the MuJoCo body force,
  terrain bump and action-noise appliers.
"""

from torchrl_crit.core.lazy import lazy_dir, lazy_getattr

_LAZY = {
    "ApplyPerturbation": "torchrl_crit.envs.transforms",
    "CriticalPerturbation": "torchrl_crit.envs.transforms",
    "ActionNoise": "torchrl_crit.envs.appliers",
    "MujocoBodyForce": "torchrl_crit.envs.appliers",
    "PerturbationApplier": "torchrl_crit.envs.appliers",
    "TerrainBump": "torchrl_crit.envs.appliers",
}

__getattr__ = lazy_getattr("torchrl_crit.envs", _LAZY)
__dir__ = lazy_dir(globals(), _LAZY)
__all__ = list(_LAZY)
