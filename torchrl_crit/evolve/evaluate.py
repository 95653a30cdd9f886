r"""Importance-sampled evaluation of a policy's failure rate, and fitting the value criticality for it.

:func:`evaluate_failure_rate` is the standalone evaluator: it wraps any TorchRL env that carries
an :class:`~torchrl_crit.envs.transforms.ApplyPerturbation` in a
:class:`~torchrl_crit.envs.transforms.CriticalPerturbation` drawing from the value proposal

.. math::

    q(a \mid s) = (1 - \epsilon)\, P(a) V(s, a) / U(s) + \epsilon P(a)
    \quad (P \text{ where } \max_a V \le g\, U(s)),

rolls out batches of episodes and stops once the confidence interval's relative half-width is
reached (:class:`~torchrl_crit.core.estimate.SequentialFailureRate`). Without a criticality model
it is plain Monte Carlo on the same code path.

:func:`fit_value_criticality` learns ``V`` within a stated episode budget, as a
cross-entropy-style adaptive IS: a proxy round under a stressed natural distribution
``P' \propto P^{T} e^{\lambda |a| + \sum_d (\lambda_d a_d + \nu_d |a_d|)}`` (failures common,
same dynamics) gives a first ``V``; each guided round then draws from the proposal of the current
``V`` and refits it: by default by fitted value iteration on every round so far, unweighted
(targets ``U(s_{t+1})`` under ``P``), or on the guided rounds' episode outcomes with
future-likelihood-ratio weights (:mod:`torchrl_crit.core.criticality.value`). The estimate it
serves stays unbiased whatever ``V`` is, and ``V`` moves toward the zero-variance one. Every
episode spent here counts in the evaluation's budget. The proxy round reports its own IS estimate
of the rate (``proxy_is_rate``): far below the truth, the proxy fails the system another way than
``P`` does and teaches ``V`` the wrong mechanism (benchmarks/README.md, the Go2 rare regime).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from torchrl_crit.core import keys
from torchrl_crit.core.criticality.value import (
    BootstrapTransitions,
    ValueTrainingSet,
    calibration_table,
    fit_value_by_bootstrapping,
    value_training_set,
)
from torchrl_crit.core.estimate import (
    FailureRateEstimate,
    SequentialFailureRate,
    failure_rate,
    paired_outcomes,
)
from torchrl_crit.core.fit import FitConfig, fit_criticality, predict_proba
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.weights import effective_sample_size
from torchrl_crit.domains.base import criticality_inputs

__all__ = [
    "EpisodeBatch",
    "EvaluationResult",
    "ValueFitConfig",
    "ValueFitResult",
    "evaluate_failure_rate",
    "evaluation_metrics",
    "fit_value_criticality",
    "run_episodes",
]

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


@dataclass
class ValueFitConfig:
    r"""The budget and settings of :func:`fit_value_criticality` (defaults: the pendulum's, measured).

    Args:
        proxy_episodes: episodes of the stressed proxy round.
        proxy_temperature: ``P' \propto P^T`` (``T < 1`` flattens ``P``: rare perturbations common).
        proxy_tilt: ``P' \propto P^T e^{\lambda |a| / \max |a|}``: favours large perturbations
            (what stresses a uniform ``P``, the accumulating regime; 0: none).
        proxy_linear_tilt: per-dimension tilts ``\lambda_d`` of ``P'`` on the signed coordinate,
            ``e^{\sum_d \lambda_d a_d / \max_k |a_{kd}|}`` (None: none): stresses a direction of one
            dimension (e.g. a bump close ahead, a wide bump).
        proxy_abs_tilt: per-dimension tilts ``\nu_d`` on the magnitude,
            ``e^{\sum_d \nu_d |a_d| / \max_k |a_{kd}|}`` (None: none): both extremes of one
            dimension (e.g. deep holes and high bumps).
        rounds: guided collect -> refit rounds.
        round_episodes: episodes per guided round.
        max_log_weight: clip of the future log likelihood ratio in the labels' weights.
        proposal: the value proposal of the guided rounds (and of the evaluation).
        fit: BCE settings (epochs per refit; the epoch kept has the best validation log loss).
        targets: ``"outcome"`` (episode outcomes, future-ratio weights) or ``"bootstrap"``
            (fitted value iteration on all rounds, proxy included, unweighted: targets
            ``U(s_{t+1})`` under ``P``).
        bootstrap_iterations: value-iteration sweeps per refit (``"bootstrap"``; reach the horizon).
        bootstrap_epochs: BCE epochs per sweep.
        candidate_samples: per step, estimate the target's expectation under ``P`` from this many
            draws instead of summing over every candidate (``None``: exact; large candidate sets).
    """

    proxy_episodes: int = 200
    proxy_temperature: float = 0.5
    proxy_tilt: float = 0.0
    proxy_linear_tilt: list[float] | None = None
    proxy_abs_tilt: list[float] | None = None
    rounds: int = 2
    round_episodes: int = 200
    max_log_weight: float = 5.0
    proposal: ProposalConfig = field(default_factory=ProposalConfig.value)
    fit: FitConfig = field(default_factory=lambda: FitConfig(
        epochs=60, batch_size=256, lr=3e-3, select_by="log_loss", val_fraction=0.2, progress=False))
    targets: str = "bootstrap"  # measured: relative variance 0.7 vs 39 per episode at 1e-2 (benchmarks/README.md)
    bootstrap_iterations: int = 40
    bootstrap_epochs: int = 2
    candidate_samples: int | None = None

    def __post_init__(self) -> None:
        if self.proxy_episodes < 1 or self.rounds < 0 or (self.rounds and self.round_episodes < 1):
            raise ValueError("proxy_episodes must be >= 1, rounds >= 0 and round_episodes >= 1")
        if not math.isfinite(self.proxy_tilt) or self.proxy_tilt < 0:
            raise ValueError(f"proxy_tilt must be a finite number >= 0, got {self.proxy_tilt}")
        for name in ("proxy_linear_tilt", "proxy_abs_tilt"):
            tilts = getattr(self, name)
            if tilts is not None:
                tilts = [float(t) for t in tilts]
                if not tilts or not all(math.isfinite(t) for t in tilts):
                    raise ValueError(f"{name} must be a non-empty list of finite numbers (one per perturbation "
                                     f"dimension) or None, got {getattr(self, name)}")
                setattr(self, name, tilts)
        if not 0.0 < self.proxy_temperature <= 1.0:
            raise ValueError(f"proxy_temperature must lie in (0, 1], got {self.proxy_temperature}")
        if self.targets not in ("outcome", "bootstrap"):
            raise ValueError(f"targets must be 'outcome' or 'bootstrap', got {self.targets!r}")
        if self.candidate_samples is not None and self.candidate_samples < 1:
            raise ValueError(f"candidate_samples must be >= 1 or None, got {self.candidate_samples}")
        if self.fit.select_by != "log_loss":
            raise ValueError("a value model is used in absolute terms: fit.select_by must be 'log_loss'")

    @property
    def budget(self) -> int:
        """Episodes spent fitting: ``proxy_episodes + rounds * round_episodes``."""
        return self.proxy_episodes + self.rounds * self.round_episodes


@dataclass
class ValueFitResult:
    """The fitted value model, the episodes it cost and per-round diagnostics."""

    model: nn.Module
    episodes: int
    rounds: list[dict[str, Any]]


def _stressed(space: PerturbationSpace, temperature: float, tilt: float = 0.0,
              linear_tilt: Sequence[float] | None = None, abs_tilt: Sequence[float] | None = None) -> PerturbationSpace:
    # log P'(a) = T log P(a) + tilt |a| / max|a| + sum_d (linear_d a_d + abs_d |a_d|) / max_k |a_kd| + const:
    # T < 1 flattens a peaked P; the tilts favour large perturbations, or one end / both ends of a dimension
    candidates = space.candidates.to(torch.float64)
    log_natural = space.natural_probs().to(torch.float64).log() * temperature
    if tilt:
        norms = candidates.norm(dim=-1)
        log_natural = log_natural + tilt * norms / norms.max().clamp_min(1e-12)
    scaled = candidates / candidates.abs().amax(0).clamp_min(1e-12)  # each dimension in [-1, 1]
    for name, tilts, coordinate in (("proxy_linear_tilt", linear_tilt, scaled), ("proxy_abs_tilt", abs_tilt,
                                                                                   scaled.abs())):
        if tilts is None:
            continue
        if len(tilts) != space.dim:
            raise ValueError(f"{name} has {len(tilts)} entries, the perturbation space {space.dim} dimensions: "
                             "give one tilt per dimension (0 leaves a dimension as it is)")
        log_natural = log_natural + coordinate @ torch.as_tensor(tilts, dtype=torch.float64)
    tempered = torch.softmax(log_natural, 0).to(space.natural_probs().dtype)
    return PerturbationSpace(space.candidates, natural=tempered, grid_shape=space.grid_shape)


def _collect(env: Any, policy: Any, episodes: int, *, max_steps: int) -> tuple[TensorDictBase, torch.Tensor,
                                                                              torch.Tensor]:
    parts, failed, log_w, offset = [], [], [], 0
    while offset < episodes:
        batch = run_episodes(env, policy, max_steps=max_steps, keep_steps=True)
        batch.steps.set("episode", batch.steps["episode"] + offset)
        parts.append(batch.steps)
        failed.append(batch.failed)
        log_w.append(batch.log_weight)
        offset += batch.failed.numel()
    return torch.cat(parts), torch.cat(failed), torch.cat(log_w)


def fit_value_criticality(
    make_env: EnvFactory,
    policy: Any,
    model: nn.Module,
    config: ValueFitConfig | None = None,
    *,
    in_keys: Sequence[str] | None = None,
    space: PerturbationSpace | None = None,
    max_steps: int = 1000,
    seed: int = 0,
    progress: bool = True,
) -> ValueFitResult:
    """Fit the failure value ``V(s, a)`` by a stressed proxy round and guided refits (in place).

    Args:
        make_env: ``seed -> env`` with an ``ApplyPerturbation`` (as for :func:`evaluate_failure_rate`).
        policy: the policy being evaluated.
        model: a fresh criticality network on ``[state, perturbation]`` (trained in place).
        config: budget and settings.
        in_keys: observation entries of the criticality state.
        space: the perturbation space (default: the env's; see :func:`evaluate_failure_rate`).
        max_steps: steps per rollout.
        seed: base seed; round ``r`` uses ``seed + r`` for its env and draws.
        progress: a tqdm bar over rounds.

    Returns:
        :class:`ValueFitResult` (``episodes`` = ``config.budget``, or a little more when the
        env's batch size does not divide the round sizes); round 0's record holds
        ``proxy_is_rate`` and ``proxy_failure_ess`` (see :func:`_proxy_relevance`).

    Raises:
        ValueError: if the proxy round has no failure (nothing to fit ``V`` on), or a per-dimension
            tilt does not match the space's dimensions.
    """
    config = config or ValueFitConfig()
    in_keys = list(in_keys) if in_keys is not None else ["observation"]
    rounds: list[dict[str, Any]] = []
    used = 0
    bar = tqdm(total=config.rounds + 1, desc="value criticality", disable=not progress, leave=False)
    # round 0: the stressed proxy P'
    base = make_env(seed)
    space = _perturbation_space(base, space)
    proxy = _stressed(space, config.proxy_temperature, config.proxy_tilt, config.proxy_linear_tilt,
                      config.proxy_abs_tilt)
    env, _ = _wrap(base, proxy, None, ProposalConfig.uniform(), in_keys=in_keys, seed=seed)
    steps, failed, _ = _collect(env, policy, config.proxy_episodes, max_steps=max_steps)
    env.close()
    used += failed.numel()
    if not bool(failed.any()):
        raise ValueError(f"the stressed proxy round had no failure in {failed.numel()} episodes, so there is nothing "
                         "to fit V on: stress it more (proxy_tilt / proxy_linear_tilt / proxy_abs_tilt, a lower "
                         "proxy_temperature) or give more proxy_episodes")
    bootstrap = config.targets == "bootstrap"
    transitions: list[BootstrapTransitions] = []  # "bootstrap": every round, the proxy included
    guided: list[ValueTrainingSet] = []  # "outcome": the guided rounds, future-ratio weighted
    inputs = criticality_inputs(steps, in_keys)
    if bootstrap:
        transitions.append(_transitions(steps, inputs, in_keys))
        _bootstrap(model, space, transitions, config, seed)
    else:  # labels unweighted: V under P', the right shape, too large
        _refit(model, value_training_set(inputs, steps[keys.FAILED]), config.fit, seed)
    rounds.append({"round": 0, "kind": "stressed proxy", "episodes": int(failed.numel()),
                   "failures": int(failed.sum()), **_proxy_relevance(steps, failed, space, proxy)})
    bar.update(1)
    for rnd in range(1, config.rounds + 1):
        env, _ = _wrap(make_env(seed + rnd), space, model, config.proposal, in_keys=in_keys, seed=seed + rnd)
        steps, failed, log_w = _collect(env, policy, config.round_episodes, max_steps=max_steps)
        env.close()
        used += failed.numel()
        sequential = SequentialFailureRate()
        sequential.update(failed, log_w)
        est = sequential.estimate()
        record = {"round": rnd, "kind": "guided", "episodes": int(failed.numel()), "failures": int(failed.sum()),
                  "rate": est.rate, "low": est.low, "high": est.high, "ess": est.ess,
                  "ess_per_100": 100.0 * est.ess / est.n,
                  # ESS of W 1_f, (sum W F)^2 / sum (W F)^2: the failing episodes' effective count
                  "failure_ess_per_100": 100.0 * effective_sample_size(log_w[failed.bool()]) / max(est.n, 1),
                  "relative_variance": (est.std_error ** 2 * est.n / est.rate ** 2) if est.rate > 0 else math.inf}
        inputs = criticality_inputs(steps, in_keys)
        if bootstrap:
            transitions.append(_transitions(steps, inputs, in_keys))
            record["bootstrap"] = _bootstrap(model, space, transitions, config, seed + rnd)[-1]
        else:
            guided.append(value_training_set(inputs, steps[keys.FAILED], steps[keys.EPISODE_LOG_WEIGHT],
                                             steps[keys.EPISODE_FINAL_LOG_WEIGHT],
                                             max_log_weight=config.max_log_weight))
            train = ValueTrainingSet(*(torch.cat(column) for column in zip(*guided, strict=True)))  # all guided rounds
            if torch.unique(train.labels).numel() == 2:
                _refit(model, train, config.fit, seed + rnd)
                probs = predict_proba(model, train.inputs).numpy()
                _, record["low_end_relative_ece"] = calibration_table(train.labels.numpy(), probs,
                                                                      train.weights.numpy())
        rounds.append(record)
        bar.update(1)
    bar.close()
    return ValueFitResult(model=model, episodes=used, rounds=rounds)


def _proxy_relevance(steps: TensorDictBase, failed: torch.Tensor, space: PerturbationSpace,
                     proxy: PerturbationSpace) -> dict[str, float]:
    """The proxy round's own IS estimate of ``mu`` and the effective count of its failures.

    ``mu_hat = mean_i 1_f(i) W_i`` with ``W_i = prod_t P(a_t) / P'(a_t)`` is unbiased for the rate under
    ``P``; far below the truth with a failure ESS near 1, the proxy's failures are not the ones ``P``
    produces (a proxy too far from ``P`` teaches ``V`` another failure mechanism).
    """
    index = steps[keys.PERTURBATION_INDEX].reshape(-1).long()
    step_log_ratio = (space.natural_probs().double().log() - proxy.natural_probs().double().log())[index]
    episode_log_ratio = torch.zeros(failed.numel(), dtype=torch.float64).index_add_(
        0, steps["episode"].reshape(-1).long(), step_log_ratio)
    fails = failed.bool().reshape(-1)
    return {"proxy_is_rate": float((episode_log_ratio.exp() * fails).mean()),
            "proxy_failure_ess": effective_sample_size(episode_log_ratio[fails]) if bool(fails.any()) else 0.0}


def _refit(model: nn.Module, train: Any, fit: FitConfig, seed: int) -> None:
    fit_criticality(model, train.inputs, train.labels, config=replace(fit, seed=seed), sample_weight=train.weights)


def _transitions(steps: TensorDictBase, inputs: torch.Tensor, in_keys: Sequence[str]) -> BootstrapTransitions:
    next_states = torch.cat([steps["next", key].float().reshape(steps.shape[0], -1) for key in in_keys], -1)
    return BootstrapTransitions(inputs, next_states,
                                steps["next", "terminated"].reshape(-1).bool(), steps["next", "done"].reshape(-1).bool())


def _bootstrap(model: nn.Module, space: PerturbationSpace, parts: list[BootstrapTransitions], config: ValueFitConfig,
               seed: int) -> list[dict[str, float]]:
    transitions = BootstrapTransitions(*(torch.cat(column) for column in zip(*parts, strict=True)))
    return fit_value_by_bootstrapping(model, space.candidates, space.natural_probs(), transitions,
                                      iterations=config.bootstrap_iterations, epochs=config.bootstrap_epochs,
                                      lr=config.fit.lr, seed=seed, candidate_samples=config.candidate_samples)
