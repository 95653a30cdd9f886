"""Several finetunes per round (``loop.finetune_candidates: K > 1``, not in the paper), the value evaluator keeping one.

Units ``<arm>_r<r>_candidate<k>`` (candidate ``k``'s finetuning and its selection estimate),
``<arm>_r<r>_start`` (the starting policy on the same episodes) and ``<arm>_r<r>_finetune`` (the
kept policy: the lowest candidate, or the start where none is lower).
"""

from __future__ import annotations

import functools
from typing import Any

import torch
from torch import nn

from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.evolve.context import RunContext
from torchrl_crit.evolve.evaluation import evaluator_max_episodes, value_estimate, value_for
from torchrl_crit.evolve.rounds import finetune_round

__all__ = ["candidate", "candidate_estimate", "select"]


def candidate_estimate(ctx: RunContext, name: str, policy: nn.Module, rnd: int) -> dict[str, Any]:
    """The value evaluator's estimate of a candidate on the round's selection episodes (shared by all
    candidates and both arms; apart from the ``evaluator`` episodes the kept policy is reported on).
    """
    value, _ = value_for(ctx, "baseline", ctx.artifacts.baseline(), 0)  # the baseline's V: one proposal for all
    cap = ctx.loop.candidate_episodes or evaluator_max_episodes(ctx)
    return {"policy": name, **value_estimate(ctx, policy, value, ctx.seed("candidate_select", rnd), cap)}


def candidate(ctx: RunContext, arm: str, rnd: int, policy_name: str, k: int) -> dict[str, Any]:
    """``<arm>_r<rnd>_candidate<k>``: candidate ``k``'s finetuning and its selection estimate."""
    info = finetune_round(ctx, arm, rnd, policy_name, candidate=k)
    name = f"{arm}_r{rnd}_c{k}"
    return {"finetune": info, **candidate_estimate(ctx, name, ctx.artifacts.policy(name), rnd)}


def select(ctx: RunContext, arm: str, rnd: int, policy_name: str) -> dict[str, Any]:
    """``<arm>_r<rnd>_finetune`` with candidates: keep the candidate of the lowest selection estimate,
    or the starting policy where none is lower than its own estimate on the same episodes.
    """
    records = [ctx.run.metric(f"{arm}_r{rnd}_candidate{k}") for k in range(ctx.loop.finetune_candidates)]
    start = ctx.unit(f"{arm}_r{rnd}_start", functools.partial(
        candidate_estimate, ctx, policy_name, ctx.artifacts.policy(policy_name), rnd))
    rates = [r["estimate"]["rate"] for r in records]
    best = min(range(len(rates)), key=rates.__getitem__)
    kept = best if rates[best] < start["estimate"]["rate"] else None
    source = ctx.run.checkpoint(f"policy_{arm}_r{rnd}_c{best}.pt") if kept is not None else None
    state = torch.load(source, weights_only=True) if source else ctx.artifacts.policy(policy_name).state_dict()
    atomic_torch_save(state, ctx.run.checkpoint(f"policy_{arm}_r{rnd}.pt"))
    return {"candidates": [{"seed": r["finetune"]["seed"], "estimate": r["estimate"], "episodes": r["episodes"]}
                           for r in records],
            "start": {"policy": policy_name, "estimate": start["estimate"], "episodes": start["episodes"]},
            "kept": kept, **(records[kept]["finetune"] if kept is not None else {})}
