"""How often one bump of a given height fails the Go2 baseline: bumps from ``P``, one step overridden.

Each episode draws its bumps from the perturbation group's ``P`` (as the Monte Carlo reference) except
at one step, chosen uniformly among ``--slots``, where the bump's height is fixed (its forward,
lateral and radius coordinates uniform over the grid). The failure rate at height ``h`` minus the
rate under ``P`` alone (``--heights`` includes ``none``) is the hazard of one such bump: what a
proposal that places one bump per episode (``evaluation=one_deviation``) can make of it. Heights
are in metres and must lie in the group's ``height_range`` (widen it with ``--set``).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/go2_single_bump_hazard.py --perturbation tail \
        --heights none 0.1 -0.1 0.0778 -0.0778 0.0556 -0.0556 --episodes 400 \
        --out benchmarks/results/go2_tail_single_bump_hazard.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from go2_reference import code_version, make_domain_and_baseline, recipe_settings, uniform_env  # noqa: E402

from torchrl_crit.core import keys  # noqa: E402
from torchrl_crit.core.estimate import failure_rate  # noqa: E402
from torchrl_crit.core.io import atomic_write_json  # noqa: E402


class OneBumpPolicy:
    """The actor, and at the episode's slot the bump replaced by ``bump()`` (read by ``ApplyPerturbation``)."""

    def __init__(self, actor, bump, slot: int) -> None:
        self.actor, self.bump, self.slot = actor, bump, slot

    def __call__(self, tensordict):
        tensordict = self.actor(tensordict)
        if self.bump is not None and int(tensordict[keys.DRAW_STEP].reshape(-1)[0]) == self.slot:
            tensordict.set(keys.PERTURBATION, self.bump().reshape(tensordict[keys.PERTURBATION].shape))
        return tensordict


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--perturbation", default="tail")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--heights", nargs="+", default=["none", "0.1", "-0.1"], help="metres, or none (P only)")
    parser.add_argument("--episodes", type=int, default=400, help="per height")
    parser.add_argument("--slots", type=int, nargs=2, default=[6, 30], metavar=("FIRST", "END"),
                        help="the overridden step is uniform in [FIRST, END)")
    parser.add_argument("--seed", type=int, default=7000)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    from torchrl.envs.utils import ExplorationType, set_exploration_type

    torch.set_num_threads(1)
    settings = recipe_settings(args.perturbation, args.set)
    domain, actor = make_domain_and_baseline(settings)
    low, high = settings["perturbation"]["height_range"]
    grid = domain.space.candidates[:, :3].unique(dim=0)  # forward, lateral, radius levels (10^3)
    rng = np.random.default_rng(args.seed)
    out = {"command": "benchmarks/go2_single_bump_hazard.py " + " ".join(argv or sys.argv[1:]),
           "code_version": code_version(), "settings": settings, "slots": args.slots, "heights": {}}
    for offset, name in enumerate(args.heights):
        height = None if name == "none" else float(name)
        if height is not None and not low <= height <= high:
            raise SystemExit(f"height {height} m lies outside the group's height_range [{low}, {high}]: widen it "
                             f"with --set height_range=[...]")
        seed = args.seed + offset  # every height: its own reset noise and draws
        env = uniform_env(domain, seed)
        coordinate = None if height is None else 2.0 * (height - low) / (high - low) - 1.0  # metres -> [-1, 1]

        def bump(coordinate=coordinate):
            return torch.cat([grid[rng.integers(len(grid))], torch.tensor([coordinate], dtype=grid.dtype)])

        failed, start = [], time.perf_counter()
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for _ in tqdm(range(args.episodes), desc=f"height {name}"):
                policy = OneBumpPolicy(actor, None if height is None else bump, int(rng.integers(*args.slots)))
                data = env.rollout(domain.env_config.max_steps, policy, break_when_any_done=True)
                failed.append(int(data["next", "terminated"][-1].item()))
        env.close()
        est = failure_rate(torch.tensor(failed))
        out["heights"][name] = {"episodes": len(failed), "failures": int(sum(failed)), "rate": est.rate,
                                "low": est.low, "high": est.high, "seconds": time.perf_counter() - start}
        print(name, out["heights"][name], flush=True)
    atomic_write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
