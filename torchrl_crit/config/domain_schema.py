"""Typed schemas of a recipe's domain groups: ``env``, ``perturbation`` and ``criticality``, per domain.

Each registered domain (``env.domain``) names the dataclasses of its ``env`` and ``perturbation``
groups; ``criticality`` has one schema for every domain. OmegaConf merges a group onto its
schema, so an unknown key (``+env.push_scal=16``) or a value of the wrong type
(``criticality.fit.class_balanced=maybe``) is refused with the key's name. The ranges are not
restated here: the consumers' own dataclasses check them (``PendulumConfig``, ``Go2TerrainConfig``,
``FitConfig``, ``LastKLabeling``, the criticality networks), built by :func:`make_domain` and by
:func:`~torchrl_crit.config.schema.validate_recipe_config` before anything runs.

A new domain registers its schemas beside its builder::

    @dataclass
    class MyEnv(EnvSchema):
        horizon: int = 100

    @register_domain("my_domain", env_schema=MyEnv)
    def _my_domain(env: MyEnv, perturbation: PerturbationSchema, criticality: CriticalitySchema): ...
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["CriticalitySchema", "EnvSchema", "GymForceEnvSchema", "GymForcePerturbationSchema", "Go2EnvSchema",
           "Go2PerturbationSchema", "ManiSkillEnvSchema", "ManiSkillPerturbationSchema", "PendulumEnvSchema",
           "PerturbationSchema", "domain_group", "merge_error_message"]


def _widths(name: str, widths: Any, *, empty_ok: bool) -> None:
    """Layer widths: whole numbers >= 1 (the networks' own rule, said before any is built)."""
    if widths is None:
        return
    widths = list(widths)
    if (not widths and not empty_ok) or any(isinstance(w, bool) or not isinstance(w, int) or w < 1 for w in widths):
        raise ValueError(f"{name}={widths}: layer widths must be whole numbers >= 1"
                         + ("" if empty_ok else " (a non-empty list, or null for the domain's preset)"))


@dataclass
class EnvSchema:
    """The keys every domain's ``env`` group has.

    Args:
        domain: the registered domain (:data:`~torchrl_crit.config.registry.DOMAINS`).
        baseline: the baseline actor's checkpoint, relative to the recipe folder.
        actor_hidden: the actor's hidden widths (``[]``: linear); the checkpoint must have them.
    """

    domain: str = "gym_force"
    baseline: str = "baseline.pt"
    actor_hidden: list[int] = field(default_factory=lambda: [64, 64])

    def __post_init__(self) -> None:
        _widths("env.actor_hidden", self.actor_hidden, empty_ok=True)


@dataclass
class PerturbationSchema:
    """The keys every domain's ``perturbation`` group has.

    Args:
        points_per_dim: grid points per perturbation dimension (the candidates of the proposal).
        proposal: the guided proposal (``ProposalConfig`` fields; checked by ``make_proposal``).
    """

    points_per_dim: int = 11
    proposal: dict[str, Any] = field(default_factory=dict)


@dataclass
class CriticalitySchema:
    """The ``criticality`` group: the network, the finetuning labels and the fit.

    Args:
        hidden: the network's hidden widths (``null``: the domain's preset; ManiSkill's residual MLP: ``[width]``).
        last_k: final steps of a failed episode labelled positive (``LastKLabeling`` checks >= 1).
        negative_keep: share of negative steps kept (``LastKLabeling`` checks (0, 1]).
        fit: ``FitConfig`` fields (typed and checked by ``make_fit_config``; ``seed`` comes from the seed table).
    """

    hidden: list[int] | None = None
    last_k: int = 5
    negative_keep: float = 1.0
    fit: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _widths("criticality.hidden", self.hidden, empty_ok=False)


@dataclass
class GymForceEnvSchema(EnvSchema):
    """``env`` of ``gym_force``: a gymnasium MuJoCo env and the pushed body (``GymForceConfig`` checks them)."""

    env_id: str = "InvertedPendulum-v5"
    body: str = "pole"
    horizon: int = 50


@dataclass
class GymForcePerturbationSchema(PerturbationSchema):
    """``perturbation`` of ``gym_force``: 3-D pushes (``GymForceConfig`` checks them)."""

    force_scale: float = 20.0
    cells_per_dim: int | None = None


@dataclass
class Go2EnvSchema(EnvSchema):
    """``env`` of ``go2``: ``terrain`` holds ``Go2TerrainConfig`` fields (typed and checked there)."""

    actor_hidden: list[int] = field(default_factory=lambda: [512, 256, 128])
    parallel: bool = False
    terrain: dict[str, Any] = field(default_factory=dict)


@dataclass
class Go2PerturbationSchema(PerturbationSchema):
    """``perturbation`` of ``go2``: the bump grid (``Go2Config`` / ``Go2TerrainConfig`` check it); a range
    left ``null`` keeps the terrain's.
    """

    points_per_dim: int = 10
    forward_range: list[float] | None = None
    lateral_range: list[float] | None = None
    radius_range: list[float] | None = None
    height_range: list[float] | None = None
    cells_per_dim: Any = None  # an int or one per dimension
    height_tail: float = 0.0
    height_weights: list[float] | None = None
    height_levels: int | None = None


@dataclass
class ManiSkillEnvSchema(EnvSchema):
    """``env`` of ``maniskill`` (``ManiSkillConfig`` checks it); ``horizon``: one int or one per task."""

    actor_hidden: list[int] = field(default_factory=lambda: [256, 256])
    tasks: list[str] = field(default_factory=lambda: ["StackCube-v1"])
    one_hot_tasks: list[str] | None = None
    horizon: Any = None
    sim_backend: str = "cpu"
    task_heads: bool = False


@dataclass
class ManiSkillPerturbationSchema(PerturbationSchema):
    """``perturbation`` of ``maniskill``: forces on ``target`` (newtons per unit, one or one per task)."""

    force_scale: Any = 0.5
    target: str = "object"


def _pendulum_env_schema() -> type:
    """``env`` of ``pendulum``: :class:`EnvSchema` and every ``PendulumConfig`` field but ``points_per_dim``
    (the perturbation group's), its defaults and types taken from ``PendulumConfig`` (one source).
    """
    from torchrl_crit.domains.pendulum.dynamics import PendulumConfig

    own = [(f.name, f.type, field(default=f.default) if f.default is not dataclasses.MISSING
            else field(default_factory=f.default_factory))
           for f in dataclasses.fields(PendulumConfig) if f.name != "points_per_dim"]
    schema = dataclasses.make_dataclass("PendulumEnvSchema", own, bases=(EnvSchema,), namespace={
        "__doc__": "``env`` of ``pendulum``: :class:`EnvSchema` and the ``PendulumConfig`` fields (it checks them).",
        "__module__": __name__})
    return schema


PendulumEnvSchema = _pendulum_env_schema()


def merge_error_message(group: str, schema: type, err: Exception) -> str:
    """What OmegaConf refused when ``group`` was merged onto ``schema``: the key, the detail, the keys it takes."""
    key = getattr(err, "full_key", None) or getattr(err, "key", None)
    fields = [f.name for f in dataclasses.fields(schema)]
    detail = str(err).splitlines()[0]
    return f"{group}.{key}: {detail} ({group} takes {fields})" if key else f"{group}: {detail} ({group} takes {fields})"


def domain_group(group: str, schema: type, node: Any) -> Any:
    """The typed ``group`` (``env``, ``perturbation``, ``criticality``): ``node`` merged onto ``schema``.

    Args:
        group: the group's name, for the messages.
        schema: its dataclass.
        node: the group's config (a ``DictConfig``, a dict) or a ``schema`` instance (returned as it is).

    Raises:
        ValueError: naming the key, the value and the keys ``group`` takes.

    Examples:
        >>> domain_group("criticality", CriticalitySchema, {"last_k": 3}).last_k
        3
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    if isinstance(node, schema):
        return node
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), node))  # __post_init__ runs
    except OmegaConfBaseException as err:
        raise ValueError(merge_error_message(group, schema, err)) from None
    except ValueError as err:  # a consumer's range check: named after the group
        raise ValueError(str(err) if str(err).startswith(group) else f"{group}: {err}") from None
