"""The domain registry: ``env.domain`` of a recipe names a builder of :data:`DOMAINS`.

A new domain registers its builder with :func:`register_domain`, with the schemas of its ``env``
and ``perturbation`` groups (:mod:`~torchrl_crit.config.domain_schema`)::

    @register_domain("my_domain", env_schema=MyEnvSchema)
    def _my_domain(env, perturbation, criticality) -> PerturbationDomain: ...

Each builder gets the typed ``env``, ``perturbation`` and ``criticality`` groups (unknown keys and
wrong types are refused before it runs); ``crit-eval`` and ``crit-evolve`` both build their domain
with :func:`make_domain`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from torchrl_crit.config.domain_schema import (
    CriticalitySchema,
    EnvSchema,
    Go2EnvSchema,
    Go2PerturbationSchema,
    GymForceEnvSchema,
    GymForcePerturbationSchema,
    ManiSkillEnvSchema,
    ManiSkillPerturbationSchema,
    PendulumEnvSchema,
    PerturbationSchema,
    domain_group,
)
from torchrl_crit.domains.base import PerturbationDomain

__all__ = ["DOMAINS", "DOMAIN_SCHEMAS", "DomainBuilder", "domain_groups", "make_domain", "register_domain"]

DomainBuilder = Callable[[Any, Any, CriticalitySchema], PerturbationDomain]

#: ``env.domain`` name -> builder ``(env, perturbation, criticality) -> PerturbationDomain``.
DOMAINS: dict[str, DomainBuilder] = {}

#: ``env.domain`` name -> the schemas of its ``env`` and ``perturbation`` groups.
DOMAIN_SCHEMAS: dict[str, tuple[type, type]] = {}


def register_domain(name: str, *, env_schema: type = EnvSchema,
                    perturbation_schema: type = PerturbationSchema) -> Callable[[DomainBuilder], DomainBuilder]:
    """Register a domain builder under ``name`` (the recipe's ``env.domain``) with its groups' schemas."""

    def decorator(builder: DomainBuilder) -> DomainBuilder:
        if name in DOMAINS:
            raise ValueError(f"a domain named {name!r} is already registered")
        DOMAINS[name] = builder
        DOMAIN_SCHEMAS[name] = (env_schema, perturbation_schema)
        return builder

    return decorator


def domain_groups(env: Any, perturbation: Any, criticality: Any) -> tuple[Any, Any, CriticalitySchema]:
    """The typed ``env``, ``perturbation`` and ``criticality`` groups of the domain ``env.domain`` names.

    Raises:
        ValueError: an unknown domain, or a key / value a group's schema refuses (named).
    """
    name = (env.get("domain", "gym_force") if hasattr(env, "get") else getattr(env, "domain", "gym_force"))
    if name not in DOMAINS:
        raise ValueError(f"env.domain={name!r} is not a known domain; use one of {sorted(DOMAINS)} "
                         "(or register yours with torchrl_crit.config.register_domain)")
    env_schema, perturbation_schema = DOMAIN_SCHEMAS[name]
    return (domain_group("env", env_schema, env if env is not None else {}),
            domain_group("perturbation", perturbation_schema, perturbation if perturbation is not None else {}),
            domain_group("criticality", CriticalitySchema, criticality if criticality is not None else {}))


@register_domain("gym_force", env_schema=GymForceEnvSchema, perturbation_schema=GymForcePerturbationSchema)
def _gym_force(env: GymForceEnvSchema, perturbation: GymForcePerturbationSchema,
               criticality: CriticalitySchema) -> PerturbationDomain:
    """Push forces on a gymnasium MuJoCo env."""
    from torchrl_crit.domains.gym_force import GymForceConfig, GymForceDomain

    return GymForceDomain(GymForceConfig(
        env_id=env.env_id, body=env.body, force_scale=perturbation.force_scale,
        points_per_dim=perturbation.points_per_dim, horizon=env.horizon, last_k=criticality.last_k,
        negative_keep=criticality.negative_keep, cells_per_dim=perturbation.cells_per_dim,
    ))


@register_domain("go2", env_schema=Go2EnvSchema, perturbation_schema=Go2PerturbationSchema)
def _go2(env: Go2EnvSchema, perturbation: Go2PerturbationSchema, criticality: CriticalitySchema) -> PerturbationDomain:
    """Go2 on terrain bumps; ``env.terrain`` overrides its env settings (the perturbation's ranges override those)."""
    from torchrl_crit.domains.go2.domain import Go2Config, Go2Domain
    from torchrl_crit.domains.go2.terrain import Go2TerrainConfig

    terrain = dict(env.terrain)
    domain_group("env.terrain", Go2TerrainConfig, terrain)  # typed and checked by the terrain's own dataclass
    for key in ("forward_range", "lateral_range", "radius_range", "height_range"):
        if getattr(perturbation, key) is not None:
            terrain[key] = list(getattr(perturbation, key))
    return Go2Domain(Go2Config(
        env=terrain, points_per_dim=perturbation.points_per_dim, last_k=criticality.last_k,
        negative_keep=criticality.negative_keep, parallel=env.parallel, cells_per_dim=perturbation.cells_per_dim,
        height_tail=perturbation.height_tail, height_weights=perturbation.height_weights,
        height_levels=perturbation.height_levels,
    ))


@register_domain("maniskill", env_schema=ManiSkillEnvSchema, perturbation_schema=ManiSkillPerturbationSchema)
def _maniskill(env: ManiSkillEnvSchema, perturbation: ManiSkillPerturbationSchema,
               criticality: CriticalitySchema) -> PerturbationDomain:
    """StackCube / PegInsertionSide under 3-D forces."""
    from torchrl_crit.domains.maniskill.domain import ManiSkillConfig, ManiSkillDomain

    scale = perturbation.force_scale
    return ManiSkillDomain(ManiSkillConfig(
        tasks=tuple(env.one_hot_tasks or env.tasks), rollout_tasks=tuple(env.tasks), task=env.tasks[0],
        horizon=env.horizon, force_scale=dict(scale) if isinstance(scale, dict) else float(scale),
        target=perturbation.target, points_per_dim=perturbation.points_per_dim,
        sim_backend=env.sim_backend, last_k=criticality.last_k,
        negative_keep=criticality.negative_keep, task_heads=env.task_heads,
    ))


@register_domain("pendulum", env_schema=PendulumEnvSchema)
def _pendulum(env: Any, perturbation: PerturbationSchema, criticality: CriticalitySchema) -> PerturbationDomain:
    """The ground-truth pendulum (batched pure torch; ``env`` holds :class:`PendulumConfig` fields)."""
    from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain

    fields = {k: getattr(env, k) for k in PendulumConfig.__dataclass_fields__ if k != "points_per_dim"}
    return PendulumDomain(PendulumConfig(**fields, points_per_dim=perturbation.points_per_dim),
                          last_k=criticality.last_k, negative_keep=criticality.negative_keep)


def make_domain(env: Any, perturbation: Any, criticality: Any) -> PerturbationDomain:
    """The domain from the ``env``, ``perturbation`` and (labeling part of) ``criticality`` groups.

    ``env.domain`` (default ``"gym_force"``) names a builder of :data:`DOMAINS`; the groups are typed
    by its schemas first (:func:`domain_groups`).
    """
    env, perturbation, criticality = domain_groups(env, perturbation, criticality)
    return DOMAINS[env.domain](env, perturbation, criticality)
