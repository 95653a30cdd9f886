"""Anatomy of the Go2 baseline's failures under ``P``: how they end, and whether the bump explains them.

Importance sampling over bumps can only beat Monte Carlo by much where the bump decides the outcome
(an informative criticality): the zero-variance proposal ``q*(a | s) ~ P(a) V(s, a)`` is far from
``P`` only where ``V(s, .)`` varies across bumps. This benchmark runs the shipped baseline under
bumps drawn from ``P`` (uniform over the grid's levels, as the reference) and records for every
failing episode its failure kind (``Go2TerrainEnv`` ``info["failure"]``), its length and the grid
levels of the bumps of its last steps. Per dimension a chi-square test (``scipy.stats.chisquare``,
the 10 levels pooled into 5 bins) asks whether the bump of the failing step (and of the step before)
is distributed as under ``P``: a p-value far from 0 on every dimension means the bump at failure
looks like any bump at that lag. A bump can upset the gait several steps before the episode fails, so
a second test asks, per window of the last ``L`` steps, whether failing episodes had a large bump
(``|x_height| > 0.5``) in it more often than ``P`` gives (``scipy.stats.binomtest``).
``--replay-windows`` runs every failing episode again (same reset seed, same bump draws) under other
``stuck_window`` settings of the stuck rule and records how it ends there.

The gym env is stepped directly (the same ``Go2TerrainEnv``, ``add_bump`` before each step as
``ApplyPerturbation`` does) so the failure kind is at hand; block ``b`` uses seed ``seed + b``.
Writes a JSON summary (atomically) and a PNG of the failing-step bump levels against ``P``.

Usage:
    python benchmarks/go2_failure_anatomy.py [--perturbation rare] [--set KEY=VALUE] [--env-set KEY=VALUE] \\
        [--episodes 8000] [--block 500] [--workers 2] [--seed 1000] [--replay-windows W ...] \\
        [--out benchmarks/results/go2_<perturbation>_failure_anatomy.json]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from go2_reference import (  # noqa: E402
    ROOT,
    code_version,
    make_domain_and_baseline,
    make_go2_domain,
    recipe_settings,
)

DIMENSIONS = ("forward", "lateral", "radius", "height")
LAST_STEPS = 8  # bump levels kept per failing episode: the failing step and the seven before (a bump can
               # upset the gait for a few steps before the episode fails)


def grid_levels(points: int) -> Any:
    """The levels of one dimension of the Go2 bump grid, in float64 (``Go2Domain``'s ``PerturbationSpace.grid``
    holds the same points over ``[-1, 1]`` in float32)."""
    import numpy as np

    return np.linspace(-1.0, 1.0, points)


def level_marginals(space: Any) -> Any:
    """``[4, points]``: ``P``'s marginal over each dimension's levels (``P`` is a product over the grid's axes:
    uniform, or tilted along the height axis by ``height_tail``)."""
    import numpy as np

    shape = space.grid_shape
    natural = space.natural_probs().numpy().reshape(shape)
    return np.stack([natural.sum(axis=tuple(a for a in range(4) if a != d)) for d in range(4)])


def run_episode(env: Any, actor: Any, rng: Any, reset_seed: int, marginals: Any, uniform: bool) -> tuple[Any, ...]:
    """One episode of ``actor`` from ``env.reset(seed=reset_seed)`` with a bump drawn from ``P`` (``rng``) before
    every step; returns ``(outcome, grid levels drawn per step, last info)``."""
    import numpy as np
    import torch
    from tensordict import TensorDict

    points = marginals.shape[1]
    levels = grid_levels(points)
    obs, _ = env.reset(seed=reset_seed)
    drawn: list[list[int]] = []
    while True:
        # P is a product over the axes: one level per dimension from its marginal (uniform: as before)
        index = (rng.integers(points, size=4) if uniform
                 else np.array([rng.choice(points, p=marginals[d]) for d in range(4)]))
        drawn.append(index.tolist())
        env.add_bump(levels[index])
        action = actor(TensorDict({"observation": torch.as_tensor(obs["observation"])}))["action"]
        obs, _, terminated, truncated, info = env.step(action.numpy())
        if terminated or truncated:
            return info["failure"] or ("reached" if info["reached"] else "timeout"), drawn, info


def run_block(settings: dict[str, Any], block: int, seed: int, episodes: int,
              replay_windows: tuple[int, ...] = ()) -> dict[str, Any]:
    """``episodes`` episodes of the baseline under ``P``; the failing ones' kinds, lengths and last bump levels.

    ``replay_windows``: each failing episode is run again from the same reset seed and the same bump draws
    (the generator's state at its start) under each of these ``stuck_window`` settings; its outcome there
    is recorded as ``replays[window] = [outcome, steps]`` (the block's own stream is not disturbed).
    """
    import copy

    import numpy as np
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_crit.domains.go2_terrain import Go2TerrainEnv

    torch.set_num_threads(1)
    domain, actor = make_domain_and_baseline(settings)
    env = domain.make_gym_env()
    replay_envs = {w: Go2TerrainEnv(env.config, stuck_window=w) for w in replay_windows}
    marginals = level_marginals(domain.space)
    uniform = domain.space.natural is None
    rng = np.random.default_rng(seed)
    failures: list[dict[str, Any]] = []
    kinds: Counter[str] = Counter()
    start = time.perf_counter()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for episode in range(episodes):
            reset_seed = seed * 100_003 + episode
            state = copy.deepcopy(rng.bit_generator.state)
            outcome, drawn, info = run_episode(env, actor, rng, reset_seed, marginals, uniform)
            kinds[outcome] += 1
            if info["failure"]:
                failure = {"kind": outcome, "steps": len(drawn), "last_levels": drawn[-LAST_STEPS:]}
                if replay_envs:
                    failure["replays"] = {}
                    for window, replay_env in replay_envs.items():
                        replay_rng = np.random.default_rng()
                        replay_rng.bit_generator.state = state  # the same bump draws as the episode's
                        again, again_drawn, _ = run_episode(replay_env, actor, replay_rng, reset_seed, marginals,
                                                            uniform)
                        failure["replays"][str(window)] = [again, len(again_drawn)]
                failures.append(failure)
    env.close()
    return {"block": block, "seed": seed, "episodes": episodes, "outcomes": dict(kinds), "failures": failures,
            "seconds": time.perf_counter() - start}


def replay_summary(failures: list[dict[str, Any]], windows: tuple[int, ...]) -> dict[str, Any]:
    """Per replayed ``stuck_window``: how the failing episodes end when only the stuck rule's window changes."""
    out: dict[str, Any] = {}
    for window in windows:
        ends = Counter(f["replays"][str(window)][0] for f in failures)
        out[str(window)] = {"replayed": len(failures), "outcomes": dict(ends),
                            "still_fail": sum(n for k, n in ends.items() if k not in ("reached", "timeout"))}
    return out


def bump_tests(failures: list[dict[str, Any]], points: int, marginals: Any, bins: int = 5) -> dict[str, Any]:
    """Chi-square tests of the failing step's (``lag`` 0) and the previous steps' bump levels against ``P``
    (``marginals``: :func:`level_marginals`)."""
    import numpy as np
    from scipy.stats import chisquare

    binned = marginals.reshape(4, bins, points // bins).sum(-1)  # 10 levels -> 5 bins of 2

    out: dict[str, Any] = {}
    for lag in range(LAST_STEPS):
        rows = np.array([f["last_levels"][-1 - lag] for f in failures if len(f["last_levels"]) > lag])
        if len(rows) == 0:
            continue
        per_dim = {}
        for d, name in enumerate(DIMENSIONS):
            counts = np.bincount(rows[:, d] * bins // points, minlength=bins)  # 10 levels -> 5 bins of 2
            expected = binned[d] * counts.sum()
            per_dim[name] = {"counts": counts.tolist(), "expected": expected.tolist(),
                             "p_value": float(chisquare(counts, expected).pvalue),
                             "mean_level": float(grid_levels(points)[rows[:, d]].mean())}
        out[f"step_T-{lag}"] = {"failures": int(len(rows)), **per_dim}
    return out


def large_bump_tests(failures: list[dict[str, Any]], points: int, marginals: Any,
                     threshold: float = 0.5) -> dict[str, Any]:
    """Per window ``L`` (1..LAST_STEPS): how many failing episodes had a bump with ``|x_height| > threshold``
    among their last ``L`` steps, against ``P``'s probability ``1 - (1 - p_large)^L`` (bumps drawn
    independently per step; ``scipy.stats.binomtest``, one-sided: more often than under ``P``). A bump can
    upset the gait several steps before the episode fails, which per-lag tests dilute."""
    import numpy as np
    from scipy.stats import binomtest

    large = np.abs(grid_levels(points)) > threshold
    p_large = float(marginals[3][large].sum())  # P(a step's bump is large)
    out: dict[str, Any] = {"threshold": threshold, "p_large_per_step": p_large, "windows": {}}
    for window in range(1, LAST_STEPS + 1):
        rows = [f["last_levels"][-window:] for f in failures if len(f["last_levels"]) >= window]
        if not rows:
            continue
        hits = sum(bool(large[[step[3] for step in r]].any()) for r in rows)
        expected = 1.0 - (1.0 - p_large) ** window
        out["windows"][str(window)] = {"failures": len(rows), "with_large": int(hits), "expected_share": expected,
                                       "p_value": float(binomtest(hits, len(rows), expected,
                                                                  alternative="greater").pvalue)}
    return out


def plot(failures: list[dict[str, Any]], points: int, marginals: Any, path: Path, title: str) -> None:
    import matplotlib.pyplot as plt
    import numpy as np

    rows = np.array([f["last_levels"][-1] for f in failures])
    fig, axes = plt.subplots(1, 4, figsize=(12, 2.8), sharey=True)
    grid = grid_levels(points)
    for d, (ax, name) in enumerate(zip(axes, DIMENSIONS, strict=True)):
        counts = np.bincount(rows[:, d], minlength=points)
        ax.bar(grid, counts, width=1.6 / points, color="tab:red", alpha=0.7, label="failing step")
        ax.step(grid, marginals[d] * len(rows), where="mid", color="k", ls="--", lw=1, label="P")
        ax.set_xlabel(f"{name} level")
    axes[0].set_ylabel("failing episodes")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--perturbation", default="rare", help="perturbation group of recipes/go2")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a perturbation setting (e.g. height_range=[-0.05,0.05])")
    parser.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE",
                        help="override an env (Go2TerrainConfig) setting (e.g. stuck_window=1)")
    parser.add_argument("--replay-windows", type=int, nargs="*", default=[], metavar="W",
                        help="replay every failing episode (same reset seed and bumps) under these stuck windows")
    parser.add_argument("--episodes", type=int, default=8000)
    parser.add_argument("--block", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1000, help="block b uses seed + b (apart from the reference's)")
    parser.add_argument("--out", type=Path, default=None,
                        help="default: benchmarks/results/go2_<perturbation>_failure_anatomy.json")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    if args.episodes < 1 or args.block < 1 or args.workers < 1:
        raise SystemExit("--episodes, --block and --workers must be >= 1")
    from torchrl_crit.core.io import atomic_write_json

    settings = recipe_settings(args.perturbation, args.set, args.env_set)
    replay_windows = tuple(args.replay_windows)
    if any(w < 1 for w in replay_windows):
        raise SystemExit("--replay-windows must be >= 1 policy step each")
    args.out = args.out or ROOT / "benchmarks" / "results" / f"go2_{args.perturbation}_failure_anatomy.json"
    points = int(settings["perturbation"]["points_per_dim"])
    marginals = level_marginals(make_go2_domain(settings).space)  # the domain only: no baseline to load
    blocks: list[dict[str, Any]] = []
    n_blocks = -(-args.episodes // args.block)
    start = time.perf_counter()
    bar = tqdm(total=n_blocks * args.block, desc="Go2 failure anatomy", disable=args.no_progress)
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_block, settings, b, args.seed + b, args.block, replay_windows) for b in range(n_blocks)]
        for future in as_completed(futures):
            blocks.append(future.result())
            bar.update(args.block)
            bar.set_postfix(failures=sum(len(b["failures"]) for b in blocks))
    bar.close()
    blocks.sort(key=lambda b: b["block"])
    failures = [f for b in blocks for f in b["failures"]]
    outcomes: Counter[str] = Counter()
    for b in blocks:
        outcomes.update(b["outcomes"])
    episodes = sum(b["episodes"] for b in blocks)
    record = {"what": "failure kinds of recipes/go2's baseline under P, and chi-square tests of the bump at failure",
              "perturbation_group": args.perturbation, "settings": settings, "seed": args.seed, "block": args.block,
              "code_version": code_version(), "episodes": episodes, "failures": len(failures),
              "rate": len(failures) / episodes, "outcomes": dict(outcomes),
              "failure_kinds": dict(Counter(f["kind"] for f in failures)),
              "failure_steps": sorted(f["steps"] for f in failures),
              "bump_at_failure": bump_tests(failures, points, marginals) if failures else {},
              "large_bump_before_failure": large_bump_tests(failures, points, marginals) if failures else {},
              "replays": replay_summary(failures, replay_windows) if failures and replay_windows else {},
              "wall_s": time.perf_counter() - start, "blocks": blocks}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, record)
    if failures:
        plot(failures, points, marginals, args.out.with_suffix(".png"),
             f"Go2 ({args.perturbation}): bump levels of the failing step, {len(failures)} failures of {episodes}")
    print({k: record[k] for k in ("episodes", "failures", "rate", "failure_kinds")})
    for lag, tests in record["bump_at_failure"].items():
        print(lag, {name: round(tests[name]["p_value"], 3) for name in DIMENSIONS})


if __name__ == "__main__":
    main()
