"""Round 0: the baseline's Monte Carlo, its uniform rollouts (with top-ups) and the criticality fits.

Units ``baseline_mc``, ``round0_collect`` (``round0_topup<k>``), ``round0_criticality`` and the
guided arm's per-round refit ``guided_r<r>_criticality``.
"""

from __future__ import annotations

import functools
import shutil
from typing import Any

import torch

from torchrl_crit.config.groups import hidden_widths, make_fit_config
from torchrl_crit.core.estimate import failure_rate
from torchrl_crit.core.fit import fit_criticality, save_criticality
from torchrl_crit.core.labels import episode_failed
from torchrl_crit.evolve.context import RunContext

__all__ = ["OneClassRollouts", "baseline_mc", "fit_criticality_round", "refit_criticality", "round0_collect",
           "round0_topups"]


class OneClassRollouts(ValueError):
    """Rollouts whose episodes all fail or all succeed: no criticality model can be fitted on them."""


def baseline_mc(ctx: RunContext) -> dict[str, Any]:
    """``baseline_mc``: plain Monte Carlo of the baseline (``eval.mc_episodes``), a cross-check of the IS estimates."""
    placeholder = ctx.placeholder()  # built before the baseline: the order of torch's RNG draws
    rec = ctx.episodes(ctx.artifacts.baseline(), placeholder, mode="uniform", n=ctx.eval.mc_episodes,
                       seed=ctx.seed("baseline_mc"), desc="baseline MC")
    ctx.run.save_tensors("baseline_mc", {"failed": rec.failed})
    return {"mc": failure_rate(rec.failed).as_dict()}


def round0_collect(ctx: RunContext, name: str = "round0", episodes: int | None = None, seed: int | None = None,
                   desc: str = "round 0") -> dict[str, Any]:
    """Uniform, exploring rollouts of the baseline saved as ``name`` (round 0 or one of its top-ups)."""
    placeholder = ctx.placeholder()
    rec = ctx.episodes(ctx.artifacts.baseline(), placeholder, mode="uniform",
                       n=ctx.loop.round0_episodes if episodes is None else episodes,
                       seed=ctx.seed("round0_collect") if seed is None else seed, desc=desc, keep_steps=True,
                       explore=True)
    ctx.run.save_rollouts(name, rec.steps)
    return {"episodes": len(rec), "failures": int(rec.failed.sum())}


def round0_topups(ctx: RunContext) -> list[str]:
    """Round 0's rollouts: the first collection plus top-ups up to ``loop.round0_episodes``.

    A run whose round 0 held one class resumes with a larger ``loop.round0_episodes``
    (``crit-evolve --resume --run-dir D loop.round0_episodes=N``): what was collected is kept
    and only the missing episodes are collected, each top-up with its own seed.
    """
    names = ["round0"]
    collected = int(ctx.run.metric("round0_collect")["episodes"])
    k = 0
    while ctx.run.is_done(f"round0_topup{k}") or collected < ctx.loop.round0_episodes:
        name = f"round0_topup{k}"
        missing = max(ctx.loop.round0_episodes - collected, 0)
        metrics = ctx.unit(name, functools.partial(round0_collect, ctx, name, missing,
                                                   ctx.seed("round0_topup", k), f"round 0 top-up {k}"))
        collected += int(metrics["episodes"])
        names.append(name)
        k += 1
    return names


def fit_criticality_round(ctx: RunContext, rollouts: list[str], rnd: int) -> dict[str, Any]:
    """Fit the round-``rnd`` criticality model on the saved rollouts ``rollouts`` (merged)."""
    parts = [ctx.run.load_rollouts(name).to_tensordict() for name in rollouts]
    offsets = torch.tensor([0, *(int(p["episode"].max()) + 1 for p in parts[:-1])]).cumsum(0)
    for part, offset in zip(parts, offsets.tolist(), strict=True):  # distinct, ordered episode ids
        part["episode"] = part["episode"] + offset
    steps = torch.cat([p.select(*parts[0].keys(True, True)) for p in parts]) if len(parts) > 1 else parts[0]
    failed = episode_failed(steps["episode"], steps["next", "terminated"])  # per episode, ids 0..E-1
    if int(failed.sum()) in (0, failed.numel()):
        raise OneClassRollouts(_one_class_message(ctx, rollouts, failed, rnd))
    labels = ctx.domain.labeling(steps["episode"], steps["step"], failed.long())
    inputs = ctx.domain.criticality_inputs(steps)[labels.step_index]
    seed = ctx.seed("criticality_fit", rnd)
    torch.manual_seed(seed)
    model = ctx.domain.make_criticality_model(hidden_widths(ctx.cfg.criticality))
    result = fit_criticality(model, inputs, labels.label, config=make_fit_config(ctx.cfg.criticality, seed))
    save_criticality(result.model, ctx.run.checkpoint(f"criticality_r{rnd}.pt"),
                     metadata={k: float(v) for k, v in result.val_metrics.items()})
    ctx.run.save_tensors(f"criticality_r{rnd}_val", {"labels": torch.as_tensor(result.val_labels),
                                                     "probs": torch.as_tensor(result.val_probs)})
    return {"val": result.val_metrics, "best_epoch": result.best_epoch, "samples": int(labels.label.numel()),
            "positives": int(labels.label.sum())}


def refit_criticality(ctx: RunContext, rollouts: list[str], rnd: int) -> dict[str, Any]:
    """The guided arm's refit; rollouts of one class keep the previous round's model (it still guides)."""
    try:
        return fit_criticality_round(ctx, rollouts, rnd)
    except OneClassRollouts as err:
        shutil.copyfile(ctx.run.checkpoint(f"criticality_r{rnd - 1}.pt"), ctx.run.checkpoint(f"criticality_r{rnd}.pt"))
        return {"kept_previous": True, "reason": str(err)}


def _one_class_message(ctx: RunContext, rollouts: list[str], failed: torch.Tensor, rnd: int) -> str:
    kind = "failure" if int(failed.sum()) == 0 else "success"
    where = f"round {rnd}'s rollouts {rollouts}: {failed.numel()} episodes, {int(failed.sum())} failures"
    if rnd == 0:
        n = ctx.loop.round0_episodes
        way = (f"raise loop.round0_episodes (now {n}; at a failure rate mu about 5 / mu episodes give 5 "
               f"failures) and keep what was collected: crit-evolve --resume --run-dir {ctx.run.path} "
               f"loop.round0_episodes={4 * n} (only the missing episodes are collected); or stress the env "
               "(a larger perturbation scale) in a new run")
    else:
        way = "raise eval.is_episodes / eval.paired_episodes (the refit's rollouts), or stop at an earlier round"
    return (f"no {kind} in {where}: a criticality model needs both classes. Way on: {way}. "
            f"Every unit completed so far is kept in {ctx.run.path}")
