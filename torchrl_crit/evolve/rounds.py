"""One round of an arm: its collection (guided by the criticality, or uniform) and its finetuning.

Units ``<arm>_r<r>_collect`` and ``<arm>_r<r>_finetune`` (with ``loop.finetune_candidates > 1``,
candidate ``k``'s finetuning; :mod:`~torchrl_crit.evolve.candidates` keeps one).
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase

from torchrl_crit.core import keys
from torchrl_crit.core.io import atomic_torch_save
from torchrl_crit.evolve.context import RunContext
from torchrl_crit.evolve.finetune import finetune

__all__ = ["collect", "finetune_round", "merged_rollouts"]


def collect(ctx: RunContext, arm: str, rnd: int, policy_name: str, crit_name: str) -> dict[str, Any]:
    """Round ``rnd`` of ``arm``: guided episodes (the eps-mixture proposal) or uniform ones."""
    tag = f"{arm}_r{rnd}"
    mode = "guided" if arm == "guided" else "uniform"
    rec = ctx.episodes(ctx.artifacts.policy(policy_name), ctx.artifacts.criticality(crit_name), mode=mode,
                       n=ctx.loop.episodes_per_round, seed=ctx.seed(f"collect_{arm}", rnd), desc=tag,
                       keep_steps=True, explore=True)
    ctx.run.save_rollouts(tag, rec.steps)
    return {"episodes": len(rec), "failures": int(rec.failed.sum()),
            "log_weight_mean": float(rec.log_weight.mean())}


def merged_rollouts(ctx: RunContext, arm: str, rnd: int) -> tuple[TensorDictBase, torch.Tensor]:
    """Rounds 0..``rnd`` of ``arm``'s saved rollouts merged (what round ``rnd`` finetunes on).

    Returns:
        The transitions the finetuning reads and a distinct id per episode ``[N]``.
    """
    names = ["round0"] + [f"{arm}_r{i}" for i in range(1, rnd + 1)]
    state_keys = [k for k in ctx.domain.crit_state_keys if k != "observation"]
    parts = [ctx.run.load_rollouts(name).to_tensordict().select(
        "observation", "action", "episode", "step", keys.PERTURBATION, *state_keys, ("next", "observation"),
        *(("next", k) for k in state_keys), ("next", "terminated"), ("next", "done"),
        keys.EPISODE_FINAL_LOG_WEIGHT) for name in names]
    episode_id = torch.cat([p["episode"] + 1_000_000 * i for i, p in enumerate(parts)])
    return torch.cat(parts), episode_id


def finetune_round(ctx: RunContext, arm: str, rnd: int, policy_name: str, candidate: int | None = None) -> dict[str, Any]:
    """Finetune from ``policy_name`` on rounds 0..rnd of ``arm`` merged, drawn by episode weight.

    ``candidate`` ``k`` (``loop.finetune_candidates > 1``) writes ``policy_<arm>_r<rnd>_c<k>.pt`` with
    its own finetune seed (candidate 0 has the loop's usual one) instead of the round's policy.
    """
    data, episode_id = merged_rollouts(ctx, arm, rnd)
    seed = ctx.seed("finetune", rnd) if not candidate else ctx.seed("finetune_candidate", rnd) + candidate
    actor, info = finetune(
        ctx.artifacts.policy(policy_name), data, episode_id=episode_id, domain=ctx.domain,
        loss=ctx.loss, optim=ctx.optim, value_hidden=tuple(ctx.cfg.env.actor_hidden),
        seed=seed, scratch_dir=ctx.run.path / "rollouts" / f".buffer_{arm}_r{rnd}",
        logger=ctx.logger, tag=f"{arm}/r{rnd}" if candidate is None else f"{arm}/r{rnd}/c{candidate}",
        progress=ctx.progress)
    name = f"{arm}_r{rnd}" if candidate is None else f"{arm}_r{rnd}_c{candidate}"
    atomic_torch_save(actor.state_dict(), ctx.run.checkpoint(f"policy_{name}.pt"))
    return info if candidate is None else {**info, "seed": seed}
