"""torchrl-crit: criticality-guided importance sampling for finetuning robot policies.

The environment-free core (``torchrl_crit.core``: torch + tensordict only) is imported eagerly;
the TorchRL adapters load on first use so that ``import torchrl_crit`` stays light. Namespaces
mirror TorchRL's: ``torchrl_crit.envs`` (transforms, appliers), ``.data`` (replay sampler,
episode collection), ``.objectives``, ``.modules``, ``.domains``, ``.evolve``; docs/API.md lists
every public name.
"""

from torchrl_crit.core import *  # noqa: F403
from torchrl_crit.core import __all__ as _core_all
from torchrl_crit.core.lazy import lazy_dir, lazy_getattr

__version__ = "0.1.0"

#: Public name -> module of the lazily imported TorchRL adapters.
_LAZY = {
    "ApplyPerturbation": "torchrl_crit.envs.transforms",
    "CriticalPerturbation": "torchrl_crit.envs.transforms",
    "EpisodeWeightSampler": "torchrl_crit.data.samplers",
    "assign_episode_log_weight": "torchrl_crit.data.samplers",
    "AWRBCLoss": "torchrl_crit.objectives",
    "CrashHingeRepulsion": "torchrl_crit.objectives",
    "OfflinePPOLoss": "torchrl_crit.objectives",
    "task_weights_from_failures": "torchrl_crit.objectives",
    "TerrainBump": "torchrl_crit.envs.appliers",
    "monte_carlo_return": "torchrl_crit.objectives",
    "RoutedPolicy": "torchrl_crit.modules",
    "ActionNoise": "torchrl_crit.envs.appliers",
    "MujocoBodyForce": "torchrl_crit.envs.appliers",
    "PerturbationApplier": "torchrl_crit.envs.appliers",
    "evaluate_failure_rate": "torchrl_crit.evolve.evaluate",
    "fit_value_criticality": "torchrl_crit.evolve.evaluate",
    "ValueFitConfig": "torchrl_crit.evolve.evaluate",
}


__getattr__ = lazy_getattr("torchrl_crit", _LAZY)
__dir__ = lazy_dir(globals(), _LAZY)

__all__ = [*_core_all, *_LAZY, "__version__"]
