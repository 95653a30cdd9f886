r"""``crit-eval``: a policy's failure rate by importance sampling, to a relative CI half-width.

The recipe gives the domain (its ``env`` / ``perturbation`` / ``criticality`` groups) and the
evaluator's settings (its ``evaluation`` group: target half-width, proposal, fit budget). The
policy is the recipe's baseline or a checkpoint; the value criticality ``V(s, a)`` is a
checkpoint or a fresh fit (stressed proxy + guided refits, whose episodes count in the total).
Episodes run in batches until the CI's relative half-width is reached; the result is JSON.

Examples:
    crit-eval --recipe pendulum                                    # the PD baseline, a fresh V fit
    crit-eval --recipe pendulum env.push_scale=16.009 --out r.json # mu ~ 1e-4
    crit-eval --recipe pendulum --policy runs/pendulum/checkpoints/policy_guided_r2.pt \
        --criticality v.pt                                         # a finetuned policy, a saved V
    crit-eval --recipe pendulum --mc                               # plain Monte Carlo, same path
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["main"]


def _policy(domain: Any, cfg: Any, recipe_dir: Path, path: Path | None) -> Any:
    """The actor of ``path`` (a run's ``policy_*.pt`` or a recipe's ``{"actor": ...}``), else the baseline."""
    from torchrl_crit.config.actors import load_actor

    try:
        return load_actor(domain, cfg.env, path or recipe_dir / cfg.env.baseline)
    except ValueError as err:
        raise SystemExit(f"crit-eval: {err}") from None


def _checkpoint(path: Path, what: str) -> dict[str, Any]:
    """The dict a checkpoint file holds (:func:`~torchrl_crit.config.actors.read_checkpoint`).

    Raises:
        SystemExit: the file is missing, is not a torch checkpoint, or holds no dict (saying what it holds).
    """
    from torchrl_crit.config.actors import read_checkpoint

    try:
        return read_checkpoint(path, what)
    except ValueError as err:
        raise SystemExit(f"crit-eval: {err}") from None


def _shown(path: Path) -> str:
    """``path`` relative to the working directory where it lies below it (results do not name this machine)."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def run(argv: list[str] | None = None) -> dict[str, Any]:
    """``crit-eval``'s work: parse ``argv``, estimate, write ``--out``, print one summary line; the result dict.

    Raises:
        SystemExit: bad input (status 2, with what was wrong and how to fix it).
    """
    parser = argparse.ArgumentParser(prog="crit-eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default="pendulum", help="recipe folder or shipped name (crit-evolve --list)")
    parser.add_argument("--policy", type=Path, default=None, help="actor checkpoint (default: the recipe's baseline)")
    parser.add_argument("--criticality", type=Path, default=None,
                        help="value criticality checkpoint (torchrl_crit save_criticality); default: fit one")
    parser.add_argument("--save-criticality", type=Path, default=None, help="write the freshly fitted V here")
    parser.add_argument("--mc", action="store_true", help="plain Monte Carlo (no criticality) on the same path")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="result JSON (written atomically)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. env.push_scale=16.0 evaluation.batch=200")
    args = parser.parse_args(argv)
    if args.mc and args.criticality is not None:
        parser.error("--mc evaluates without a criticality model: drop --criticality")
    from torchrl_crit.core.io import unwritable_reason

    for flag, path in (("--out", args.out), ("--save-criticality", args.save_criticality)):
        reason = unwritable_reason(path) if path is not None else None
        if reason:  # before the work, not after it
            parser.error(f"{flag} {path}: {reason}")
    payload = None
    if args.criticality is not None:  # the right kind of file, before the recipe and domain are built
        payload = _checkpoint(args.criticality, "criticality")
        if not {"config", "state_dict"} <= payload.keys():
            raise SystemExit(f"crit-eval: {args.criticality} is not a criticality checkpoint (torchrl_crit's "
                             f"save_criticality writes 'config' and 'state_dict'); it holds {sorted(payload)[:6]}")

    import torch
    from hydra import compose, initialize_config_dir
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_crit.config.groups import make_evaluation_proposal, make_value_fit_config
    from torchrl_crit.config.recipes import recipe_path
    from torchrl_crit.config.registry import make_domain
    from torchrl_crit.config.schema import RecipeConfigError, validate_recipe_config
    from torchrl_crit.core.fit import criticality_from_checkpoint, save_criticality
    from torchrl_crit.core.io import atomic_write_json
    from torchrl_crit.evaluate.evaluator import evaluate_failure_rate
    from torchrl_crit.evaluate.value_fit import fit_value_criticality

    recipe_dir = recipe_path(args.recipe, prog="crit-eval")
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=str(recipe_dir), version_base=None):
            cfg = compose(config_name="config", overrides=args.overrides)
    except (HydraException, OmegaConfBaseException) as err:
        raise SystemExit(f"crit-eval: the overrides {args.overrides} do not compose with recipe {recipe_dir.name}: "
                         f"{str(err).splitlines()[0]} (a group is chosen with group=option, a new key added with "
                         "+group.key=value)") from None
    if "evaluation" not in cfg:
        raise SystemExit(f"crit-eval: recipe {recipe_dir.name} has no evaluation group (see recipes/pendulum)")
    try:  # every group's schema (evaluation's included) before an env is made
        validate_recipe_config(cfg, recipe_dir)
    except RecipeConfigError as err:
        raise SystemExit(f"crit-eval: {err}") from err
    evaluation = cfg.evaluation
    try:
        proposal, fit_config = make_evaluation_proposal(evaluation), make_value_fit_config(evaluation)
    except ValueError as err:
        raise SystemExit(f"crit-eval: {err}") from err
    torch.manual_seed(args.seed)
    domain = make_domain(cfg.env, cfg.perturbation, cfg.criticality)
    policy = _policy(domain, cfg, recipe_dir, args.policy)
    batch = int(evaluation.batch)

    def make_env(seed: int) -> Any:
        return domain.make_batched_env(seed, batch)

    common = {"in_keys": domain.crit_state_keys, "space": domain.space, "progress": not args.no_progress}
    fit_info: dict[str, Any] = {"episodes": 0}
    start = time.perf_counter()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        criticality = None
        if args.criticality is not None:
            try:
                criticality = criticality_from_checkpoint(payload)[0]  # the file read once, above
            except (RuntimeError, KeyError, TypeError, ValueError) as err:
                raise SystemExit(f"crit-eval: the criticality in {args.criticality} cannot be built: "
                                 f"{str(err).splitlines()[0][:300]}") from None
            fit_info["checkpoint"] = str(args.criticality)
        elif not args.mc:
            with torch.enable_grad():
                hidden = evaluation.get("hidden")  # the value model's widths (None: the domain's preset)
                model = domain.make_criticality_model(tuple(hidden) if hidden else None)
                try:
                    fitted = fit_value_criticality(make_env, policy, model,
                                                   fit_config, seed=args.seed + 1, **common)
                except ValueError as err:  # e.g. a proxy round without a failure: say what to change
                    raise SystemExit(f"crit-eval: fitting the value criticality failed: {err} "
                                     "(settings: the recipe's evaluation.fit group)") from err
            criticality = fitted.model
            fit_info = {"episodes": fitted.episodes, "rounds": fitted.rounds, "wall_s": time.perf_counter() - start}
            if args.save_criticality is not None:
                save_criticality(criticality, args.save_criticality)
        result = evaluate_failure_rate(
            make_env, policy, criticality, proposal, rel_half_width=float(evaluation.rel_half_width),
            confidence=float(evaluation.confidence), min_failures=int(evaluation.min_failures),
            max_episodes=int(evaluation.max_episodes), min_episodes=int(evaluation.get("min_episodes", 0)),
            seed=args.seed + 1000, **common)
    out = {"recipe": _shown(recipe_dir), "overrides": list(args.overrides),
           "policy": _shown(args.policy or recipe_dir / cfg.env.baseline), "method": "mc" if args.mc else "is",
           **result.as_dict(), "fit": fit_info, "total_episodes": result.episodes + fit_info["episodes"],
           "wall_s": time.perf_counter() - start}
    out.pop("batches", None)
    if args.out is not None:
        atomic_write_json(args.out, out)
    est = result.estimate
    print(f"failure rate {est.rate:.4g} [{est.low:.4g}, {est.high:.4g}] ({est.confidence:.0%} CI) from "
          f"{result.episodes} episodes + {fit_info['episodes']} fitting; {result.failures} failures, "
          f"ESS {result.ess:.1f}, stopped by {result.stopped_by}")
    if est.mean_weight_off_one():
        print(f"warning: the IS weights average {est.mean_weight:.3g} +- {est.mean_weight_std_error:.2g} "
              f"(z {est.mean_weight_z:.1f}), not 1: the episodes have not reached part of P's mass, so the estimate "
              "and its CI are not to be trusted; use a proposal with bounded weights (evaluation=one_deviation) or "
              "--mc", file=sys.stderr)
    if args.out is None:
        print("(--out FILE writes the full result: CI, weights' checks, the fit's rounds, timings)")
    return out


def main(argv: list[str] | None = None) -> int:
    """Console entry point: exit status 0 after a run, 2 on bad input (the result goes to ``--out``)."""
    from torchrl_crit.core.console import exit_status

    try:
        run(argv)
    except SystemExit as stop:
        return exit_status(stop)
    except KeyboardInterrupt:  # --out is written only at the end (atomically): nothing half-written
        print("crit-eval: interrupted; nothing written", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
