"""The wheel: recipes ship as package data, so ``crit-evolve`` works when not installed from a checkout."""

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SKIP = {".git", ".venv", "runs", "build", "outputs", "multirun", "__pycache__", ".pytest_cache", ".ruff_cache"}


def _run(*cmd, cwd, env=None):
    result = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, f"{cmd}\n{result.stdout[-2000:]}\n{result.stderr[-3000:]}"
    return result.stdout


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory):
    """A fresh venv holding only the built wheel; the dependencies come from this venv through a .pth file."""
    tmp = tmp_path_factory.mktemp("wheel")
    source = tmp / "source"  # build from a copy: the checkout gets no build/ or egg-info
    shutil.copytree(REPO, source, ignore=lambda d, names: [n for n in names if n in SKIP or n.endswith(".egg-info")])
    _run(sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", tmp / "dist", source,
         cwd=tmp)
    (wheel,) = (tmp / "dist").glob("torchrl_crit-*.whl")
    venv = tmp / "venv"
    _run(sys.executable, "-m", "venv", "--without-pip", venv, cwd=tmp)
    python = venv / "bin" / "python"
    site = Path(_run(python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp).strip())
    # only the third-party packages: a .pth line adds a path but does not run that path's .pth files,
    # so this venv's editable torchrl_crit finder stays out
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run(sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "-q", wheel, cwd=tmp)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return venv, site, env


@pytest.mark.slow
def test_the_wheel_ships_the_recipes_and_crit_evolve_finds_them(wheel_venv, tmp_path):
    venv, site, env = wheel_venv
    where = _run(venv / "bin" / "python", "-c", "import torchrl_crit; print(torchrl_crit.__file__)", cwd=tmp_path,
                 env=env)
    assert Path(where.strip()).is_relative_to(site)  # the wheel's copy, not the checkout
    assert "crit-evolve" in _run(venv / "bin" / "crit-evolve", "--help", cwd=tmp_path, env=env)
    listing = dict(line.split("\t") for line in
                   _run(venv / "bin" / "crit-evolve", "--list", cwd=tmp_path, env=env).splitlines())
    assert set(listing) == {"go2", "gym_force", "maniskill", "pendulum"}
    for name, folder in listing.items():
        assert Path(folder).is_relative_to(site) and (Path(folder) / "baseline.pt").exists(), name
    # the recipe composes from the wheel, shared groups (collector/ray, optim/adam) included
    compose = (
        "from hydra import compose, initialize_config_dir\n"
        "from torchrl_crit.config.recipes import recipe_path\n"
        "from torchrl_crit.config.registry import make_domain\n"
        "with initialize_config_dir(config_dir=str(recipe_path('gym_force')), version_base=None):\n"
        "    cfg = compose(config_name='config', overrides=['collector=ray'])\n"
        "print(cfg.collector.backend, cfg.optim.batch_size, cfg.logger.backend, type(make_domain(\n"
        "    cfg.env, cfg.perturbation, cfg.criticality)).__name__)\n"
    )
    assert _run(venv / "bin" / "python", "-c", compose, cwd=tmp_path, env=env).split() == [
        "ray", "256", "csv", "GymForceDomain"]
    # the Monte Carlo references the go2 recipe reads (eval.reference: reference) ship beside it and are found
    shipped = sorted(p.name for p in (site / "torchrl_crit" / "recipes" / "go2" / "reference").glob("*.json"))
    assert shipped == sorted(p.name for p in (REPO / "recipes" / "go2" / "reference").glob("*.json")) and shipped
    find = (
        "from hydra import compose, initialize_config_dir\n"
        "from torchrl_crit.config.recipes import recipe_path\n"
        "from torchrl_crit.config.reference import load_reference\n"
        "folder = recipe_path('go2')\n"
        "with initialize_config_dir(config_dir=str(folder), version_base=None):\n"
        "    cfg = compose(config_name='config')\n"
        "found = load_reference(cfg.eval.reference, cfg, folder)\n"
        "print(found['path'], found['episodes'])\n"
    )
    found_path, episodes = _run(venv / "bin" / "python", "-c", find, cwd=tmp_path, env=env).split()
    assert found_path == "reference/go2_bump_grid.json" and int(episodes) > 0  # relative to the wheel's recipe folder
    libero = site / "torchrl_crit" / "recipes" / "libero"
    assert (libero / "tiny.yaml").exists() and (libero / "baseline" / "model.safetensors").exists()
