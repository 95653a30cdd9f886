"""Typed schemas of the ``crit-evolve`` groups that every recipe shares, checked before any work.

Each group is a dataclass merged under OmegaConf's structured-config rules (wrong types and
unknown keys are refused by OmegaConf) and then built, so that ``__post_init__`` checks ranges.
:func:`validate_recipe_config` also refuses top-level keys that are no group of the recipe
(``+no_such_group=x``). Domain groups (``env``, ``perturbation``, ``criticality``, ``loss``) are
checked by their builders when the domain is made, which also happens before any rollout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["CollectorSchema", "EvalSchema", "LoopSchema", "OptimSchema", "RecipeConfigError",
           "validate_recipe_config"]


class RecipeConfigError(ValueError):
    """A recipe setting that is wrong: the key, the value and what is allowed."""


def _whole(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise RecipeConfigError(f"{name}={value!r}: must be a whole number >= {low}")


@dataclass
class LoopSchema:
    """``loop``: rounds of the guided and control arms."""

    rounds: int = 2
    round0_episodes: int = 600
    episodes_per_round: int = 300
    stop_threshold: float = -1.0
    control_arm: bool = True

    def __post_init__(self) -> None:
        _whole("loop.rounds", self.rounds, 0)
        _whole("loop.round0_episodes", self.round0_episodes, 1)
        _whole("loop.episodes_per_round", self.episodes_per_round, 1)


@dataclass
class EvalSchema:
    """``eval``: evaluation sizes of every policy (``exact_*``: domains with exact outcomes)."""

    is_episodes: int = 200
    paired_episodes: int = 200
    mc_episodes: int = 600
    routing_taus: list[float] = field(default_factory=lambda: [0.0, 0.5, 0.8])
    routing_episodes: int = 100
    exact_episodes: int = 0
    exact_routed_episodes: int = 0

    def __post_init__(self) -> None:
        for name in ("is_episodes", "paired_episodes", "routing_episodes"):
            _whole(f"eval.{name}", getattr(self, name), 1)
        for name in ("mc_episodes", "exact_episodes", "exact_routed_episodes"):
            _whole(f"eval.{name}", getattr(self, name), 0)
        taus = list(self.routing_taus)
        if not taus or any(not 0.0 <= float(t) <= 1.0 for t in taus):
            raise RecipeConfigError(f"eval.routing_taus={taus}: must be a non-empty list of thresholds in [0, 1]")


@dataclass
class CollectorSchema:
    """``collector``: local (one batched env) or Ray (remote collectors)."""

    backend: str = "local"
    num_envs: int = 1
    frames_per_batch: int = 200
    ray: Any = None

    def __post_init__(self) -> None:
        if self.backend not in ("local", "ray"):
            raise RecipeConfigError(f"collector.backend={self.backend!r}: must be 'local' or 'ray'")
        _whole("collector.num_envs", self.num_envs, 1)
        _whole("collector.frames_per_batch", self.frames_per_batch, 1)


@dataclass
class OptimSchema:
    """``optim``: the finetuning optimiser."""

    lr: float = 3e-4
    steps: int = 1000
    batch_size: int = 256
    critic_warmup: int = 0

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise RecipeConfigError(f"optim.lr={self.lr!r}: must be > 0")
        _whole("optim.steps", self.steps, 0)
        _whole("optim.batch_size", self.batch_size, 1)
        _whole("optim.critic_warmup", self.critic_warmup, 0)
        if self.critic_warmup > self.steps:
            raise RecipeConfigError(f"optim.critic_warmup={self.critic_warmup} exceeds optim.steps={self.steps}")


SCHEMAS: dict[str, type] = {"loop": LoopSchema, "eval": EvalSchema, "collector": CollectorSchema,
                            "optim": OptimSchema}


def _recipe_keys(recipe_dir: Path) -> set[str]:
    """Top-level keys a recipe may hold: its groups (folders and defaults) and its own keys."""
    from omegaconf import OmegaConf

    raw = OmegaConf.load(recipe_dir / "config.yaml")
    keys = {k for k in raw if k not in ("defaults", "hydra")}
    for entry in raw.get("defaults", []):
        if isinstance(entry, str):
            keys.add(entry)
        else:
            keys.update(str(k).removeprefix("override ") for k in entry)
    keys.update(p.name for p in recipe_dir.iterdir() if p.is_dir())
    keys.discard("_self_")
    return keys | {"seed"}


def validate_recipe_config(cfg: Any, recipe_dir: str | Path, *, build_domain: bool = True) -> None:
    """Check the composed config of ``recipe_dir`` before anything runs or is written.

    Args:
        cfg: the composed config.
        recipe_dir: the recipe folder (its groups are the allowed top-level keys).
        build_domain: also build the domain, the proposal and the criticality fit settings from
            the ``env`` / ``perturbation`` / ``criticality`` groups (their dataclasses check them;
            no env is made).

    Raises:
        RecipeConfigError: naming the key, the value and what is allowed.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    allowed = _recipe_keys(Path(recipe_dir))
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise RecipeConfigError(f"{unknown}: no such group or setting in recipe {Path(recipe_dir).name} "
                                f"(it has {sorted(allowed)}); a group is chosen with group=option")
    for group, schema in SCHEMAS.items():
        if group not in cfg:
            continue
        try:
            merged = OmegaConf.merge(OmegaConf.structured(schema), cfg[group])
            OmegaConf.to_object(merged)  # builds the dataclass: __post_init__ checks the ranges
        except RecipeConfigError:
            raise
        except OmegaConfBaseException as err:
            key = getattr(err, "full_key", None) or getattr(err, "key", None)
            fields = [f.name for f in dataclasses.fields(schema)]
            detail = str(err).splitlines()[0]
            raise RecipeConfigError(f"{group}.{key}: {detail} ({group} takes {fields})"
                                    if key else f"{group}: {detail} ({group} takes {fields})") from None
    if build_domain and all(group in cfg for group in ("env", "perturbation", "criticality")):
        from torchrl_crit.evolve.builders import make_domain, make_fit_config, make_proposal

        try:
            make_domain(cfg.env, cfg.perturbation, cfg.criticality)
            if "proposal" in cfg.perturbation:
                make_proposal(cfg.perturbation)
            if "fit" in cfg.criticality:
                make_fit_config(cfg.criticality, 0)
        except (ValueError, TypeError, KeyError, AttributeError, OmegaConfBaseException) as err:
            raise RecipeConfigError(f"the env / perturbation / criticality groups do not make a "
                                    f"{cfg.env.get('domain', 'gym_force')} domain: {str(err).splitlines()[0]}") from None
