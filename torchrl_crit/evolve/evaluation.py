"""The loop's evaluation of a policy: IS beside shared-seed Monte Carlo, exact MC, and the value evaluator.

Units ``<policy>_eval`` (classifier IS on guided episodes, uniform episodes on the shared seeds,
the domain's exact Monte Carlo where ``eval.exact_episodes > 0``), ``value_<policy>`` (the
evaluator's ``V``) and ``<policy>_evaluator`` (``crit-eval``'s sequential estimate).
"""

from __future__ import annotations

import functools
from typing import Any

import torch
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_crit.core.estimate import failure_rate, paired_outcomes
from torchrl_crit.core.fit import load_criticality, save_criticality
from torchrl_crit.evaluate.evaluator import evaluate_failure_rate, evaluation_metrics
from torchrl_crit.evaluate.value_fit import fit_value_criticality
from torchrl_crit.evolve.context import RunContext
from torchrl_crit.modules import RoutedPolicy

__all__ = ["evaluate", "evaluate_round", "evaluator", "evaluator_max_episodes", "exact_outcomes", "value_estimate",
           "value_for"]


def evaluate(ctx: RunContext, unit: str, policy: nn.Module, criticality: nn.Module, seed: int) -> dict[str, Any]:
    """IS estimate plus uniform episodes on the shared evaluation seeds (saved per episode)."""
    ev = ctx.eval
    guided = ctx.episodes(policy, criticality, mode="guided", n=ev.is_episodes, seed=seed, desc=f"{unit} IS",
                          keep_steps=True, proposal=ctx.is_proposal)
    paired = ctx.episodes(policy, criticality, mode="uniform", n=ev.paired_episodes,
                          seed=ctx.seed("eval_paired"), desc=f"{unit} MC", keep_steps=True)
    ctx.run.save_tensors(unit, {"is_failed": guided.failed, "is_log_weight": guided.log_weight,
                                "mc_failed": paired.failed})
    ctx.run.save_rollouts(f"{unit}_uniform", paired.steps)
    ctx.run.save_rollouts(f"{unit}_guided", guided.steps)  # the new policy's failures, for the refit
    task_ids = None
    if ctx.domain.num_tasks > 1 and paired.steps is not None:
        first = paired.steps[paired.steps["step"] == 0]  # one row per episode, in episode order
        task_ids = ctx.domain.task_ids(first["observation"])
    baseline_failed = None
    if unit == "baseline_eval":
        baseline_failed = paired.failed
    elif ctx.run.is_done("baseline_eval"):
        baseline_failed = ctx.run.load_tensors("baseline_eval")["mc_failed"]
    metrics = evaluation_metrics(guided, paired, seed=seed, task_ids=task_ids, task_names=ctx.domain.task_names,
                                 baseline_failed=baseline_failed)
    if ev.exact_episodes > 0:
        metrics.update(_exact(ctx, unit, policy, criticality))
    return metrics


def evaluate_round(ctx: RunContext, tag: str, rnd: int) -> dict[str, Any]:
    """Evaluate the round-``rnd`` policy ``tag`` with the criticality model of round ``rnd - 1``."""
    return evaluate(ctx, f"{tag}_eval", ctx.artifacts.policy(tag), ctx.artifacts.criticality(f"r{rnd - 1}"),
                    ctx.seed("eval_is", rnd))


def exact_outcomes(ctx: RunContext, policy: nn.Module, criticality: nn.Module, seed: int,
                   routed_episodes: int) -> torch.Tensor:
    """The domain's exact Monte Carlo of ``policy`` (a routed policy: fewer episodes, it scores every candidate)."""
    if isinstance(policy, RoutedPolicy):
        return ctx.domain.exact_outcomes(policy, routed_episodes, seed=seed, criticality=criticality,
                                         progress=ctx.progress)
    return ctx.domain.exact_outcomes(policy, ctx.eval.exact_episodes, seed=seed, progress=ctx.progress)


def _exact(ctx: RunContext, unit: str, policy: nn.Module, criticality: nn.Module) -> dict[str, Any]:
    """``exact``: the domain's exact MC on the shared seed, paired with the baseline's (McNemar)."""
    failed = exact_outcomes(ctx, policy, criticality, ctx.seed("eval_exact"), ctx.eval.exact_routed_episodes)
    ctx.run.save_tensors(f"{unit}_exact", {"failed": failed})
    out: dict[str, Any] = {"exact": failure_rate(failed).as_dict()}
    if unit != "baseline_eval" and ctx.run.is_done("baseline_eval"):
        base = ctx.run.load_tensors("baseline_eval_exact")["failed"]
        n = min(base.numel(), failed.numel())  # episode i is the same episode in both (common random numbers)
        out["exact_paired_vs_baseline"] = paired_outcomes(base[:n], failed[:n]).as_dict()
    return out


