"""Monte Carlo reference of the Go2 recipe's baseline: resumable, seeded, one worker process per core.

Runs the shipped baseline (deterministic) under bumps drawn from ``P`` (uniform over the 10^4 grid)
in blocks of episodes; block ``b`` uses seed ``seed + b`` for the env (reset noise) and the draws,
so any block can be rerun alone. After every finished block the output JSON is rewritten
atomically (temp file, then rename) with all blocks so far, so an interrupted run resumes where it
stopped (``--resume``, the default when the file exists with the same settings). The summary holds
episodes, failures, the rate with its Clopper-Pearson CI and relative half-width, the seeds, the
settings (the perturbation group, env overrides, every resolved ``Go2TerrainConfig`` field, the
baseline's sha256) and the code version; the default output is ``recipes/go2/reference/go2_<group>.json``.

Usage:
    python studies/go2_reference/go2_reference.py [--perturbation tail] [--episodes 32000] [--block 500]
        [--workers 2] [--seed 0] [--out recipes/go2/reference/go2_tail.json] [--fresh]
    python studies/go2_reference/go2_reference.py --perturbation bump_grid --set height_range=[-0.04,0.04] \
        --episodes 2000 --out /tmp/scan.json        # a scan point while choosing the regime
    python studies/go2_reference/go2_reference.py --proxy-linear-tilt -5 0 5 0 --proxy-abs-tilt 0 0 0 5 \
        --episodes 600 --block 300 --out /tmp/proxy.json   # failures under a stressed proxy P' (crit-eval's
                                                           # evaluation.fit.proxy_*_tilt), not under P
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "go2"


def recipe_settings(perturbation: str, overrides: list[str], env_overrides: list[str] = ()) -> dict[str, Any]:
    """The env, perturbation and criticality groups of the go2 recipe with ``key=value`` overrides
    applied to the perturbation group and ``env_overrides`` to the env's terrain settings (fields of
    ``Go2TerrainConfig``; YAML values), as plain dicts."""
    import yaml
    from omegaconf import OmegaConf

    from torchrl_crit.domains.go2.terrain import Go2TerrainConfig

    pert = OmegaConf.load(RECIPE / "perturbation" / f"{perturbation}.yaml")
    for item in overrides:
        key, _, value = item.partition("=")
        if not value:
            raise SystemExit(f"--set takes key=value (a perturbation setting), got {item!r}")
        if key not in pert:
            raise SystemExit(f"--set {key}: the perturbation group {perturbation!r} has no such setting "
                             f"(it has {sorted(pert)})")
        OmegaConf.update(pert, key, yaml.safe_load(value))
    env = OmegaConf.load(RECIPE / "env" / "go2_quick.yaml")
    fields = {f.name for f in dataclasses.fields(Go2TerrainConfig)}
    for item in env_overrides:
        key, _, value = item.partition("=")
        if not value or key not in fields:
            raise SystemExit(f"--env-set takes key=value with a Go2TerrainConfig field as key, got {item!r} "
                             f"(fields: {sorted(fields)})")
        OmegaConf.update(env, f"terrain.{key}", yaml.safe_load(value))
    return {
        "env": OmegaConf.to_container(env),
        "perturbation": OmegaConf.to_container(pert),
        "criticality": OmegaConf.to_container(OmegaConf.load(RECIPE / "criticality" / "go2.yaml")),
    }


def make_go2_domain(settings: dict[str, Any]):
    """The Go2 domain for ``settings`` (``env`` / ``perturbation`` / ``criticality`` groups)."""
    from omegaconf import OmegaConf

    from torchrl_crit.config.registry import make_domain

    return make_domain(*(OmegaConf.create(settings[k]) for k in ("env", "perturbation", "criticality")))


def make_domain_and_baseline(settings: dict[str, Any]):
    """The Go2 domain and the shipped baseline actor for ``settings``."""
    import torch

    domain = make_go2_domain(settings)
    actor = domain.make_actor(tuple(settings["env"]["actor_hidden"]))
    actor.load_state_dict(torch.load(RECIPE / settings["env"]["baseline"], weights_only=True)["actor"])
    return domain, actor.eval()


def uniform_env(domain, seed: int, space=None):
    """One env of ``domain`` whose bumps are drawn from ``space``'s ``P`` (default the domain's), unscored."""
    from torchrl.envs import TransformedEnv

    from torchrl_crit.envs.transforms import CriticalPerturbation

    return TransformedEnv(domain.make_base_env(seed), CriticalPerturbation(
        domain.space if space is None else space, None, mode="uniform", seed=seed, in_keys=list(domain.crit_state_keys)))


def run_block(settings: dict[str, Any], block: int, seed: int, episodes: int,
              proxy: dict[str, Any] | None = None) -> dict[str, Any]:
    """``episodes`` Monte Carlo episodes of the baseline with seed ``seed`` (one env, first episodes).

    ``proxy`` (``{"linear_tilt": [...], "abs_tilt": [...]}``) draws from the stressed ``P'`` of
    :func:`torchrl_crit.evaluate.fit_value_criticality`'s proxy round instead of ``P``.
    """
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    domain, actor = make_domain_and_baseline(settings)
    space = domain.space
    if proxy:
        from torchrl_crit.evaluate.value_fit import _stressed

        space = _stressed(space, 1.0, 0.0, proxy.get("linear_tilt"), proxy.get("abs_tilt"))
    env = uniform_env(domain, seed, space)
    max_steps = domain.env_config.max_steps
    failures = steps = 0
    start = time.perf_counter()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            data = env.rollout(max_steps, actor, break_when_any_done=True)  # one episode from a reset
            failures += int(data["next", "terminated"][-1].item())
            steps += data.numel()
    env.close()
    return {"block": block, "seed": seed, "episodes": episodes, "failures": failures, "steps": steps,
            "seconds": time.perf_counter() - start}


def code_version() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
        return rev.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def resumed_blocks(out: Path, identity: dict[str, Any], fresh: bool) -> list[dict[str, Any]]:
    """The blocks already in ``out`` (none with ``fresh`` or no file); a SystemExit if they were run with
    another ``identity`` (settings, seed, baseline)."""
    if not out.exists() or fresh:
        return []
    previous = json.loads(out.read_text())
    if previous.get("identity") != identity:
        raise SystemExit(f"{out} holds a reference with other settings (or another baseline): "
                         "pass --fresh to start over, or another --out")
    return previous["blocks"]


def summary(blocks: list[dict[str, Any]]) -> dict[str, Any]:
    import torch

    from torchrl_crit.core.estimate import failure_rate

    episodes = sum(b["episodes"] for b in blocks)
    failures = sum(b["failures"] for b in blocks)
    est = failure_rate(torch.tensor([1] * failures + [0] * (episodes - failures)))
    seconds = sum(b["seconds"] for b in blocks)
    return {"episodes": episodes, "failures": failures, "rate": est.rate, "low": est.low, "high": est.high,
            "rel_half_width": (est.high - est.low) / 2 / est.rate if est.rate > 0 else None,
            "worker_seconds": seconds, "episodes_per_worker_second": episodes / seconds if seconds else None,
            "steps": sum(b["steps"] for b in blocks)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--perturbation", default="tail", help="perturbation group of recipes/go2")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a perturbation setting (e.g. height_range=[-0.04,0.04])")
    parser.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE",
                        help="override an env (Go2TerrainConfig) setting (e.g. stuck_window=1)")
    parser.add_argument("--episodes", type=int, default=32_000)
    parser.add_argument("--block", type=int, default=500, help="episodes per block (one seed each)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (one per core)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="default: recipes/go2/reference/go2_<perturbation>.json")
    parser.add_argument("--fresh", action="store_true", help="discard the blocks already in --out")
    parser.add_argument("--proxy-linear-tilt", type=float, nargs=4, default=None, metavar="L",
                        help="draw from the stressed proxy P' ~ P e^{sum_d L_d a_d} (a scan, not the reference)")
    parser.add_argument("--proxy-abs-tilt", type=float, nargs=4, default=None, metavar="N",
                        help="... and e^{sum_d N_d |a_d|}")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args()
    if args.episodes < 1 or args.block < 1 or args.workers < 1:
        raise SystemExit("--episodes, --block and --workers must be >= 1")
    from torchrl_crit.core.blocks import run_blocks
    from torchrl_crit.core.io import atomic_write_json

    settings = recipe_settings(args.perturbation, args.set, args.env_set)
    reference = ROOT / "recipes" / "go2" / "reference" / f"go2_{args.perturbation}.json"
    args.out = args.out or reference
    baseline = RECIPE / settings["env"]["baseline"]
    # every env field as resolved (a changed Go2TerrainConfig default must not resume an old reference);
    # through JSON so that tuples compare equal to the lists read back
    env_config = json.loads(json.dumps(dataclasses.asdict(make_go2_domain(settings).env_config)))
    identity = {"perturbation_group": args.perturbation, "settings": settings, "env_config": env_config,
                "seed": args.seed, "block": args.block,
                "baseline_sha256": hashlib.sha256(baseline.read_bytes()).hexdigest()}
    proxy = {k: v for k, v in (("linear_tilt", args.proxy_linear_tilt), ("abs_tilt", args.proxy_abs_tilt)) if v}
    if proxy:
        if args.out.resolve().parent == reference.resolve().parent:
            raise SystemExit("--proxy-*-tilt draws from a stressed P', not P: give an --out outside recipes/go2/reference")
        identity["proxy"] = proxy
    blocks = resumed_blocks(args.out, identity, args.fresh)
    n_blocks = -(-args.episodes // args.block)
    todo = [b for b in range(n_blocks) if b not in {x["block"] for x in blocks}]
    args.out.parent.mkdir(parents=True, exist_ok=True)

    def write() -> dict[str, Any]:
        under = f"the stressed proxy P' ({proxy})" if proxy else "P"
        record = {"what": f"Monte Carlo failure rate of recipes/go2's baseline (deterministic) under {under}",
                  "identity": identity, "seeds": f"block b uses seed {args.seed} + b (env reset noise and draws)",
                  "code_version": code_version(), "python": sys.version.split()[0],
                  "blocks": sorted(blocks, key=lambda x: x["block"]), **(summary(blocks) if blocks else {})}
        atomic_write_json(args.out, record)
        return record

    start = time.perf_counter()
    bar = tqdm(total=n_blocks * args.block, initial=len(blocks) * args.block, desc="Go2 MC reference",
               disable=args.no_progress)

    def keep(block: dict[str, Any]) -> None:  # every finished block is on disk before the next one is awaited
        blocks.append(block)
        record = write()
        bar.update(args.block)
        bar.set_postfix(rate=f"{record['rate']:.3g}", ci=f"[{record['low']:.3g}, {record['high']:.3g}]")

    run_blocks(run_block, [(settings, b, args.seed + b, args.block, proxy) for b in todo], workers=args.workers,
               on_result=keep, resume_hint=f"the same command resumes from {args.out}")
    bar.close()
    record = write()
    print(json.dumps({k: record[k] for k in ("episodes", "failures", "rate", "low", "high", "rel_half_width")}),
          f"wall {time.perf_counter() - start:.0f} s for {len(todo)} new blocks")


if __name__ == "__main__":
    main()
