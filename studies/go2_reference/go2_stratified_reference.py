"""Stratified Monte Carlo reference of the Go2 baseline on flat ground with rare obstacles.

In a perturbation group with a 0 m height level (``height_levels`` odd over a symmetric
``height_range``, e.g. ``perturbation=flat_obstacles``) every step's bump under ``P`` is, independently,
flat with probability ``1 - p`` (a 0 m bump from ``P(. | flat)``) or an obstacle drawn from
``P(. | not flat)``. So the number ``K`` of obstacles among an episode's ``H`` draws is Binomial(``H``,
``p``), and given ``K = k`` the obstacles sit at a uniform ``k``-subset of the steps, each from
``P(. | not flat)``, and the other steps draw from ``P(. | flat)``. Hence, exactly,

    mu = sum_k Binom(k; H, p) h_k,    h_k = P(fail | K = k),

and each ``h_k`` is estimated by Monte Carlo with exactly ``k`` obstacles (every other step flat).
The flat steps must draw from ``P(. | flat)``, not one fixed flat bump: a 0 m bump is not a no-op
in ``bump_mode="replace"``, it zeroes its own disc, which clears what an obstacle left under a
standing foot (never edited while the foot stands there), so one fixed small flat disc is not
``P``'s law (on the same seeds it moved the strata little: studies/go2_reference/README.md; "Flat ground with
rare obstacles", where a gap to plain Monte Carlo at 10x the obstacles is recorded, unexplained).
At ``p ~ 1e-3`` the flat stratum holds ~95% of ``P`` and almost no failures, and the obstacle strata are
sampled as often as their precision needs: a reference to a ~15% half-width costs a few thousand
episodes instead of plain Monte Carlo's ~30,000 (``studies/go2_reference/go2_reference.py``).
The estimate and its interval are :func:`torchrl_crit.core.estimate.stratified_failure_rate`'s
(Jeffreys posteriors per stratum; strata not run add their mass to the upper end); its top-level
``episodes`` / ``rate`` / ``low`` / ``high`` make it an ``eval.reference`` of ``crit-evolve`` like
``go2_reference.py``'s. The same ``h_k``
give the rate at any other ``p`` with the same obstacle mix (``--predict``): a check against plain
Monte Carlo where the rate is common enough to measure directly.

Stratum ``k``'s block ``b`` uses seed ``seed + 100_000 k + b`` (env reset noise, obstacle slots and
bumps), so any block can be rerun alone; the JSON is rewritten atomically after every block and a rerun
resumes it (``--fresh`` starts over).

Usage:
    OMP_NUM_THREADS=1 python studies/go2_reference/go2_stratified_reference.py --perturbation flat_obstacles \
        --strata 0=8000 1=2000 2=400 3=100 --workers 2 --predict 0.012
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from go2_reference import (  # noqa: E402
    RECIPE,
    ROOT,
    code_version,
    make_domain_and_baseline,
    make_go2_domain,
    recipe_settings,
    resumed_blocks,
    uniform_env,
)

STRATUM_SEED_STRIDE = 100_000  # block b of stratum k: seed + STRATUM_SEED_STRIDE * k + b


def block_seed(seed: int, stratum: int, block: int) -> int:
    """The one seed table: stratum ``k``'s block ``b`` (env reset noise, obstacle slots and bumps)."""
    return seed + STRATUM_SEED_STRIDE * stratum + block


def flat_split(space) -> dict[str, Any]:
    """The flat candidates with ``P(. | flat)``, the obstacles with ``P(. | not flat)``, and ``p = P(not flat)``.

    Raises:
        SystemExit: when the space has no 0 m level (the height coordinate 0 on a symmetric range).
    """
    import torch

    flat = space.candidates[:, 3].abs() < 1e-6
    if not bool(flat.any()):
        raise SystemExit("the perturbation group has no 0 m height level: give height_levels an odd count over a "
                         "symmetric height_range (perturbation=flat_obstacles)")
    natural = space.natural_probs().double()
    p_obstacle = float(natural[~flat].sum())
    obstacles, flats = torch.nonzero(~flat).reshape(-1), torch.nonzero(flat).reshape(-1)
    return {"flats": flats, "flat_probs": (natural[flats] / (1.0 - p_obstacle)).numpy(),
            "obstacles": obstacles, "obstacle_probs": (natural[obstacles] / p_obstacle).numpy(),
            "p_obstacle": p_obstacle}