def _evaluation_env(ctx: RunContext, seed: int) -> Any:
    """The evaluator's batched env (``evaluation.batch`` sub-envs, each seeded apart)."""
    return ctx.domain.make_batched_env(seed, ctx.evaluation.batch)


def _fit_value(ctx: RunContext, name: str, policy: nn.Module, seed: int) -> dict[str, Any]:
    """``value_<name>``: the failure value ``V(s, a)`` of ``policy`` (``crit-eval``'s fit; its episodes are counted)."""
    hidden = ctx.evaluation.hidden  # the value model's widths (None: the domain's preset)
    torch.manual_seed(seed)
    model = ctx.domain.make_criticality_model(tuple(hidden) if hidden else None)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        fitted = fit_value_criticality(functools.partial(_evaluation_env, ctx), policy, model, ctx.value_fit_config,
                                       in_keys=ctx.domain.crit_state_keys, space=ctx.domain.space, seed=seed,
                                       progress=ctx.progress)
    save_criticality(fitted.model, ctx.run.checkpoint(f"value_{name}.pt"))
    return {"episodes": int(fitted.episodes), "policy": name}


def value_for(ctx: RunContext, name: str, policy: nn.Module, rnd: int) -> tuple[nn.Module, dict[str, Any]]:
    """The evaluator's ``V`` for policy ``name``: the baseline's, or (``eval.evaluator_refit``) its own."""
    own = name == "baseline" or ctx.eval.evaluator_refit
    value_name = name if own else "baseline"
    record = ctx.unit(f"value_{value_name}", functools.partial(
        _fit_value, ctx, value_name, policy if own else ctx.artifacts.baseline(), ctx.seed("value_fit", rnd)))
    return load_criticality(ctx.run.checkpoint(f"value_{value_name}.pt"))[0], record


def value_estimate(ctx: RunContext, policy: nn.Module, value: nn.Module, seed: int, max_episodes: int) -> dict[str, Any]:
    """``crit-eval``'s sequential IS estimate of ``policy`` with the value criticality ``value``."""
    evaluation = ctx.evaluation
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        result = evaluate_failure_rate(
            functools.partial(_evaluation_env, ctx), policy, value, ctx.evaluation_proposal,
            rel_half_width=evaluation.rel_half_width, confidence=evaluation.confidence,
            min_failures=evaluation.min_failures, max_episodes=int(max_episodes),
            min_episodes=min(evaluation.min_episodes, int(max_episodes)),  # a smaller cap wins
            in_keys=ctx.domain.crit_state_keys, space=ctx.domain.space, seed=seed, progress=ctx.progress)
    out = result.as_dict()
    out.pop("batches")
    return out


def evaluator(ctx: RunContext, unit: str, name: str, policy: nn.Module, rnd: int) -> dict[str, Any]:
    """``<unit>_evaluator``: ``crit-eval``'s sequential IS estimate of ``policy`` beside the unit's MC / exact."""
    value, fit = value_for(ctx, name, policy, rnd)
    out = value_estimate(ctx, policy, value, ctx.seed("evaluator", rnd), evaluator_max_episodes(ctx))
    # the fit is charged to the policy it was fitted for (a shared baseline V: to the baseline only)
    out["fit_episodes"] = int(fit["episodes"]) if fit["policy"] == name else 0
    out["value"] = f"value_{fit['policy']}"
    exact = ctx.run.metric(unit).get("exact")
    if exact is not None:  # the truth it is held to, where the domain has one
        out["covers_exact"] = bool(out["estimate"]["low"] <= exact["rate"] <= out["estimate"]["high"])
    if name == "baseline" and ctx.eval.reference:
        out["reference"] = ctx.reference(ctx.eval.reference)  # None: no JSON of the folder is this regime's
        out["reference_searched"] = ctx.eval.reference
    return out


def evaluator_max_episodes(ctx: RunContext) -> int:
    """The evaluator's episode cap per policy: ``eval.evaluator_max_episodes`` (the loop's budget) or crit-eval's."""
    cap = ctx.eval.evaluator_max_episodes
    return cap if cap is not None else ctx.evaluation.max_episodes
