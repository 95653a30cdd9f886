"""The loop's builders: each ``make_*`` gets only its config group, typed by its schema.

Collectors (local or Ray), the exploring collection policy, the finetuning objective and the logger.
A group is the dataclass of :mod:`torchrl_crit.config.schema` (``group_config``; a ``DictConfig`` is
converted on the way in), so its defaults live once, in the dataclass. The domain and the
proposals come from :mod:`torchrl_crit.config` (shared with ``crit-eval``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType

from torchrl_crit.config.schema import (
    AWRBCLossSchema,
    CollectorSchema,
    FailureCriticBCLossSchema,
    LoggerSchema,
    OfflinePPOLossSchema,
    group_config,
)
from torchrl_crit.core.labels import episode_failed
from torchrl_crit.domains.base import PerturbationDomain
from torchrl_crit.objectives import (
    AWRBCLoss,
    CrashHingeRepulsion,
    OfflinePPOLoss,
    crash_steps,
    task_weights_from_failures,
)

__all__ = [
    "LossSetup",
    "make_collector",
    "make_exploration_policy",
    "make_logger",
    "make_loss",
]


def make_collector(collector: CollectorSchema | Any, make_env: Callable[[int], Any], policy: nn.Module, *,
                   total_frames: int, exploration_type: ExplorationType) -> Any:
    """A TorchRL collector for the ``collector`` group.

    ``backend: local`` -> ``torchrl.collectors.Collector`` over ``make_env(0)`` (a batched env of
    ``num_envs`` sub-envs); ``backend: ray`` -> ``torchrl.collectors.distributed.RayCollector``
    with ``ray.num_collectors`` remote collectors, collector ``i`` on ``make_env(i)`` (its own
    seed), batches stacked in a fixed collector order (``sync=True``) so that episodes can be
    stitched per env. Ray is started with ``ray.init_config`` unless it already runs (or
    connects to a cluster through ``ray.init_config.address``).
    """
    collector = group_config("collector", collector)
    if collector.backend == "local":
        return Collector(make_env(0), policy, frames_per_batch=collector.frames_per_batch, total_frames=total_frames,
                         exploration_type=exploration_type)
    if collector.backend == "ray":
        import ray
        from torchrl.collectors.distributed import RayCollector

        ray_cfg = collector.ray  # a plain dict: the recipe's collector/ray.yaml
        init_config = dict(ray_cfg["init_config"])
        if not ray.is_initialized():
            ray.init(**init_config)
        num = int(ray_cfg["num_collectors"])
        return RayCollector(
            [functools.partial(make_env, i) for i in range(num)], policy,
            # RayCollector reads total_frames=-1 as "nothing to collect": use an unbounded count
            frames_per_batch=collector.frames_per_batch * num, total_frames=total_frames if total_frames > 0 else 2**62,
            num_collectors=num,
            sync=True, ray_init_config=init_config,
            remote_configs=dict(ray_cfg["remote_config"]),
            exploration_type=exploration_type, collector_kwargs={"device": "cpu", "storing_device": "cpu"},
        )
    raise ValueError(f"collector.backend={collector.backend!r}: use 'local' or 'ray'")


def make_exploration_policy(collector: CollectorSchema | Any, policy: nn.Module, domain: PerturbationDomain) -> nn.Module:
    r"""The collection policy: ``policy`` followed by TorchRL's ``AdditiveGaussianModule`` where ``collector.action_noise > 0``.

    .. math::

        a = \mathrm{clip}\big(a_\pi + \sigma\, h\, \epsilon,\ a_{low},\ a_{high}\big), \qquad
        \epsilon \sim \mathcal{N}(0, I), \quad h = (a_{high} - a_{low}) / 2,

    with ``sigma = collector.action_noise`` (constant: no annealing). The noise acts only where the
    collector explores (``ExplorationType.RANDOM``). Why: a TanhNormal actor's own sampling vanishes
    where its mean saturates (pre-tanh loc -4.7 at scale 1 puts every draw within 0.01 of the
    bound), which are the states where a saturating policy fails; a failure critic cannot learn an
    action its data never hold there (measured on ``env=trip``, studies/evolve_effect/README.md).
    ``collector.action_noise`` 0 (the default) returns ``policy`` itself.
    """
    sigma = float(group_config("collector", collector).action_noise)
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


def make_loss(loss: AWRBCLossSchema | OfflinePPOLossSchema | FailureCriticBCLossSchema | Any, actor: nn.Module,
              value: nn.Module, domain: PerturbationDomain, data: TensorDictBase, start: nn.Module, *,
              episode_id: torch.Tensor) -> LossSetup:
    """The finetuning objective of the ``loss`` group: ``type`` awr_bc (default), offline_ppo or failure_critic_bc.

    ``awac_bc``, the name configs used before the objective was named for what it computes (the
    advantage is from Monte-Carlo returns: AWR-style), is read as ``awr_bc``.

    ``episode_id`` numbers the (time-ordered) episodes of ``data``. ``data`` is not changed: each
    objective gets a shallow copy with the keys it reads added: ``awr_bc`` the ``crash`` flags of the
    last ``loss.crash_steps`` transitions of each failure; ``offline_ppo`` ``action_log_prob`` (``log
    pi_old`` of the starting policy) and ``task_id``, with per-task weights from the episodes' failure
    rates (in the metadata); ``failure_critic_bc`` the starting policy's ``start_action``.
    """
    loss = group_config("loss", loss)
    if isinstance(loss, AWRBCLossSchema):
        data = data.copy()
        data["crash"] = crash_steps(episode_id, data["next", "terminated"].reshape(-1).float(), loss.crash_steps)
        return LossSetup(AWRBCLoss(
            actor, value, lambda_aw=loss.lambda_aw, lambda_bc=loss.lambda_bc, lambda_v=loss.lambda_v,
            beta=loss.beta, filter_crashes=loss.filter_crashes, lambda_aux=loss.lambda_aux,
            aux_loss=CrashHingeRepulsion(actor, margin=loss.hinge_margin) if loss.lambda_aux > 0 else None,
        ), data, {})
    if isinstance(loss, FailureCriticBCLossSchema):
        return _failure_critic_setup(loss, actor, domain, data, start)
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
                                          floor=loss.task_weight_floor)
               if loss.task_weights else torch.ones(domain.num_tasks))
    loss_fn = OfflinePPOLoss(actor, value, clip_epsilon=loss.clip_epsilon, lambda_bc=loss.lambda_bc,
                             lambda_v=loss.lambda_v, task_weights=weights)
    return LossSetup(loss_fn, data, {"task_weights": weights.tolist()})


def _failure_critic_setup(loss: FailureCriticBCLossSchema, actor: nn.Module, domain: PerturbationDomain,
                          data: TensorDictBase, start: nn.Module) -> LossSetup:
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
                 num_cells=list(loss.qvalue_hidden), activation_class=nn.Tanh)
    loss_fn = FailureCriticBCLoss(actor, qvalue, domain.space.candidates, domain.space.natural_probs(),
                                  action_low=domain.action_low, action_high=domain.action_high, state_keys=state_keys,
                                  lambda_q=loss.lambda_q, lambda_bc=loss.lambda_bc, log_failure=loss.log_failure,
                                  normalize=loss.normalize, inverting_gradients=loss.inverting_gradients,
                                  candidate_samples=loss.candidate_samples,
                                  candidate_uniform_share=loss.candidate_uniform_share)
    updater = HardUpdate(loss_fn, value_network_update_interval=loss.target_update_interval)
    return LossSetup(loss_fn, data, {}, loss.sampling, updater)


def make_logger(logger: LoggerSchema | Any, run_dir: Path) -> Any:
    """A TorchRL logger (``csv`` by default) writing under the run directory."""
    from torchrl.record.loggers import get_logger

    logger = group_config("logger", logger)
    return get_logger(logger.backend, logger_name=str(run_dir / "logs"), experiment_name="evolve")
