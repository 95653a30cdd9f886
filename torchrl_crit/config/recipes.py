"""The shipped recipes (``torchrl_crit.recipes``) and finding one by name or folder."""

from __future__ import annotations

from pathlib import Path

__all__ = ["recipe_path", "recipes_help", "recipes_root", "shipped_recipes"]


def recipes_root() -> Path:
    """The recipes the package ships (``torchrl_crit.recipes``: the repo's ``recipes/`` or a wheel's copy)."""
    from importlib.resources import files

    return Path(str(files("torchrl_crit.recipes")))


def shipped_recipes() -> list[str]:
    """Names of the shipped ``crit-evolve`` recipes (folders with a ``config.yaml``)."""
    return sorted(p.parent.name for p in recipes_root().glob("*/config.yaml"))


def recipe_path(recipe: str, *, prog: str = "crit-evolve") -> Path:
    """A recipe folder: a path, or the name of a shipped recipe (:func:`shipped_recipes`).

    Raises:
        SystemExit: naming ``prog`` (the command that was given the recipe) and the shipped recipes.
    """
    candidate = Path(recipe)
    if (candidate / "config.yaml").exists():
        return candidate.resolve()
    shipped = recipes_root() / recipe
    if (shipped / "config.yaml").exists():
        return shipped.resolve()
    raise SystemExit(f"{prog}: no recipe {recipe!r}: pass a folder with a config.yaml or one of the shipped "
                     f"recipes {shipped_recipes()} (crit-evolve --list)")


def recipes_help() -> str:
    """The shipped recipes, their groups and each group's options (for ``--help``)."""
    lines = ["shipped recipes (choose a group's option with group=option, a preset over several groups with "
             "+experiment=option, a setting with group.key=value):"]
    shared = recipes_root() / "shared"
    for name in shipped_recipes():
        lines.append(f"  {name}:")
        folder = recipes_root() / name
        groups = sorted({p.name for p in folder.iterdir() if p.is_dir() and any(p.glob("*.yaml"))}
                        | {p.name for p in shared.iterdir() if p.is_dir()})
        for group in groups:
            options = sorted({f.stem for base in (folder, shared) for f in (base / group).glob("*.yaml")})
            lines.append(f"    {group}: {', '.join(options)}")
    return "\n".join(lines)
