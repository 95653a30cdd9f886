"""Packages of the distribution: ``torchrl_crit*``, ``lerobot_ext*`` and the recipes.

The recipes stay in the repository's top-level ``recipes/`` and install as the package
``torchrl_crit.recipes`` (its YAML, checkpoints and scripts as package data), so that
``crit-evolve --recipe go2`` works from a wheel. Everything else is in ``pyproject.toml``.
"""

from setuptools import find_packages, setup

RECIPE_PACKAGES = ["torchrl_crit.recipes", "torchrl_crit.recipes.shared"]

setup(
    packages=find_packages(include=["torchrl_crit*", "lerobot_ext*"]) + RECIPE_PACKAGES,
    package_dir={"torchrl_crit.recipes": "recipes"},
)
