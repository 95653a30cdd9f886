"""The domain registry: ``env.domain`` of a recipe names a builder of :data:`DOMAINS`.

A new domain registers its builder with :func:`register_domain`::

    @register_domain("my_domain")
    def _my_domain(env, perturbation, criticality) -> PerturbationDomain: ...

Each builder gets the ``env``, ``perturbation`` and ``criticality`` config groups; ``crit-eval``
and ``crit-evolve`` both build their domain with :func:`make_domain`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from torchrl_crit.domains.base import PerturbationDomain

__all__ = ["DOMAINS", "DomainBuilder", "make_domain", "register_domain"]

DomainBuilder = Callable[[DictConfig, DictConfig, DictConfig], PerturbationDomain]

#: ``env.domain`` name -> builder ``(env, perturbation, criticality) -> PerturbationDomain``.
DOMAINS: dict[str, DomainBuilder] = {}


def register_domain(name: str) -> Callable[[DomainBuilder], DomainBuilder]:
    """Register a domain builder under ``name`` (the recipe's ``env.domain``)."""

    def decorator(builder: DomainBuilder) -> DomainBuilder:
        if name in DOMAINS:
            raise ValueError(f"a domain named {name!r} is already registered")
        DOMAINS[name] = builder
        return builder

    return decorator


def _plain(value: Any) -> Any:
    """A config node as plain dicts / lists (a scalar as it is), for the dataclass configs."""
    return OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig | ListConfig) else value


@register_domain("gym_force")
def _gym_force(env: DictConfig, perturbation: DictConfig, criticality: DictConfig) -> PerturbationDomain:
    """Push forces on a gymnasium MuJoCo env."""
    from torchrl_crit.domains.gym_force import GymForceConfig, GymForceDomain

    return GymForceDomain(GymForceConfig(
        env_id=env.env_id, body=env.body, force_scale=perturbation.force_scale,
        points_per_dim=perturbation.points_per_dim, horizon=env.horizon, last_k=criticality.last_k,
        negative_keep=criticality.negative_keep, cells_per_dim=perturbation.cells_per_dim,
    ))


@register_domain("go2")
def _go2(env: DictConfig, perturbation: DictConfig, criticality: DictConfig) -> PerturbationDomain:
    """Go2 on terrain bumps; ``env.terrain`` overrides its env settings."""
    from torchrl_crit.domains.go2.domain import Go2Config, Go2Domain

    terrain = OmegaConf.to_container(env.get("terrain", OmegaConf.create({})), resolve=True)
    for key in ("forward_range", "lateral_range", "radius_range", "height_range"):
        if key in perturbation:
            terrain[key] = list(perturbation[key])
    return Go2Domain(Go2Config(
        env=terrain, points_per_dim=perturbation.points_per_dim, last_k=criticality.last_k,
        negative_keep=criticality.negative_keep, parallel=bool(env.get("parallel", False)),
        cells_per_dim=_plain(perturbation.cells_per_dim), height_tail=float(perturbation.get("height_tail", 0.0)),
        height_weights=_plain(perturbation.get("height_weights", None)),
        height_levels=perturbation.get("height_levels", None),
    ))


@register_domain("maniskill")
def _maniskill(env: DictConfig, perturbation: DictConfig, criticality: DictConfig) -> PerturbationDomain:
    """StackCube / PegInsertionSide under 3-D forces."""
    from torchrl_crit.domains.maniskill.domain import ManiSkillConfig, ManiSkillDomain

    scale = perturbation.force_scale
    return ManiSkillDomain(ManiSkillConfig(
        tasks=tuple(env.get("one_hot_tasks", env.tasks)), rollout_tasks=tuple(env.tasks), task=env.tasks[0],
        horizon=_plain(env.get("horizon", None)),
        force_scale=_plain(scale) if isinstance(scale, DictConfig) else float(scale),
        target=perturbation.get("target", "object"), points_per_dim=perturbation.points_per_dim,
        sim_backend=env.get("sim_backend", "cpu"), last_k=criticality.last_k,
        negative_keep=criticality.negative_keep, task_heads=bool(env.get("task_heads", False)),
    ))


@register_domain("pendulum")
def _pendulum(env: DictConfig, perturbation: DictConfig, criticality: DictConfig) -> PerturbationDomain:
    """The ground-truth pendulum (batched pure torch; ``env`` holds :class:`PendulumConfig` fields)."""
    from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain

    fields = {k: _plain(v) for k, v in env.items() if k in PendulumConfig.__dataclass_fields__}
    return PendulumDomain(PendulumConfig(**fields, points_per_dim=perturbation.points_per_dim),
                          last_k=criticality.last_k, negative_keep=criticality.negative_keep)


def make_domain(env: DictConfig, perturbation: DictConfig, criticality: DictConfig) -> PerturbationDomain:
    """The domain from the ``env``, ``perturbation`` and (labeling part of) ``criticality`` groups.

    ``env.domain`` (default ``"gym_force"``) names a builder of :data:`DOMAINS`.
    """
    name = env.get("domain", "gym_force")
    if name not in DOMAINS:
        raise ValueError(f"env.domain={name!r} is not a known domain; use one of {sorted(DOMAINS)} "
                         "(or register yours with torchrl_crit.config.register_domain)")
    return DOMAINS[name](env, perturbation, criticality)
