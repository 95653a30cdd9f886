"""The loop's builders: each ``make_*`` gets only its config group (Hydra ``DictConfig``).

Domains are found by name in :data:`DOMAINS` (``env.domain`` of a recipe); a new domain registers
its builder with :func:`register_domain`::

    @register_domain("my_domain")
    def _my_domain(env, perturbation, criticality) -> PerturbationDomain: ...
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from torchrl_crit.core.fit import FitConfig
from torchrl_crit.core.labels import episode_failed
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.domains.base import PerturbationDomain
from torchrl_crit.objectives import (
    AWRBCLoss,
    CrashHingeRepulsion,
    OfflinePPOLoss,
    task_weights_from_failures,
)

__all__ = [
    "DOMAINS",
    "LossSetup",
    "hidden_widths",
    "make_collector",
    "make_domain",
    "make_evaluation_proposal",
    "make_exploration_policy",
    "make_fit_config",
    "make_logger",
    "make_loss",
    "make_proposal",
    "make_value_fit_config",
    "register_domain",
]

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
    from torchrl_crit.domains.go2 import Go2Config, Go2Domain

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
    from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain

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
                         "(or register yours with torchrl_crit.evolve.builders.register_domain)")
    return DOMAINS[name](env, perturbation, criticality)


def make_collector(collector: DictConfig, make_env: Callable[[int], Any], policy: nn.Module, *,
                   total_frames: int, exploration_type: ExplorationType) -> Any:
    """A TorchRL collector for the ``collector`` group.

    ``backend: local`` -> ``torchrl.collectors.Collector`` over ``make_env(0)`` (a batched env of
    ``num_envs`` sub-envs); ``backend: ray`` -> ``torchrl.collectors.distributed.RayCollector``
    with ``ray.num_collectors`` remote collectors, collector ``i`` on ``make_env(i)`` (its own
    seed), batches stacked in a fixed collector order (``sync=True``) so that episodes can be
    stitched per env. Ray is started with ``ray.init_config`` unless it already runs (or
    connects to a cluster through ``ray.init_config.address``).
    """
    if collector.backend == "local":
        return Collector(make_env(0), policy, frames_per_batch=collector.frames_per_batch, total_frames=total_frames,
                         exploration_type=exploration_type)
    if collector.backend == "ray":
        import ray
        from torchrl.collectors.distributed import RayCollector

        ray_cfg = collector.ray
        init_config = OmegaConf.to_container(ray_cfg.init_config, resolve=True)
        if not ray.is_initialized():
            ray.init(**init_config)
        num = int(ray_cfg.num_collectors)
        return RayCollector(
            [functools.partial(make_env, i) for i in range(num)], policy,
            # RayCollector reads total_frames=-1 as "nothing to collect": use an unbounded count
            frames_per_batch=collector.frames_per_batch * num, total_frames=total_frames if total_frames > 0 else 2**62,
            num_collectors=num,
            sync=True, ray_init_config=init_config,
            remote_configs=OmegaConf.to_container(ray_cfg.remote_config, resolve=True),
            exploration_type=exploration_type, collector_kwargs={"device": "cpu", "storing_device": "cpu"},
        )
    raise ValueError(f"collector.backend={collector.backend!r}: use 'local' or 'ray'")


def make_exploration_policy(collector: DictConfig, policy: nn.Module, domain: PerturbationDomain) -> nn.Module:
    r"""The collection policy: ``policy`` followed by TorchRL's ``AdditiveGaussianModule`` where ``collector.action_noise > 0``.

    .. math::

        a = \mathrm{clip}\big(a_\pi + \sigma\, h\, \epsilon,\ a_{low},\ a_{high}\big), \qquad
        \epsilon \sim \mathcal{N}(0, I), \quad h = (a_{high} - a_{low}) / 2,

    with ``sigma = collector.action_noise`` (constant: no annealing). The noise acts only where the
    collector explores (``ExplorationType.RANDOM``). Why: a TanhNormal actor's own sampling vanishes
    where its mean saturates (pre-tanh loc -4.7 at scale 1 puts every draw within 0.01 of the
    bound), which are the states where a saturating policy fails; a failure critic cannot learn an
    action its data never hold there (measured on ``env=trip``, benchmarks/README.md).
    ``collector.action_noise`` 0 (the default) returns ``policy`` itself.
    """
    sigma = float(collector.get("action_noise", 0.0) or 0.0)
    if sigma <= 0:
        return policy
    from tensordict.nn import TensorDictSequential
    from torchrl.data import Bounded
    from torchrl.modules import AdditiveGaussianModule

    low, high = domain.action_low.float(), domain.action_high.float()
    spec = Bounded(low=low, high=high, shape=low.shape)
    noise = AdditiveGaussianModule(spec, sigma_init=sigma, sigma_end=sigma, annealing_num_steps=1,
                                   std=((high - low) / 2).tolist(), action_key="action")  # std h per action dim
    return TensorDictSequential(policy, noise)


class LossSetup(NamedTuple):
    """What :func:`make_loss` builds: the loss, the data it reads and metadata for the log.

    Also how to draw minibatches (``sampling``: ``"episode_weight"`` or ``"uniform"``) and the
    target-network updater to step after every optimiser step (or None).
    """

    loss: nn.Module
    data: TensorDictBase
    metadata: dict[str, Any]
    sampling: str = "episode_weight"
    target_updater: Any = None


def make_loss(loss: DictConfig, actor: nn.Module, value: nn.Module, domain: PerturbationDomain,
              data: TensorDictBase, start: nn.Module, *, episode_id: torch.Tensor) -> LossSetup:
    """The finetuning objective of the ``loss`` group: ``type`` awr_bc (default), offline_ppo or failure_critic_bc.

    ``awac_bc``, the name configs used before the objective was named for what it computes (the
    advantage is from Monte-Carlo returns: AWR-style), is read as ``awr_bc``.

    ``episode_id`` numbers the (time-ordered) episodes of ``data``. ``data`` is not changed:
    ``offline_ppo`` returns a shallow copy with the keys it reads added (``action_log_prob``,
    ``log pi_old`` of the starting policy, and ``task_id``) and sets per-task weights from the
    episodes' failure rates (in the metadata).
    """
    kind = loss.get("type", "awr_bc")
    if kind in ("awr_bc", "awac_bc"):  # awac_bc: saved run configs of earlier versions
        lambda_aux = float(loss.get("lambda_aux", 0.0))
        return LossSetup(AWRBCLoss(
            actor, value, lambda_aw=loss.lambda_aw, lambda_bc=loss.lambda_bc, lambda_v=loss.lambda_v,
            beta=loss.beta, filter_crashes=bool(loss.get("filter_crashes", False)), lambda_aux=lambda_aux,
            aux_loss=CrashHingeRepulsion(actor, margin=float(loss.get("hinge_margin", 0.5))) if lambda_aux > 0 else None,
        ), data, {})
    if kind == "failure_critic_bc":
        return _failure_critic_setup(loss, actor, domain, data, start)
    if kind != "offline_ppo":
        raise ValueError(f"loss.type must be 'awr_bc', 'offline_ppo' or 'failure_critic_bc', got {kind!r}")
    data = data.copy()
    with torch.no_grad():
        log_prob = torch.cat([start.get_dist(chunk.copy()).log_prob(chunk["action"]).reshape(chunk.numel(), -1).sum(-1)
                              for chunk in data.split(65536)])
    data["action_log_prob"] = log_prob
    data["task_id"] = domain.task_ids(data["observation"])
    episode_start = torch.ones(data.numel(), dtype=torch.bool)
    episode_start[1:] = episode_id[1:] != episode_id[:-1]  # time-ordered episodes: a new id starts one
    episode_index = torch.cumsum(episode_start.long(), 0) - 1
    failed = episode_failed(episode_index, data["next", "terminated"]).float()
    weights = (task_weights_from_failures(failed, data["task_id"][episode_start], domain.num_tasks,
                                          floor=float(loss.get("task_weight_floor", 0.1)))
               if loss.get("task_weights", True) else torch.ones(domain.num_tasks))
    loss_fn = OfflinePPOLoss(actor, value, clip_epsilon=float(loss.get("clip_epsilon", 0.2)),
                             lambda_bc=float(loss.lambda_bc), lambda_v=float(loss.lambda_v), task_weights=weights)
    return LossSetup(loss_fn, data, {"task_weights": weights.tolist()})


def _failure_critic_setup(loss: DictConfig, actor: nn.Module, domain: PerturbationDomain, data: TensorDictBase,
                          start: nn.Module) -> LossSetup:
    """:class:`FailureCriticBCLoss` on the domain's candidates and ``P``; ``data`` gains ``start_action``.

    Minibatches are uniform over transitions (``loss.sampling``): the critic conditions on the
    step's perturbation, so its targets need no likelihood ratio, and drawing by episode weight
    would only hide the guided episodes' failures from it.
    """
    from torchrl.modules import MLP
    from torchrl.objectives import HardUpdate

    from torchrl_crit.objectives import FailureCriticBCLoss

    data = data.copy()
    with torch.no_grad():
        data["start_action"] = torch.cat([start.get_dist(chunk.copy()).deterministic_sample
                                          for chunk in data.select(*start.in_keys).split(65536)])
    state_keys = tuple(domain.crit_state_keys)
    state_dim = sum(data[key][:1].reshape(1, -1).shape[-1] for key in state_keys)
    qvalue = MLP(in_features=state_dim + domain.space.dim + domain.action_dim, out_features=1,
                 num_cells=list(loss.get("qvalue_hidden", [64, 64])), activation_class=nn.Tanh)
    loss_fn = FailureCriticBCLoss(actor, qvalue, domain.space.candidates, domain.space.natural_probs(),
                                  action_low=domain.action_low, action_high=domain.action_high, state_keys=state_keys,
                                  lambda_q=float(loss.get("lambda_q", 1.0)), lambda_bc=float(loss.lambda_bc),
                                  log_failure=bool(loss.get("log_failure", False)),
                                  normalize=bool(loss.get("normalize", True)),
                                  inverting_gradients=bool(loss.get("inverting_gradients", False)),
                                  candidate_samples=loss.get("candidate_samples", None),
                                  candidate_uniform_share=float(loss.get("candidate_uniform_share", 0.5)))
    updater = HardUpdate(loss_fn, value_network_update_interval=int(loss.get("target_update_interval", 100)))
    return LossSetup(loss_fn, data, {}, str(loss.get("sampling", "uniform")), updater)


def make_proposal(perturbation: DictConfig, overrides: Any = None) -> ProposalConfig:
    """The guided proposal of the ``perturbation`` group, with ``overrides`` (``ProposalConfig`` fields, e.g.
    ``eval.is_proposal``) replacing its settings.
    """
    settings = OmegaConf.to_container(perturbation.proposal)
    if overrides:
        extra = OmegaConf.to_container(overrides) if isinstance(overrides, DictConfig) else dict(overrides)
        settings.update(extra)
    return _dataclass_from(ProposalConfig, settings, "perturbation.proposal with eval.is_proposal" if overrides
                           else "perturbation.proposal")


def _dataclass_from(cls: type, settings: Any, where: str) -> Any:
    """``cls(**settings)`` with unknown keys and invalid values named after the group ``where``."""
    from dataclasses import fields

    given = dict(settings or {})
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(given) - known)
    if unknown:
        raise ValueError(f"{where} has unknown keys {unknown}; known: {sorted(known)}")
    try:
        return cls(**given)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {err}") from err


def make_evaluation_proposal(evaluation: DictConfig) -> ProposalConfig:
    """The value evaluator's proposal (``evaluation.proposal``; ``crit-eval`` and the loop's ``evaluator`` units)."""
    return _dataclass_from(ProposalConfig, OmegaConf.to_container(evaluation.proposal, resolve=True),
                           "evaluation.proposal")


def make_value_fit_config(evaluation: DictConfig) -> Any:
    """The value criticality's fit settings (``evaluation.fit``; its ``proposal`` defaults to the evaluation's)."""
    from torchrl_crit.evolve.evaluate import ValueFitConfig

    given = OmegaConf.to_container(evaluation.get("fit", {}), resolve=True) or {}
    proposal = (_dataclass_from(ProposalConfig, given.pop("proposal"), "evaluation.fit.proposal")
                if "proposal" in given else make_evaluation_proposal(evaluation))
    return _dataclass_from(ValueFitConfig, {**given, "proposal": proposal}, "evaluation.fit")


def make_fit_config(criticality: DictConfig, seed: int) -> FitConfig:
    """Criticality training settings of the ``criticality`` group."""
    return FitConfig(**OmegaConf.to_container(criticality.fit), seed=seed, progress=False)


def hidden_widths(criticality: DictConfig) -> tuple[int, ...] | None:
    """Hidden widths of the ``criticality`` group (``null``: the domain's preset)."""
    hidden = criticality.get("hidden", None)
    return tuple(hidden) if hidden is not None else None


def make_logger(logger: DictConfig, run_dir: Path) -> Any:
    """A TorchRL logger (``csv`` by default) writing under the run directory."""
    from torchrl.record.loggers import get_logger

    return get_logger(logger.backend, logger_name=str(run_dir / "logs"), experiment_name="evolve")
