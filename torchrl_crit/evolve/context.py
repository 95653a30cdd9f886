"""The run's shared context: config, run directory, domain, proposals, seeds, units and rollouts.

Every stage of the loop (:mod:`~torchrl_crit.evolve.round0`, :mod:`~torchrl_crit.evolve.evaluation`,
:mod:`~torchrl_crit.evolve.rounds`, :mod:`~torchrl_crit.evolve.candidates`,
:mod:`~torchrl_crit.evolve.routing`) is a function of a :class:`RunContext`; none reads the loop.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torchrl.envs.utils import ExplorationType

from torchrl_crit.config.groups import (
    hidden_widths,
    make_evaluation_proposal,
    make_proposal,
    make_value_fit_config,
)
from torchrl_crit.config.reference import load_reference
from torchrl_crit.config.registry import make_domain
from torchrl_crit.config.schema import group_config
from torchrl_crit.core import keys
from torchrl_crit.core.io import atomic_write_json, atomic_write_text
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.data.rollouts import EpisodeRecords, collect_episodes
from torchrl_crit.evolve.artifacts import Artifacts
from torchrl_crit.evolve.builders import make_collector, make_exploration_policy, make_logger
from torchrl_crit.evolve.rundir import RunDir
from torchrl_crit.evolve.seeds import WORKER_SEED_STRIDE, unit_seed

__all__ = ["RunContext"]


class RunContext:
    """What every unit of a run reads: built once per run (or resume) from the composed config.

    The shared groups are typed (:func:`~torchrl_crit.config.schema.group_config`): :attr:`loop`,
    :attr:`eval`, :attr:`collector`, :attr:`optim`, :attr:`loss` and, where the recipe
    has it, :attr:`evaluation`; the domain groups (``env``, ``perturbation``, ``criticality``) are
    read by the domain's builder (:func:`~torchrl_crit.config.make_domain`) from :attr:`cfg`.

    Args:
        cfg: the composed recipe (see ``recipes/gym_force/config.yaml``).
        run_dir: the run directory (``config.yaml`` and ``recipe.json`` are written where missing).
        recipe_dir: folder the recipe's relative paths (the baseline) are resolved against.
        progress: show progress bars.

    Raises:
        ValueError: ``eval.evaluator=true`` without the recipe's ``evaluation`` group, or a bad
            ``eval.reference``; before anything is written.
    """

    def __init__(self, cfg: DictConfig, run_dir: str | Path, *, recipe_dir: str | Path, progress: bool = True) -> None:
        self.cfg = cfg
        self.recipe_dir = Path(recipe_dir)
        self.loop, self.eval = group_config("loop", cfg.loop), group_config("eval", cfg.eval)
        self.collector, self.optim = group_config("collector", cfg.collector), group_config("optim", cfg.optim)
        self.loss = group_config("loss", cfg.loss)
        self.evaluation = group_config("evaluation", cfg.evaluation) if "evaluation" in cfg else None
        self.evaluator = self.eval.evaluator
        self.evaluation_proposal = self.value_fit_config = None
        if self.evaluator:  # fail before anything is written
            if self.evaluation is None:
                raise ValueError("eval.evaluator=true needs the recipe's evaluation group (crit-eval's settings; "
                                 "see recipes/pendulum/evaluation/value.yaml), or set eval.evaluator=false")
            self.evaluation_proposal = make_evaluation_proposal(self.evaluation)
            self.value_fit_config = make_value_fit_config(self.evaluation)
            if self.eval.reference:
                self.reference(self.eval.reference)
        self.run = RunDir(run_dir)
        self.progress = progress
        self.domain = make_domain(cfg.env, cfg.perturbation, cfg.criticality)
        self.proposal = make_proposal(cfg.perturbation)
        # the IS evaluation's proposal: the collection's unless eval.is_proposal replaces some of its settings
        self.is_proposal = make_proposal(cfg.perturbation, self.eval.is_proposal)
        self.logger = make_logger(cfg.logger, self.run.path)
        self.artifacts = Artifacts(self.run, self.domain, cfg.env, self.recipe_dir)
        self._save_config(cfg)

    def _save_config(self, cfg: DictConfig) -> None:
        """A run without completed units (re)writes ``config.yaml`` and ``recipe.json`` atomically before its
        first unit, so that they describe the units about to run (a failed start leaves no stale config).

        A run with completed units keeps what it saved (``crit-evolve --resume`` reads it; scripts that
        change a finished run's settings, e.g. ``studies/evolve_effect/finetune_variants.py``, own that).
        """
        config_path, recipe_file = self.run.path / "config.yaml", self.run.path / "recipe.json"
        if self.run.completed() and config_path.exists():
            return
        atomic_write_text(config_path, OmegaConf.to_yaml(cfg))  # what --resume reads: the units about to run
        atomic_write_json(recipe_file, {"recipe_dir": str(self.recipe_dir.resolve())})  # its baseline and groups

    def seed(self, name: str, rnd: int = 0) -> int:
        """The seed of unit ``name`` in round ``rnd`` (:data:`~torchrl_crit.evolve.seeds.SEEDS`)."""
        return unit_seed(self.cfg.seed, name, rnd)

    def reference(self, path: str) -> dict[str, Any] | None:
        """``eval.reference``: the stored Monte Carlo reference of this run's regime (:mod:`~torchrl_crit.config.reference`)."""
        return load_reference(path, self.cfg, self.recipe_dir)

    def unit(self, name: str, fn: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """Run unit ``name`` once: its metrics are committed (and logged) when it ends; a done unit is read back."""
        if self.run.is_done(name):
            return self.run.metric(name)
        start = time.perf_counter()
        metrics = fn()
        self.run.record_seconds(name, time.perf_counter() - start)  # before the commit point: a unit done has its time
        self.run.mark_done(name, metrics)
        for key, value in _flatten(metrics).items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self.logger.log_scalar(f"{name}/{key}", value)
        return self.run.metric(name)

    def placeholder(self) -> nn.Module:
        """A fresh criticality model for uniform rollouts (the transform needs one; it draws from P)."""
        return self.domain.make_criticality_model(hidden_widths(self.cfg.criticality)).eval()

    def episodes(self, policy: nn.Module, criticality: nn.Module, *, mode: str, n: int, seed: int,
                 desc: str, keep_steps: bool = False, explore: bool = False,
                 proposal: ProposalConfig | None = None) -> EpisodeRecords:
        """``n`` complete episodes; evaluation acts deterministically, collection (``explore``) samples.

        ``proposal``: the guided mode's (default: the collection proposal of the ``perturbation`` group).
        """
        domain, proposal = self.domain, proposal if proposal is not None else self.proposal
        # score in uniform mode only for a policy that reads the scores (a routed one)
        reads_scores = any(key in getattr(policy, "in_keys", ()) for key in (keys.MAX_CRITICALITY, keys.CRITICALITY))

        remote = self.collector.backend == "ray"

        def make_env(worker: int) -> Any:
            if remote:  # in the Ray worker: its own torch RNG samples the actions, seeded here as its env is
                torch.manual_seed(seed + WORKER_SEED_STRIDE * worker)
            return domain.make_env(criticality, mode=mode, proposal=proposal, seed=seed + WORKER_SEED_STRIDE * worker,
                                   num_envs=self.collector.num_envs, score_uniform=reads_scores)

        exploration = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        if explore:  # collection: the actor's own sampling, plus the collector group's action noise
            policy = make_exploration_policy(self.collector, policy, domain)
        retries = RAY_WORKER_RETRIES if remote else 0
        while True:
            torch.manual_seed(seed)  # a retry starts where the first attempt did: the same episodes
            try:
                return collect_episodes(
                    lambda total: make_collector(self.collector, make_env, policy, total_frames=total,
                                                 exploration_type=exploration),
                    n, self.domain.failed, keep_steps=keep_steps, progress=self.progress, desc=desc)
            except Exception as err:
                if retries == 0 or not _dead_ray_worker(err):
                    raise
                retries -= 1
                warnings.warn(f"{desc}: a Ray collector worker died mid-collection ({type(err).__name__}); "
                              "collecting again from the same seeds: the failed attempt's episodes are dropped, "
                              "none is lost or kept twice", RuntimeWarning, stacklevel=2)


#: Times a Ray collection that lost a worker (a killed or crashed process) runs again from its seeds.
RAY_WORKER_RETRIES = 1


def _dead_ray_worker(err: BaseException) -> bool:
    """Whether ``err`` is Ray's report of a collector worker that died (``RayActorError`` and its kin)."""
    try:
        from ray.exceptions import RayActorError, WorkerCrashedError
    except ImportError:
        return False
    return isinstance(err, RayActorError | WorkerCrashedError)


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "/"))
        else:
            out[key] = v
    return out