def draw_schedule(rng, split: dict[str, Any], horizon: int, obstacles: int) -> list[int]:
    """One episode's candidate per draw step: ``obstacles`` of ``P(. | not flat)`` at a uniform subset of
    the steps, ``P(. | flat)`` at the others."""
    bumps = split["flats"][rng.choice(len(split["flats"]), size=horizon, p=split["flat_probs"])]
    slots = rng.choice(horizon, size=obstacles, replace=False)  # a uniform k-subset of the H draws
    bumps[slots] = split["obstacles"][rng.choice(len(split["obstacles"]), size=obstacles, p=split["obstacle_probs"])]
    return bumps.tolist()


class ScheduledBumpPolicy:
    """The actor, then the step's bump set to the schedule's (``schedule[draw_step]``, a candidate index)."""

    def __init__(self, actor, candidates, schedule: list[int]) -> None:
        self.actor, self.candidates, self.schedule = actor, candidates, schedule

    def __call__(self, tensordict):
        from torchrl_crit.core import keys

        tensordict = self.actor(tensordict)
        index = self.schedule[int(tensordict[keys.DRAW_STEP].reshape(-1)[0])]
        tensordict.set(keys.PERTURBATION, self.candidates[index].reshape(tensordict[keys.PERTURBATION].shape))
        return tensordict


def run_block(settings: dict[str, Any], stratum: int, block: int, seed: int, episodes: int) -> dict[str, Any]:
    """``episodes`` episodes of the baseline with exactly ``stratum`` obstacles each (seed ``seed``)."""
    import numpy as np
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    domain, actor = make_domain_and_baseline(settings)
    split = flat_split(domain.space)
    horizon = domain.env_config.max_steps
    env = uniform_env(domain, seed)  # P's draws, each step's replaced by the schedule's
    rng = np.random.default_rng(seed)
    failures = steps = 0
    start = time.perf_counter()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            policy = ScheduledBumpPolicy(actor, domain.space.candidates, draw_schedule(rng, split, horizon, stratum))
            data = env.rollout(horizon, policy, break_when_any_done=True)
            failures += int(data["next", "terminated"][-1].item())
            steps += data.numel()
    env.close()
    return {"stratum": stratum, "block": block, "seed": seed, "episodes": episodes, "failures": failures,
            "steps": steps, "seconds": time.perf_counter() - start}


def stratum_probs(horizon: int, p_obstacle: float, strata: list[int]) -> dict[int, float]:
    """``Binom(k; H, p)`` for each stratum ``k``."""
    from scipy import stats

    return {k: float(stats.binom.pmf(k, horizon, p_obstacle)) for k in strata}


def summarise(blocks: list[dict[str, Any]], horizon: int, p_obstacle: float, predict: list[float]) -> dict[str, Any]:
    """Per-stratum counts, the stratified estimate at ``p`` and at each ``predict`` probability."""
    from torchrl_crit.core.estimate import failure_rate, stratified_failure_rate

    strata = sorted({b["stratum"] for b in blocks})
    counts = {k: [sum(b[f] for b in blocks if b["stratum"] == k) for f in ("episodes", "failures")] for k in strata}
    per_stratum = {}
    for k, (episodes, failures) in counts.items():
        est = failure_rate([1] * failures + [0] * (episodes - failures))
        per_stratum[str(k)] = {"episodes": episodes, "failures": failures, "h": est.rate, "low": est.low,
                               "high": est.high}

    def at(p: float) -> dict[str, Any]:
        probs = stratum_probs(horizon, p, strata)
        tail_prob = max(0.0, 1.0 - sum(probs.values()))  # the strata not run
        est = stratified_failure_rate([counts[k][1] for k in strata], [counts[k][0] for k in strata],
                                      [probs[k] for k in strata], tail_prob=tail_prob)
        return {"p_obstacle": p, "stratum_probs": {str(k): v for k, v in probs.items()},
                "tail_prob": tail_prob, **est.as_dict(),
                "rel_half_width": (est.high - est.low) / 2 / est.rate if est.rate > 0 else None}

    seconds = sum(b["seconds"] for b in blocks)
    reference = at(p_obstacle)
    # top level as go2_reference.py's (torchrl_crit.config.reference reads episodes, rate, low, high)
    return {"episodes": reference["n"], "failures": reference["n_failures"], "rate": reference["rate"],
            "low": reference["low"], "high": reference["high"], "rel_half_width": reference["rel_half_width"],
            "method": reference["method"], "strata": per_stratum, "reference": reference,
            "predicted": [at(p) for p in predict], "worker_seconds": seconds, "steps": sum(b["steps"] for b in blocks)}


