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

__all__ = ["main", "recipe_path"]


def recipe_path(recipe: str) -> Path:
    """A recipe folder: a path, or a name under the repository's ``recipes/``."""
    candidate = Path(recipe)
    if (candidate / "config.yaml").exists():
        return candidate.resolve()
    import torchrl_crit

    shipped = Path(torchrl_crit.__file__).resolve().parents[1] / "recipes" / recipe
    if (shipped / "config.yaml").exists():
        return shipped
    raise SystemExit(f"crit-evolve: no recipe {recipe!r} (a folder with config.yaml, or a name under recipes/)")


def main(argv: list[str] | None = None) -> None:
    """Console entry point."""
    parser = argparse.ArgumentParser(prog="crit-evolve", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipe", default=None,
                        help="recipe folder or name under recipes/ (default go2; --resume: the run's own)")
    parser.add_argument("--run-dir", type=Path, help="run directory (default runs/<recipe>)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. loop=paper eval.is_episodes=500")
    args = parser.parse_args(argv)
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from torchrl_crit.evolve.loop import Evolve

    if args.resume and args.run_dir is None:
        parser.error("--resume needs the --run-dir of the run to continue")
    if args.resume and args.recipe is None:
        recipe_dir = Evolve.saved_recipe_dir(args.run_dir)
    else:
        recipe_dir = recipe_path(args.recipe or "go2")
    run_dir = args.run_dir or Path("runs") / recipe_dir.name
    saved = run_dir / "config.yaml"
    if args.resume:
        if not saved.exists():
            parser.error(f"--resume: {run_dir} holds no run (no config.yaml)")
        if args.overrides:
            parser.error("--resume continues the saved config; drop the overrides")
        cfg = OmegaConf.load(saved)
    else:
        if (run_dir / "state.json").exists():
            parser.error(f"{run_dir} already holds a run: pass --resume to continue it, or a new --run-dir")
        with initialize_config_dir(config_dir=str(recipe_dir), version_base=None):
            cfg = compose(config_name="config", overrides=args.overrides)
    report = Evolve(cfg, run_dir, recipe_dir=recipe_dir, progress=not args.no_progress).run_all()
    print(report.read_text())
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    main()
