"""torchrl-crit: criticality-guided importance sampling for finetuning robot policies.

The environment-free core (``torchrl_crit.core``: torch + tensordict only) is imported eagerly;
the TorchRL adapters load on first use so that ``import torchrl_crit`` stays light. Namespaces
mirror TorchRL's: ``torchrl_crit.envs`` (transforms, appliers), ``.data`` (replay sampler,
episode collection), ``.objectives``, ``.modules``, ``.domains``, ``.config``, ``.evaluate``, ``.evolve``; docs/API.md lists
every public name.
"""

from torchrl_crit.core import *  # noqa: F403
from torchrl_crit.core import __all__ as _core_all
from torchrl_crit.core.lazy import lazy_exports

__version__ = "0.1.0"
__all__ = [*_core_all, "__version__"]

# the lazily imported TorchRL adapters (appended to __all__)
lazy_exports(globals(), {
    "torchrl_crit.envs.transforms": ["ApplyPerturbation", "CriticalPerturbation"],
    "torchrl_crit.envs.appliers": ["ActionNoise", "MujocoBodyForce", "PerturbationApplier", "TerrainBump"],
    "torchrl_crit.data.samplers": ["EpisodeWeightSampler", "assign_episode_log_weight"],
    "torchrl_crit.objectives": ["AWRBCLoss", "CrashHingeRepulsion", "OfflinePPOLoss", "monte_carlo_return",
                                "task_weights_from_failures"],
    "torchrl_crit.modules": ["RoutedPolicy"],
    "torchrl_crit.evaluate.evaluator": ["evaluate_failure_rate"],
    "torchrl_crit.evaluate.value_fit": ["fit_value_criticality"],
    "torchrl_crit.core.criticality.value": ["ValueFitConfig"],
})
