r"""The importance-sampled evaluator of a policy's failure rate (``crit-eval``'s estimator).

:func:`evaluate_failure_rate` wraps any TorchRL env that carries an
:class:`~torchrl_crit.envs.transforms.ApplyPerturbation` in a
:class:`~torchrl_crit.envs.transforms.CriticalPerturbation` drawing from the value proposal

.. math::

    q(a \mid s) = (1 - \epsilon)\, P(a) V(s, a) / U(s) + \epsilon P(a)
    \quad (P \text{ where } \max_a V \le g\, U(s)),

rolls out batches of episodes and stops once the confidence interval's relative half-width is
reached (:class:`~torchrl_crit.core.estimate.SequentialFailureRate`). Without a criticality model
it is plain Monte Carlo on the same code path. ``V`` comes from
:func:`~torchrl_crit.evaluate.value_fit.fit_value_criticality` (or a saved model).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from torchrl_crit.core import keys
from torchrl_crit.core.estimate import (
    FailureRateEstimate,
    SequentialFailureRate,
    failure_rate,
    paired_outcomes,
)
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.core.space import PerturbationSpace

__all__ = ["EpisodeBatch", "EvaluationResult", "evaluate_failure_rate", "evaluation_metrics", "run_episodes"]

EnvFactory = Callable[[int], Any]



def _find_transform(env: Any, cls: type) -> Any:
    """The first ``cls`` transform of ``env`` or of the envs it wraps (None if there is none)."""
    from torchrl.envs import Compose, TransformedEnv

    while isinstance(env, TransformedEnv):  # (hasattr on a SerialEnv asks its sub-envs, recursively)
        parts = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
        found = next((part for part in parts if isinstance(part, cls)), None)
        if found is not None:
            return found
        env = env.base_env
    return None


def _perturbation_space(env: Any, space: PerturbationSpace | None = None) -> PerturbationSpace:
    """The space of the env's ``ApplyPerturbation`` (a clear error where there is none).

    A batched env (``SerialEnv`` / ``ParallelEnv`` of wrapped sub-envs) hides its sub-envs'
    transforms: give ``space`` then; it is checked against the env's ``perturbation`` state spec.
    """
    from torchrl_crit.envs.transforms import ApplyPerturbation

    applier = _find_transform(env, ApplyPerturbation)
    if applier is not None:
        return applier.space if space is None else space
    state_spec = env.full_state_spec
    declared = keys.PERTURBATION in state_spec.keys(True)
    if declared and space is not None:
        if state_spec[keys.PERTURBATION].shape[-1] != space.dim:
            raise ValueError(f"the env's perturbation has {state_spec[keys.PERTURBATION].shape[-1]} dims, "
                             f"the space {space.dim}")
        return space
    if declared:
        raise ValueError("the env's ApplyPerturbation sits inside a batched env: pass space= (e.g. domain.space)")
    raise ValueError(
        "the env has no ApplyPerturbation transform, so it has no 'perturbation' to draw: wrap it as "
        "TransformedEnv(env, ApplyPerturbation(applier, space)) (domains: domain.make_base_env(seed))"
    )


def _wrap(env: Any, space: PerturbationSpace | None, criticality: nn.Module | None, proposal: ProposalConfig,
          *, in_keys: Sequence[str] | None, seed: int) -> tuple[Any, Any]:
    """``TransformedEnv(env, CriticalPerturbation(...))`` over ``space`` (default: the env's)."""
    from torchrl.envs import TransformedEnv

    from torchrl_crit.envs.transforms import CriticalPerturbation

    if _find_transform(env, CriticalPerturbation) is not None:
        raise ValueError("the env already holds a CriticalPerturbation: give the env with ApplyPerturbation only "
                         "(e.g. domain.make_base_env), the evaluator adds the proposal")
    space = _perturbation_space(env, space)
    mode = "uniform" if criticality is None else "guided"
    transform = CriticalPerturbation(space, criticality, proposal=proposal, mode=mode, seed=seed,
                                     in_keys=list(in_keys) if in_keys is not None else None)
    return TransformedEnv(env, transform), transform


@dataclass
class EpisodeBatch:
    """The first episode of every sub-env of one rollout: outcomes, ``log W`` and (optionally) steps."""

    failed: torch.Tensor
    log_weight: torch.Tensor
    steps: TensorDictBase | None = None


def run_episodes(env: Any, policy: Any, *, max_steps: int, keep_steps: bool = False,
                 failed_key: tuple[str, ...] = ("next", "terminated")) -> EpisodeBatch:
    """One ``env.rollout`` and the first episode of each sub-env (no bias toward short episodes).

    Raises:
        RuntimeError: if an episode does not end within ``max_steps`` (set a horizon).
    """
    with torch.no_grad():
        data = env.rollout(max_steps, policy, break_when_any_done=False, break_when_all_done=True)
    if data.ndim == 1:
        data = data.unsqueeze(0)
    data = data.reshape(-1, data.shape[-1])
    done = data["next", "done"].reshape(data.shape)
    if not bool(done.any(-1).all()):
        raise RuntimeError(f"an episode did not end within max_steps={max_steps}: give the env a horizon "
                           "(e.g. torchrl.envs.StepCounter) or raise max_steps")
    first = done.float().argmax(-1)  # index of each row's first done
    rows = torch.arange(data.shape[0])
    failed = data[failed_key].reshape(data.shape)[rows, first].bool()
    log_weight = data["next", keys.EPISODE_LOG_WEIGHT].reshape(data.shape)[rows, first].to(torch.float64)
    steps = None
    if keep_steps:
        valid = torch.arange(data.shape[1])[None, :] <= first[:, None]
        episode = rows[:, None].expand_as(valid)
        steps = data[valid].clone()
        steps.set("episode", episode[valid])
        steps.set(keys.EPISODE_FINAL_LOG_WEIGHT, log_weight[episode[valid]])
        steps.set(keys.FAILED, failed[episode[valid]])
    return EpisodeBatch(failed=failed, log_weight=log_weight, steps=steps)


def evaluation_metrics(guided: Any, paired: Any, *, seed: int, task_ids: torch.Tensor | None = None,
                       task_names: Sequence[str] = (), baseline_failed: torch.Tensor | None = None) -> dict[str, Any]:
    """The loop's evaluation of one policy: IS on guided episodes beside MC on shared-seed uniform ones.

    Args:
        guided: episodes from the guided proposal (``failed``, ``log_weight``).
        paired: uniform episodes on the shared evaluation seeds (``failed``).

    Keyword Args:
        seed: seeds the IS estimate's bootstrap.
        task_ids: the task of each paired episode (multi-task domains): adds ``mc_per_task``.
        task_names: the name of each task id.
        baseline_failed: the baseline's paired outcomes on the same seeds: adds
            ``paired_vs_baseline`` (McNemar on the first ``min(n_a, n_b)`` pairs).

    Returns:
        ``{"is", "mc"[, "mc_per_task"][, "paired_vs_baseline"]}`` as plain dicts.
    """
    out = {"is": failure_rate(guided.failed, guided.log_weight, seed=seed).as_dict(),
           "mc": failure_rate(paired.failed).as_dict()}
    if task_ids is not None:
        out["mc_per_task"] = {name: failure_rate(paired.failed[task_ids == k]).as_dict()
                              for k, name in enumerate(task_names) if bool((task_ids == k).any())}
    if baseline_failed is not None:
        n = min(len(baseline_failed), len(paired.failed))
        out["paired_vs_baseline"] = paired_outcomes(baseline_failed[:n], paired.failed[:n]).as_dict()
    return out


@dataclass
class EvaluationResult:
    """What :func:`evaluate_failure_rate` measured."""

    estimate: FailureRateEstimate
    episodes: int
    failures: int
    ess: float
    max_weight_share: float
    stopped_by: str
    scoring_seconds: float
    simulation_seconds: float
    batches: list[dict[str, float]] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Plain data (for JSON)."""
        out = asdict(self)
        out["estimate"] = self.estimate.as_dict()
        return out


def evaluate_failure_rate(
    make_env: EnvFactory,
    policy: Any,
    criticality: nn.Module | None = None,
    proposal: ProposalConfig | None = None,
    *,
    in_keys: Sequence[str] | None = None,
    space: PerturbationSpace | None = None,
    rel_half_width: float = 0.2,
    confidence: float = 0.95,
    min_failures: int = 10,
    max_episodes: int = 100_000,
    min_episodes: int = 0,
    max_steps: int = 1000,
    seed: int = 0,
    progress: bool = True,
) -> EvaluationResult:
    r"""Failure rate of ``policy`` under the env's natural perturbations, to a relative CI half-width.

    Episodes are drawn from the value proposal of ``criticality`` (or from ``P`` when it is None)
    in batches of the env's batch size, until :math:`z s_n / \sqrt n \le d \hat\mu_n` with at
    least ``min_failures`` failures and ``min_episodes`` episodes, or ``max_episodes``.

    Args:
        make_env: ``seed -> env`` with an :class:`~torchrl_crit.envs.transforms.ApplyPerturbation` (and a
            horizon); batched (``batch_size [B]``) or not.
        policy: a TorchRL policy (deterministic for the zero-variance construction).
        criticality: the value model on ``[state, perturbation]`` (None: Monte Carlo).
        proposal: default :meth:`ProposalConfig.value`.
        in_keys: observation entries of the criticality state (default ``["observation"]``).
        space: the perturbation space (default: the env's ``ApplyPerturbation``'s; needed for a
            ``SerialEnv`` / ``ParallelEnv`` of wrapped sub-envs).
        rel_half_width: target ``d`` (> 0).
        confidence: CI level.
        min_failures: failures needed before stopping.
        max_episodes: episode cap.
        min_episodes: episodes before the rule may stop (a pilot budget; 0: none).
        max_steps: steps per rollout (at least the horizon).
        seed: seed of the env and of the draws.
        progress: a tqdm bar with the estimate, CI and ESS.

    Returns:
        :class:`EvaluationResult`.

    Raises:
        ValueError: on ``rel_half_width <= 0``, an env without ``ApplyPerturbation``, or a
            criticality model whose scores are NaN (raised at the first draw).

    Examples:
        >>> from torchrl_crit.domains.pendulum import PendulumConfig, PendulumDomain
        >>> domain = PendulumDomain(PendulumConfig(push_scale=60.0))
        >>> result = evaluate_failure_rate(lambda s: domain.make_base_env(s, num_envs=200),
        ...     domain.make_baseline_policy(), None, max_episodes=400, progress=False)
        >>> result.episodes, result.stopped_by, 0.3 < result.estimate.rate < 0.7
        (200, 'half_width', True)
    """
    sequential = SequentialFailureRate(rel_half_width=rel_half_width, confidence=confidence,
                                       min_failures=min_failures, max_episodes=max_episodes,
                                       min_episodes=min_episodes)
    proposal = proposal if proposal is not None else ProposalConfig.value()
    env, transform = _wrap(make_env(seed), space, criticality, proposal, in_keys=in_keys, seed=seed)
    bar = tqdm(total=max_episodes, desc="IS evaluation" if criticality is not None else "MC evaluation",
               disable=not progress, leave=False)
    batches: list[dict[str, float]] = []
    start = time.perf_counter()
    try:
        while not sequential.done:
            episodes = run_episodes(env, policy, max_steps=max_steps)
            sequential.update(episodes.failed, episodes.log_weight)
            est = sequential.estimate()
            batches.append({"episodes": est.n, "rate": est.rate, "low": est.low, "high": est.high, "ess": est.ess,
                            "mean_weight": est.mean_weight})
            bar.update(int(episodes.failed.numel()))
            bar.set_postfix(rate=f"{est.rate:.3g}", ci=f"[{est.low:.3g}, {est.high:.3g}]", ess=f"{est.ess:.0f}")
    finally:
        bar.close()
        env.close()
    total = time.perf_counter() - start
    estimate = sequential.estimate()
    return EvaluationResult(
        estimate=estimate, episodes=estimate.n, failures=estimate.n_failures, ess=estimate.ess,
        max_weight_share=sequential.max_weight_share(), stopped_by="half_width" if sequential.target_reached else "max_episodes",
        scoring_seconds=transform.draw_seconds, simulation_seconds=total - transform.draw_seconds, batches=batches,
    )
