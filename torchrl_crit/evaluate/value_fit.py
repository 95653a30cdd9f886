r"""Fitting the value criticality ``V(s, a)`` that the evaluator's proposal is built from.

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
``P`` does and teaches ``V`` the wrong mechanism (the Go2 rare regime).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from torchrl_crit.core import keys
from torchrl_crit.core.criticality.value import (
    BootstrapTransitions,
    ValueFitConfig,
    ValueTrainingSet,
    calibration_table,
    fit_value_by_bootstrapping,
    value_training_set,
)
from torchrl_crit.core.estimate import (
    SequentialFailureRate,
)
from torchrl_crit.core.fit import FitConfig, fit_criticality, predict_proba
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.core.space import PerturbationSpace
from torchrl_crit.core.weights import effective_sample_size
from torchrl_crit.domains.base import criticality_inputs
from torchrl_crit.evaluate.evaluator import EnvFactory, _perturbation_space, _wrap, run_episodes

__all__ = ["ValueFitConfig", "ValueFitResult", "fit_value_criticality"]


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
