"""Finetuning settings on a finished loop run's saved rollouts, each judged by the domain's exact Monte Carlo.

    python studies/evolve_effect/finetune_variants.py --run RUN_DIR [--arm guided] [--round 1] --out variants.jsonl \\
        [--tag NAME] [--finetune-seed N] [dotted overrides: loss.* / optim.* / perturbation.proposal.* ...]

A ``crit-evolve`` run keeps every round's rollouts; round ``r`` of an arm finetunes its starting
policy on rounds ``0..r`` merged (``Evolve.merged_rollouts``). This script repeats that one step
with other ``loss`` / ``optim`` settings (Hydra override syntax, e.g. ``optim.critic_warmup=5000``)
on the same data and seeds (``finetune`` seed from the run's seed table), so that a setting is
compared with the loop's own result on common random numbers: the new policy's failures over the
run's ``eval.exact_episodes`` shared evaluation episodes (the domain's ``exact_outcomes``, the seed
of the run's ``eval_exact`` unit) are paired with the baseline's saved ones (F->S / S->F, McNemar).
With no override it reproduces the run's own round-``r`` policy (checked on the pendulum to the digit).
Round ``r > 1`` starts from the run's saved round ``r - 1`` policy, as the loop does. A
``perturbation.proposal.*`` override (e.g. ``perturbation.proposal.deviation_steps=40``) re-collects
the guided round-1 episodes first, with the loop's own collection and seed, in a scratch copy of the
run's round 0 (the run's rollouts, checkpoints and metrics are never written to; its logger may add files).
Needs a domain with ``exact_outcomes`` (the pendulum). One json line per call is appended to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a finished (or partly finished) crit-evolve run dir")
    parser.add_argument("--arm", choices=("guided", "control"), default="guided")
    parser.add_argument("--round", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True, help="json lines, appended")
    parser.add_argument("--tag", default="", help="a name for this setting in the output")
    parser.add_argument("--finetune-seed", type=int, default=None,
                        help="seed of the finetuning (default: the run's own, from its seed table)")
    parser.add_argument("overrides", nargs="*", help="dotted overrides of the run's config (loss.*, optim.*, perturbation.proposal.*)")
    args = parser.parse_args()
    import shutil
    import tempfile

    from hydra.core.override_parser.overrides_parser import OverridesParser
    from omegaconf import OmegaConf

    from torchrl_crit.config.schema import validate_recipe_config
    from torchrl_crit.core.estimate import failure_rate, paired_outcomes
    from torchrl_crit.evolve import rounds
    from torchrl_crit.evolve.finetune import finetune
    from torchrl_crit.evolve.loop import Evolve
    from torchrl_crit.evolve.rundir import RunDir

    if args.round < 1:
        parser.error(f"--round must be >= 1 (round 0 is the baseline), got {args.round}")
    if not (args.run / "config.yaml").exists():
        parser.error(f"{args.run} has no config.yaml: pass a crit-evolve run directory")
    cfg = OmegaConf.load(args.run / "config.yaml")
    recollect = False
    for override in OverridesParser.create().parse_overrides(args.overrides):
        key = override.key_or_group.lstrip("+")
        if not key.startswith(("loss.", "optim.", "perturbation.proposal.")):
            parser.error(f"{override.input_line!r}: only loss.*, optim.* (the finetuning step) and "
                         f"perturbation.proposal.* (round 1's guided collection) can change")
        recollect = recollect or key.startswith("perturbation.proposal.")
        OmegaConf.update(cfg, key, override.value(), merge=True)
    if recollect and (args.round, args.arm) != (1, "guided"):
        parser.error("perturbation.proposal.* re-collects the guided round-1 episodes: use --round 1 --arm guided")
    recipe_dir = Evolve.saved_recipe_dir(args.run)
    validate_recipe_config(cfg, recipe_dir)
    if int(cfg.eval.get("exact_episodes", 0)) <= 0:
        parser.error("the run has no exact evaluation (eval.exact_episodes): use a pendulum run")
    run = RunDir(args.run)
    start_name = "baseline" if args.round == 1 else f"{args.arm}_r{args.round - 1}"
    collected = None
    with tempfile.TemporaryDirectory() as scratch:
        run_dir = args.run
        if recollect:  # a scratch copy holding round 0 only; the run itself is not touched
            run_dir = Path(scratch) / "run"
            for rel in ("recipe.json", "checkpoints/criticality_r0.pt", "rollouts/round0"):
                (run_dir / rel).parent.mkdir(parents=True, exist_ok=True)
                (shutil.copytree if (args.run / rel).is_dir() else shutil.copyfile)(args.run / rel, run_dir / rel)
            OmegaConf.save(cfg, run_dir / "config.yaml")
        loop = Evolve(cfg, run_dir, recipe_dir=recipe_dir, progress=False)  # adds only its logger's files
        if recollect:  # the loop's own guided round-1 collection under the new proposal
            collected = rounds.collect(loop.context, "guided", 1, "baseline", "r0")
        data, episode_id = loop.merged_rollouts(args.arm, args.round)
        finetune_seed = loop.context.seed("finetune", args.round) if args.finetune_seed is None else args.finetune_seed
        started = time.perf_counter()
        actor, info = finetune(loop.policy(start_name), data,
                               episode_id=episode_id, domain=loop.domain, loss=cfg.loss, optim=cfg.optim,
                               value_hidden=tuple(cfg.env.actor_hidden), seed=finetune_seed,
                               scratch_dir=Path(scratch) / "buffer", progress=True, tag=args.tag or "finetune")
        finetune_seconds = time.perf_counter() - started
    failed = loop.domain.exact_outcomes(actor, int(cfg.eval.exact_episodes), seed=loop.context.seed("eval_exact"))
    base = run.load_tensors("baseline_eval_exact")["failed"]
    own = run.load_tensors(f"{args.arm}_r{args.round}_eval_exact")["failed"] \
        if run.is_done(f"{args.arm}_r{args.round}_eval") else None
    last = info["history"][-1] if info.get("history") else {}
    record = {"run": str(args.run), "arm": args.arm, "round": args.round, "tag": args.tag,
              "overrides": args.overrides, "finetune_seed": finetune_seed, "collected": collected, "exact": failure_rate(failed).as_dict(),
              "baseline_exact": failure_rate(base).as_dict(),
              "reduction_vs_baseline": 1.0 - failed.float().mean().item() / max(base.float().mean().item(), 1e-12),
              "paired_vs_baseline": paired_outcomes(base, failed).as_dict(),
              "paired_vs_run_policy": None if own is None else paired_outcomes(own, failed).as_dict(),
              "final_deviation": last.get("deviation"), "finetune_seconds": finetune_seconds}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "a") as handle:  # one line per call, appended whole
        handle.write(json.dumps(record) + "\n")
    pair = record["paired_vs_baseline"]
    print(f"{args.tag or args.overrides}: exact {record['exact']['rate']:.3e} vs baseline "
          f"{record['baseline_exact']['rate']:.3e} ({100 * record['reduction_vs_baseline']:.0f}% fewer), "
          f"F->S {pair['fail_to_success']} / S->F {pair['success_to_fail']}, p {pair['p_value']:.2g}")


if __name__ == "__main__":
    main()
