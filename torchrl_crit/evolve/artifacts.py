"""A run's policies and criticality models: the recipe's baseline and the checkpoints over the run directory."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig
from torch import nn

from torchrl_crit.config.actors import load_actor
from torchrl_crit.core.fit import load_criticality
from torchrl_crit.domains.base import PerturbationDomain
from torchrl_crit.evolve.rundir import RunDir

__all__ = ["Artifacts"]


class Artifacts:
    """Loads the models a run's units read: ``policy_<name>.pt`` and ``criticality_<name>.pt`` of its run directory.

    Args:
        run: the run directory.
        domain: builds the actor the checkpoints are loaded into.
        env: the recipe's ``env`` group (``actor_hidden``, ``baseline``, ``task_heads``).
        recipe_dir: the folder ``env.baseline`` is relative to.
    """

    def __init__(self, run: RunDir, domain: PerturbationDomain, env: DictConfig, recipe_dir: Path) -> None:
        self.run, self.domain, self.env, self.recipe_dir = run, domain, env, recipe_dir

    def baseline(self) -> nn.Module:
        """The recipe's baseline actor (``env.baseline``), refusing a checkpoint of another network layout."""
        path = self.recipe_dir / self.env.baseline
        if not path.exists():
            raise FileNotFoundError(
                f"the recipe's baseline checkpoint {path} does not exist: train it with "
                f"python {self.recipe_dir / 'train_baseline.py'} (or point env.baseline at one)"
            )
        return load_actor(self.domain, self.env, path)

    def policy(self, name: str) -> nn.Module:
        """The policy ``name``: ``"baseline"`` or a round's (``guided_r1``, ...) from ``policy_<name>.pt``."""
        if name == "baseline":
            return self.baseline()
        return load_actor(self.domain, self.env, self.run.checkpoint(f"policy_{name}.pt"))

    def criticality(self, name: str) -> nn.Module:
        """The criticality model ``criticality_<name>.pt`` (``r0``, ``r1``, ...)."""
        return load_criticality(self.run.checkpoint(f"criticality_{name}.pt"))[0]
