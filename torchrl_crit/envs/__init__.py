"""TorchRL env pieces (``torchrl.envs``'s counterpart): the transforms that draw and apply
perturbations, and the appliers that act on a simulator.

- :mod:`~torchrl_crit.envs.transforms`: :class:`CriticalPerturbation`, :class:`ApplyPerturbation`;
- :mod:`~torchrl_crit.envs.appliers`: :class:`PerturbationApplier` and the MuJoCo body force,
  terrain bump and action-noise appliers.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.envs.transforms": ["ApplyPerturbation", "CriticalPerturbation"],
    "torchrl_crit.envs.appliers": ["ActionNoise", "MujocoBodyForce", "PerturbationApplier", "TerrainBump"],
})
