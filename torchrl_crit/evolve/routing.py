"""Routing: the routed policy's failure rate for each tau on validation seeds, and the best tau (unit ``routing``)."""

from __future__ import annotations

from typing import Any

from torchrl_crit.core.estimate import failure_rate
from torchrl_crit.core.routing import best_threshold
from torchrl_crit.evolve.context import RunContext
from torchrl_crit.evolve.evaluation import exact_outcomes
from torchrl_crit.modules import RoutedPolicy

__all__ = ["routing"]


def routing(ctx: RunContext, final: str, crit_name: str) -> dict[str, Any]:
    """Routed failure rate per tau on validation seeds (uniform episodes); pick the best."""
    crit = ctx.artifacts.criticality(crit_name)
    ev = ctx.eval
    taus = [float(t) for t in ev.routing_taus]
    rates = []
    for tau in taus:
        routed = RoutedPolicy(ctx.artifacts.baseline(), ctx.artifacts.policy(final), tau=tau)
        if ev.exact_episodes > 0:  # the truth on validation seeds, not a 1,000-episode sample
            failed = exact_outcomes(ctx, routed, crit, ctx.seed("routing"), ev.routing_episodes)
        else:
            failed = ctx.episodes(routed, crit, mode="uniform", n=ev.routing_episodes,
                                  seed=ctx.seed("routing"), desc=f"routing tau={tau}").failed
        rates.append(failure_rate(failed).as_dict())
    return {"taus": taus, "rates": rates, "tau": taus[best_threshold(taus, [r["rate"] for r in rates])],
            "policy": final}
