"""``crit-evolve``: run (or resume) the self-evolving loop of a recipe.

Examples:
    crit-evolve                                          # Go2, quick scale, run dir runs/go2
    crit-evolve --recipe gym_force                       # InvertedPendulum push forces, runs/gym_force
    crit-evolve --recipe go2 env=go2 perturbation=paper loop=paper eval=paper collector=ray --run-dir runs/paper
    crit-evolve --run-dir runs/go2 --resume              # continue after a crash or kill
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from torchrl_crit.config.recipes import recipe_path, recipes_help, recipes_root, shipped_recipes

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    """Console entry point: exit status 0 after a run, 2 on a user's error (the message, no traceback), 130 on Ctrl-C.

    Raises:
        SystemExit: with that status.
    """
    from torchrl_crit.core.console import exit_status

    try:
        _main(argv)
    except SystemExit as stop:
        raise SystemExit(exit_status(stop)) from None


def _main(argv: list[str] | None) -> None:
    parser = argparse.ArgumentParser(prog="crit-evolve", description=__doc__, epilog=recipes_help(),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default=None,
                        help="recipe folder or shipped recipe name (--list; default go2; --resume: the run's own)")
    parser.add_argument("--run-dir", type=Path, help="run directory (default runs/<recipe>)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    parser.add_argument("--no-progress", action="store_true",
                        help="no tqdm bars (for logs and CI); the run and its report are the same")
    parser.add_argument("--list", action="store_true", help="print the shipped recipes and exit")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. loop=paper eval.is_episodes=500")
    args = parser.parse_args(argv)
    if args.list:
        for name in shipped_recipes():
            print(f"{name}\t{recipes_root() / name}")
        return
    import yaml
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from torchrl_crit.evolve.loop import Evolve
    from torchrl_crit.evolve.rundir import CorruptRunState, RunDir, RunDirInUse

    if args.resume and args.run_dir is None:
        parser.error("--resume needs the --run-dir of the run to continue")
    if args.resume and not (args.run_dir / "config.yaml").exists():
        parser.error(f"--resume: no run in {args.run_dir}: start one with --recipe NAME --run-dir {args.run_dir}")
    if args.run_dir is not None and args.run_dir.exists() and not args.run_dir.is_dir():
        parser.error(f"--run-dir {args.run_dir} is a file, not a folder: name a folder (it is created)")
    if args.resume:
        try:
            recipe_dir = Evolve.saved_recipe_dir(args.run_dir)
        except FileNotFoundError as err:  # a run from before recipe.json: the recipe given now
            if args.recipe is None:
                parser.error(str(err))
            recipe_dir = recipe_path(args.recipe)
        except CorruptRunState as err:  # a damaged recipe.json, with the ways on
            parser.exit(2, f"crit-evolve: {err}\n")
        if args.recipe is not None and recipe_path(args.recipe).resolve() != recipe_dir.resolve():
            parser.error(f"--resume: {args.run_dir} was started from recipe {recipe_dir}, not {args.recipe}: "
                         "drop --recipe (a run continues with its own recipe)")
    else:
        recipe_dir = recipe_path(args.recipe or "go2")
    run_dir = args.run_dir or Path("runs") / recipe_dir.name
    saved = run_dir / "config.yaml"
    if args.resume:
        try:
            cfg = OmegaConf.load(saved)
            if not isinstance(cfg, DictConfig):
                raise TypeError(f"it holds a {type(cfg).__name__}, not a mapping of groups")
        except (OSError, ValueError, TypeError, yaml.YAMLError, OmegaConfBaseException) as err:
            parser.exit(2, f"crit-evolve: --resume: {saved} is not the run's config ({type(err).__name__}: "
                           f"{str(err).splitlines()[0] if str(err) else 'no detail'}); crit-evolve writes it whole "
                           "when the run starts. Restore it, or start a fresh --run-dir\n")
        if args.overrides:
            cfg = _resume_overrides(parser, cfg, args.overrides, run_dir)
    else:
        if (run_dir / "state.json").exists():
            parser.error(f"{run_dir} already holds a run: pass --resume to continue it, or a new --run-dir")
        try:
            with initialize_config_dir(config_dir=str(recipe_dir), version_base=None):
                cfg = compose(config_name="config", overrides=args.overrides)
        except (HydraException, OmegaConfBaseException) as err:
            parser.exit(2, f"crit-evolve: the overrides {args.overrides} do not compose with recipe "
                           f"{recipe_dir.name}: {str(err).splitlines()[0]} (crit-evolve --help lists its groups)\n")
    from torchrl_crit.config.schema import RecipeConfigError, validate_recipe_config

    try:
        validate_recipe_config(cfg, recipe_dir)
    except RecipeConfigError as err:  # before anything runs or is written
        parser.exit(2, f"crit-evolve: {err}\n")
    from torchrl_crit.evolve.round0 import OneClassRollouts
    try:
        with RunDir(run_dir).lock():  # one process per run dir: a second one stops here, naming the first
            if not args.resume and (run_dir / "state.json").exists():  # started meanwhile by another process
                parser.error(f"{run_dir} already holds a run: pass --resume to continue it, or a new --run-dir")
            report = Evolve(cfg, run_dir, recipe_dir=recipe_dir, progress=not args.no_progress).run_all()
    except (OneClassRollouts, CorruptRunState, RunDirInUse) as err:  # user-fixable: the message, no traceback
        parser.exit(2, f"crit-evolve: {err}\n")
    except KeyboardInterrupt:  # every completed unit is on disk; the one interrupted runs again on --resume
        parser.exit(130, f"crit-evolve: interrupted; continue with crit-evolve --run-dir {run_dir} --resume\n")
    print(report.read_text())
    print(f"run directory: {run_dir}")


def _resume_overrides(parser: argparse.ArgumentParser, cfg: Any, overrides: list[str], run_dir: Path) -> Any:
    """Apply the overrides a resumed run accepts: sizes not yet consumed (``loop.round0_episodes``
    while round 0's model is not fitted); save them into the run's config (atomically).
    """
    from omegaconf import OmegaConf

    from torchrl_crit.core.io import atomic_write_text
    from torchrl_crit.evolve.rundir import RunDir

    allowed = {"loop.round0_episodes"}
    for item in overrides:
        key, _, value = item.partition("=")
        if key not in allowed or not value:
            parser.error(f"--resume continues the saved config; it accepts only {sorted(allowed)} (sizes not yet "
                         f"consumed), got {item!r}")
        if RunDir(run_dir).is_done("round0_criticality"):
            parser.error(f"--resume {item}: round 0's criticality model is already fitted in {run_dir}; a larger "
                         "round 0 would not change it. Start a new run")
        try:
            number = int(value)
        except ValueError:
            parser.error(f"--resume {item}: {key} takes a whole number of episodes")
        current = int(OmegaConf.select(cfg, key))
        if number <= current:
            parser.error(f"--resume {item}: {key} can only grow (now {current}): the collected episodes are kept")
        OmegaConf.update(cfg, key, number)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg))
    return cfg


if __name__ == "__main__":
    main()
