"""The loop's IS evaluation of a recipe's baseline under several proposals, on the same seeds and criticality.

For each proposal (the ``perturbation`` group's per-step one, or it with ``eval.is_proposal``
settings replaced, e.g. one deviation per episode), ``--episodes`` guided episodes of the
recipe's baseline through :meth:`~torchrl_crit.evolve.loop.Evolve.episodes`, the path the loop's
``<policy>_eval`` units take, scored by a saved criticality model (a finished run's
``checkpoints/criticality_r0.pt``), then the IS failure rate with its bootstrap CI, the Kish ESS and
the mean weight with its standard error (``E_q[W] = 1`` under any valid proposal). Compare the
rates with a Monte Carlo estimate of the same baseline (the run's ``baseline_mc``, or
``studies/maniskill_baselines/maniskill_baselines.py``).

Usage: python studies/is_proposals/is_proposals.py --recipe maniskill --criticality RUN/checkpoints/criticality_r0.pt
       [--episodes 100] [--seed 4242] [--deviation-steps 150] [--out studies/is_proposals/results/is_proposals.json]
       [OVERRIDE ...]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from tqdm.auto import tqdm

from torchrl_crit.core.io import atomic_write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default="maniskill", help="a shipped recipe's name")
    parser.add_argument("--criticality", type=Path, required=True, help="a saved criticality model (save_criticality)")
    parser.add_argument("--episodes", type=int, default=100, help="guided episodes per proposal")
    parser.add_argument("--seed", type=int, default=4242, help="the episodes' seed, shared by the proposals")
    parser.add_argument("--deviation-steps", type=int, default=150,
                        help="H of the one-deviation proposal (the recipe's longest horizon)")
    parser.add_argument("--out", type=Path, default=None, help="JSON of the estimates (default: print only)")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of the recipe (e.g. env=stackcube)")
    args = parser.parse_args()
    if args.episodes < 2:
        parser.error(f"--episodes {args.episodes}: at least 2 (a CI needs a spread)")
    if not args.criticality.exists():
        parser.error(f"--criticality {args.criticality} does not exist: pass a finished run's "
                     "checkpoints/criticality_r0.pt")
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from torchrl_crit.config.recipes import recipe_path
    from torchrl_crit.config.schema import validate_recipe_config
    from torchrl_crit.core.estimate import failure_rate
    from torchrl_crit.core.fit import load_criticality
    from torchrl_crit.evolve.loop import Evolve

    recipe = recipe_path(args.recipe)
    proposals = {"per_step (perturbation.proposal)": {},
                 f"one_deviation (H={args.deviation_steps})": {"deviation_steps": args.deviation_steps,
                                                              "guard_threshold": None}}
    criticality = load_criticality(args.criticality)[0]  # scores every proposal's episodes
    rows = []
    with tempfile.TemporaryDirectory() as scratch:  # Evolve wants a run folder; nothing of it is kept
        for name, replaced in tqdm(proposals.items(), desc="proposals"):
            with initialize_config_dir(config_dir=str(recipe), version_base=None):
                cfg = compose(config_name="config", overrides=list(args.overrides))
            if replaced:
                OmegaConf.update(cfg, "eval.is_proposal", replaced, force_add=True)
            validate_recipe_config(cfg, recipe)
            evolve = Evolve(cfg, Path(scratch) / name.split()[0], recipe_dir=recipe, progress=True)
            start = time.perf_counter()
            records = evolve.episodes(evolve.baseline(), criticality, mode="guided", n=args.episodes, seed=args.seed,
                                      desc=name, proposal=evolve.is_proposal)
            est = failure_rate(records.failed, records.log_weight, seed=0)
            rows.append({"proposal": name, "settings": str(evolve.is_proposal), **est.as_dict(),
                         "mean_weight_z": est.mean_weight_z, "log_weight_range": [float(records.log_weight.min()),
                                                                                 float(records.log_weight.max())],
                         "wall_s": round(time.perf_counter() - start, 1)})
    print(f"| proposal | IS failure rate [95% CI] | failures / {args.episodes} | ESS | mean weight +- se (z) |")
    print("|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['proposal']} | {row['rate']:.1%} [{row['low']:.1%}, {row['high']:.1%}] | {row['n_failures']} | "
              f"{row['ess']:.1f} | {row['mean_weight']:.3f} +- {row['mean_weight_std_error']:.3f} "
              f"({row['mean_weight_z']:.1f}) |")
    if args.out is not None:
        atomic_write_json(args.out, {"recipe": args.recipe, "overrides": list(args.overrides),
                                     "criticality": str(args.criticality), "episodes": args.episodes,
                                     "seed": args.seed, "rows": rows})


if __name__ == "__main__":
    main()
