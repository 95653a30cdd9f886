"""The one table of a run's seeds: every unit's seed is ``cfg.seed + offset + per_round * round``."""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["SEEDS", "WORKER_SEED_STRIDE", "unit_seed"]


class _Seed(NamedTuple):
    offset: int
    per_round: int = 0


#: Every seed of a run: ``cfg.seed + offset + per_round * round`` (round 0: the baseline's units).
#: Collector worker ``i`` adds ``WORKER_SEED_STRIDE * i`` to the seed of the episodes it collects.
SEEDS: dict[str, _Seed] = {
    "baseline_mc": _Seed(1),
    "round0_collect": _Seed(2),
    "round0_topup": _Seed(3_000, 1),   # k-th top-up of round 0 (a resumed run with a larger loop.round0_episodes)
    "criticality_fit": _Seed(0, 1),    # round 0's model: seed; the guided arm's refit in round r: seed + r
    "eval_is": _Seed(3, 10),           # baseline_eval (round 0) and each round's IS episodes
    "eval_paired": _Seed(7_000),       # the uniform episodes every evaluation shares
    "collect_guided": _Seed(0, 100),
    "collect_control": _Seed(50, 100),
    "finetune": _Seed(0, 1),           # candidate 0 (the only one unless loop.finetune_candidates > 1)
    "finetune_candidate": _Seed(20_000, 100),  # candidate k >= 1 of round r: seed + 20,000 + 100 r + k
    "candidate_select": _Seed(11_000, 10),      # the evaluator episodes every candidate of a round shares
    "routing": _Seed(5_000),
    "routed_eval": _Seed(999),
    "eval_exact": _Seed(8_000),        # the exact Monte Carlo every evaluation shares (common random numbers)
    "value_fit": _Seed(9_000, 1),      # the evaluator's V: the baseline's (round 0), a round-r policy's (refit)
    "evaluator": _Seed(9_500, 10),     # the evaluator's episodes; a round's two arms share them
}
WORKER_SEED_STRIDE = 1009


def unit_seed(base: int, name: str, rnd: int = 0) -> int:
    """The seed ``name`` of :data:`SEEDS` gets in round ``rnd`` of a run seeded ``base``.

    Examples:
        >>> unit_seed(0, "collect_control", 2)
        250
    """
    seed = SEEDS[name]
    return int(base) + seed.offset + seed.per_round * rnd