def parse_strata(items: list[str]) -> dict[int, int]:
    out = {}
    for item in items:
        k, _, n = item.partition("=")
        try:
            out[int(k)] = int(n)
        except ValueError:
            raise SystemExit(f"--strata takes K=EPISODES (obstacles per episode = episodes to run), got {item!r}") from None
        if out[int(k)] < 1 or int(k) < 0:
            raise SystemExit(f"--strata {item}: K must be >= 0 and EPISODES >= 1")
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--perturbation", default="flat_obstacles", help="perturbation group of recipes/go2")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--strata", nargs="+", default=["0=8000", "1=2000", "2=400", "3=100"], metavar="K=N")
    parser.add_argument("--block", type=int, default=200, help="episodes per block (one seed each)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--predict", type=float, nargs="*", default=[],
                        help="obstacle probabilities per step at which to give the rate too (same obstacle mix)")
    parser.add_argument("--out", type=Path, default=None,
                        help="default: recipes/go2/reference/go2_<perturbation>.json")
    parser.add_argument("--fresh", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.block < 1 or args.workers < 1:
        raise SystemExit("--block and --workers must be >= 1")
    from torchrl_crit.core.blocks import run_blocks
    from torchrl_crit.core.io import atomic_write_json

    strata = parse_strata(args.strata)
    settings = recipe_settings(args.perturbation, args.set)
    domain = make_go2_domain(settings)
    split = flat_split(domain.space)
    horizon = domain.env_config.max_steps
    if max(strata) > horizon:
        raise SystemExit(f"--strata: at most {horizon} obstacles fit an episode of {horizon} draws")
    args.out = args.out or ROOT / "recipes" / "go2" / "reference" / f"go2_{args.perturbation}.json"
    baseline = RECIPE / settings["env"]["baseline"]
    identity = {"perturbation_group": args.perturbation, "settings": settings, "seed": args.seed,
                "block": args.block, "baseline_sha256": hashlib.sha256(baseline.read_bytes()).hexdigest()}
    blocks = resumed_blocks(args.out, identity, args.fresh)
    done = {(b["stratum"], b["block"]) for b in blocks}
    todo = [(k, b, min(args.block, n - b * args.block)) for k, n in strata.items()
            for b in range(-(-n // args.block)) if (k, b) not in done]
    args.out.parent.mkdir(parents=True, exist_ok=True)

    def write() -> dict[str, Any]:
        record = {"what": "stratified Monte Carlo failure rate of recipes/go2's baseline (deterministic) under P, "
                          "strata = number of obstacles (non-flat bumps) among the episode's draws",
                  "identity": identity, "horizon": horizon, "p_obstacle": split["p_obstacle"],
                  "seeds": f"stratum k's block b uses seed {args.seed} + {STRATUM_SEED_STRIDE} k + b",
                  "command": "studies/go2_reference/go2_stratified_reference.py " + " ".join(argv or sys.argv[1:]),
                  "code_version": code_version(), "python": sys.version.split()[0],
                  "blocks": sorted(blocks, key=lambda x: (x["stratum"], x["block"])),
                  **(summarise(blocks, horizon, split["p_obstacle"], args.predict) if blocks else {})}
        atomic_write_json(args.out, record)
        return record

    start = time.perf_counter()
    bar = tqdm(total=sum(n for *_, n in todo), desc="Go2 stratified reference", disable=args.no_progress)

    def keep(block: dict[str, Any]) -> None:  # every finished block is on disk before the next one is awaited
        blocks.append(block)
        ref = write()["reference"]
        bar.update(block["episodes"])
        bar.set_postfix(rate=f"{ref['rate']:.3g}", ci=f"[{ref['low']:.3g}, {ref['high']:.3g}]")

    # the costly obstacle strata first: a stopped run has the strata that carry the rate
    run_blocks(run_block, [(settings, k, b, block_seed(args.seed, k, b), n)
                           for k, b, n in sorted(todo, key=lambda t: -t[0])], workers=args.workers,
               on_result=keep, resume_hint=f"the same command resumes from {args.out}")
    bar.close()
    record = write() if blocks else {}
    if record:
        ref = record["reference"]
        print(json.dumps({k: ref[k] for k in ("rate", "low", "high", "rel_half_width", "n")}),
              json.dumps(record["strata"]), f"wall {time.perf_counter() - start:.0f} s for {len(todo)} new blocks")
    return record


if __name__ == "__main__":
    main()
