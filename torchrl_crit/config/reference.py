"""Stored Monte Carlo references of a recipe's baseline, and whether one belongs to a run's regime.

A reference (``studies/go2_reference/go2_reference.py``'s JSON) is the truth a run's baseline estimate is held
to: ``episodes``, ``failures``, ``rate`` and its Clopper-Pearson ``[low, high]``. Where it records
its ``identity`` (the perturbation and env groups it was measured under, the baseline's sha256),
it belongs to a run only if the run's baseline and regime are the same: every perturbation setting
that changes ``P`` (all but ``proposal``, which only steers guided draws), the env's ``terrain``
overrides, and the baseline file's bytes.

``eval.reference`` names a JSON file (it must belong to the run: a mismatch is an error) or a
folder of them (the one that belongs to the run, if any: a recipe default that holds for every
regime override).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

__all__ = ["REFERENCE_FIELDS", "find_reference", "load_reference", "reference_mismatches"]

REFERENCE_FIELDS = ("episodes", "rate", "low", "high")
_UNSTEERED = "proposal"  # the perturbation group's proposal changes q, not P: MC under P does not depend on it


def _plain(value: Any) -> Any:
    return OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig) else value


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def reference_mismatches(reference: dict[str, Any], cfg: DictConfig, recipe_dir: str | Path) -> list[str]:
    """The settings in which ``cfg``'s run differs from the regime ``reference`` was measured in.

    Args:
        reference: a reference JSON's contents; one without ``identity`` matches every run (nothing to check).
        cfg: the composed recipe (its ``env`` and ``perturbation`` groups).
        recipe_dir: the recipe folder, which ``env.baseline`` is relative to.

    Returns:
        One ``"key: reference X, run Y"`` line per differing setting (empty: the reference belongs to the run).
    """
    identity = reference.get("identity")
    if not identity:
        return []
    settings = identity.get("settings", {})
    out = []
    ref_pert = {k: v for k, v in settings.get("perturbation", {}).items() if k != _UNSTEERED}
    run_pert = {k: v for k, v in _plain(cfg.perturbation).items() if k != _UNSTEERED}
    for key in sorted(set(ref_pert) | set(run_pert)):
        if ref_pert.get(key) != run_pert.get(key):
            out.append(f"perturbation.{key}: reference {ref_pert.get(key)}, run {run_pert.get(key)}")
    ref_terrain = settings.get("env", {}).get("terrain", {}) or {}
    run_terrain = _plain(cfg.env.get("terrain", {})) or {}
    for key in sorted(set(ref_terrain) | set(run_terrain)):
        if ref_terrain.get(key) != run_terrain.get(key):
            out.append(f"env.terrain.{key}: reference {ref_terrain.get(key)}, run {run_terrain.get(key)}")
    if identity.get("baseline_sha256") and cfg.env.get("baseline"):
        baseline = Path(recipe_dir) / str(cfg.env.baseline)
        digest = _sha256(baseline) if baseline.is_file() else "missing"
        if digest != identity["baseline_sha256"]:
            out.append(f"env.baseline: reference sha256 {identity['baseline_sha256'][:12]}, run {digest[:12]} ({baseline})")
    return out


def _read(file: Path) -> dict[str, Any]:
    try:
        reference = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ValueError(f"eval.reference {file} is not JSON: not a Monte Carlo reference "
                         "(studies/go2_reference/go2_reference.py writes one)") from None
    if not isinstance(reference, dict):
        raise ValueError(f"eval.reference {file} holds no JSON object: not a Monte Carlo reference")
    missing = sorted(set(REFERENCE_FIELDS) - set(reference))
    if missing:
        raise ValueError(f"eval.reference {file} lacks {missing}: not a Monte Carlo reference JSON "
                         "(studies/go2_reference/go2_reference.py writes one)")
    return reference


def load_reference(path: str, cfg: DictConfig, recipe_dir: str | Path) -> dict[str, Any] | None:
    """``eval.reference``: the stored reference of ``cfg``'s regime, as ``{path, episodes, failures, rate, low, high}``.

    Args:
        path: a reference JSON, or a folder of them, relative to ``recipe_dir`` (or absolute).
        cfg: the composed recipe.
        recipe_dir: the recipe folder.

    Returns:
        The reference's summary; ``None`` where ``path`` is a folder and none of its JSONs belongs to the run.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: a file that is not a reference, or that was measured in another regime.
    """
    target = (Path(recipe_dir) / path).resolve()
    if target.is_dir():
        file = find_reference(target, cfg, recipe_dir)
        if file is None:
            return None
        shown, reference = str(Path(path) / file.name), _read(file)
    elif target.is_file():
        shown, reference = path, _read(target)
        mismatches = reference_mismatches(reference, cfg, recipe_dir)
        if mismatches:
            raise ValueError(f"eval.reference={path!r} was measured in another regime than this run's "
                             f"({'; '.join(mismatches[:3])}{'; ...' if len(mismatches) > 3 else ''}): point it at a "
                             "reference of this regime (studies/go2_reference/go2_reference.py writes one), at a folder of "
                             "references, or set eval.reference=null")
    else:
        raise FileNotFoundError(f"eval.reference={path!r}: no file or folder {target} (a Monte Carlo reference JSON "
                                "or a folder of them, relative to the recipe folder; or eval.reference=null)")
    return {"path": shown, **{k: reference[k] for k in ("episodes", "failures", *REFERENCE_FIELDS[1:]) if k in reference}}


def find_reference(folder: Path, cfg: DictConfig, recipe_dir: str | Path) -> Path | None:
    """The JSON in ``folder`` with an ``identity`` that belongs to ``cfg``'s run (the most episodes among several)."""
    found = []
    for file in sorted(Path(folder).glob("*.json")):
        try:
            reference = _read(file)
        except ValueError:
            continue  # not a reference: a folder may hold other JSONs
        if reference.get("identity") and not reference_mismatches(reference, cfg, recipe_dir):
            found.append((int(reference["episodes"]), file))
    return max(found)[1] if found else None
