"""The self-evolving loop: baseline, criticality, guided rounds vs a uniform control, routing.

Units (each resumable, see :class:`~torchrl_crit.evolve.rundir.RunDir`):

1. ``baseline_mc``: a large plain Monte Carlo run of the baseline (cross-check of IS);
2. ``round0_collect`` / ``round0_criticality``: uniform rollouts of the baseline, labels, the
   first criticality model (best validation AP);
3. ``baseline_eval``: IS evaluation with that model plus uniform episodes on shared seeds;
4. per arm (``guided``, ``control``) and round ``r``: ``collect`` (guided: the eps-mixture
   proposal; control: uniform), ``finetune`` (the ``loss`` group's objective from the previous
   round's policy on all rounds merged), ``eval`` (IS + shared-seed episodes, plus the domain's
   exact Monte Carlo where ``eval.exact_episodes > 0``); the guided arm re-fits the criticality
   model on its new policy's evaluation rollouts, uniform and IS (``criticality``); the control
   arm runs the same rounds, steps and settings; with ``eval.evaluator: true``, ``evaluator`` (the
   ``crit-eval`` estimate: IS with the value criticality ``V`` of ``value_baseline``, fitted once on
   the baseline by the recipe's ``evaluation`` group, or of ``value_<policy>`` per policy with
   ``eval.evaluator_refit: true``; sequential stopping at ``evaluation.rel_half_width`` under
   ``evaluation.max_episodes``); with ``loop.finetune_candidates: K > 1`` (not in the paper),
   ``candidate<k>`` finetunes K policies with their own seeds, each estimated by the value evaluator
   on the round's shared selection episodes, and ``finetune`` keeps the lowest, or the starting
   policy (``start``, the same episodes) where none is lower; the kept policy's ``evaluator``
   estimate comes from other episodes (no winner's curse in what is reported);
5. ``routing``: the routed policy's failure rate for each tau on validation seeds, the best tau,
   then ``routed_eval``;
6. ``report``.
"""

from __future__ import annotations

import functools
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any, NamedTuple

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.utils import ExplorationType

from torchrl_crit.core import keys
from torchrl_crit.core.estimate import failure_rate, paired_outcomes, rate_ratio_interval
from torchrl_crit.core.fit import fit_criticality, load_criticality, save_criticality
from torchrl_crit.core.io import atomic_torch_save, atomic_write_json
from torchrl_crit.core.labels import episode_failed
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.core.routing import best_threshold
from torchrl_crit.data.rollouts import EpisodeRecords, collect_episodes
from torchrl_crit.evolve.builders import (
    hidden_widths,
    make_collector,
    make_domain,
    make_evaluation_proposal,
    make_exploration_policy,
    make_fit_config,
    make_logger,
    make_proposal,
    make_value_fit_config,
)
from torchrl_crit.evolve.evaluate import (
    evaluate_failure_rate,
    evaluation_metrics,
    fit_value_criticality,
)
from torchrl_crit.evolve.finetune import finetune
from torchrl_crit.evolve.reference import load_reference
from torchrl_crit.evolve.rundir import RunDir
from torchrl_crit.modules import RoutedPolicy

__all__ = ["SEEDS", "Evolve", "OneClassRollouts", "unit_seed"]


class _Seed(NamedTuple):
    offset: int
    per_round: int = 0


#: Every seed of a run: ``cfg.seed + offset + per_round * round`` (round 0: the baseline's units).
#: Collector worker ``i`` adds ``WORKER_SEED_STRIDE * i`` to the seed of the episodes it collects.
SEEDS: dict[str, _Seed] = {
    "baseline_mc": _Seed(1),
    "round0_collect": _Seed(2),
    "round0_topup": _Seed(3_000, 1),   # k-th top-up of round 0 (a resumed run with a larger loop.round0_episodes)
    "criticality_fit": _Seed(0, 1),    # round 0's model: seed; the guided arm's refit in round r: seed + r
    "eval_is": _Seed(3, 10),           # baseline_eval (round 0) and each round's IS episodes
    "eval_paired": _Seed(7_000),       # the uniform episodes every evaluation shares
    "collect_guided": _Seed(0, 100),
    "collect_control": _Seed(50, 100),
    "finetune": _Seed(0, 1),           # candidate 0 (the only one unless loop.finetune_candidates > 1)
    "finetune_candidate": _Seed(20_000, 100),  # candidate k >= 1 of round r: seed + 20,000 + 100 r + k
    "candidate_select": _Seed(11_000, 10),      # the evaluator episodes every candidate of a round shares
    "routing": _Seed(5_000),
    "routed_eval": _Seed(999),
    "eval_exact": _Seed(8_000),        # the exact Monte Carlo every evaluation shares (common random numbers)
    "value_fit": _Seed(9_000, 1),      # the evaluator's V: the baseline's (round 0), a round-r policy's (refit)
    "evaluator": _Seed(9_500, 10),     # the evaluator's episodes; a round's two arms share them
}
WORKER_SEED_STRIDE = 1009


def unit_seed(base: int, name: str, rnd: int = 0) -> int:
    """The seed ``name`` of :data:`SEEDS` gets in round ``rnd`` of a run seeded ``base``."""
    seed = SEEDS[name]
    return int(base) + seed.offset + seed.per_round * rnd


class Evolve:
    """Run the loop of the module docstring from a composed config into a run directory.

    Args:
        cfg: the composed recipe (see ``recipes/gym_force/config.yaml``).
        run_dir: the run directory.
        recipe_dir: folder the recipe's relative paths (the baseline) are resolved against.
        progress: show progress bars.
    """

    def __init__(self, cfg: DictConfig, run_dir: str | Path, *, recipe_dir: str | Path, progress: bool = True) -> None:
        self.cfg = cfg
        self.recipe_dir = Path(recipe_dir)
        self.evaluator = bool(cfg.eval.get("evaluator", False))
        if self.evaluator:  # fail before anything is written
            if "evaluation" not in cfg:
                raise ValueError("eval.evaluator=true needs the recipe's evaluation group (crit-eval's settings; "
                                 "see recipes/pendulum/evaluation/value.yaml), or set eval.evaluator=false")
            self.evaluation_proposal = make_evaluation_proposal(cfg.evaluation)
            self.value_fit_config = make_value_fit_config(cfg.evaluation)
            if cfg.eval.get("reference"):
                self._reference(str(cfg.eval.reference))
        self.run = RunDir(run_dir)
        self.progress = progress
        self.domain = make_domain(cfg.env, cfg.perturbation, cfg.criticality)
        self.proposal = make_proposal(cfg.perturbation)
        # the IS evaluation's proposal: the collection's unless eval.is_proposal replaces some of its settings
        self.is_proposal = make_proposal(cfg.perturbation, cfg.eval.get("is_proposal"))
        self.logger = make_logger(cfg.logger, self.run.path)
        config_path = self.run.path / "config.yaml"
        if not config_path.exists():
            OmegaConf.save(cfg, config_path)
        recipe_file = self.run.path / "recipe.json"
        if not recipe_file.exists():  # --resume finds the baseline and recipe files through it
            atomic_write_json(recipe_file, {"recipe_dir": str(self.recipe_dir.resolve())})

    @staticmethod
    def saved_recipe_dir(run_dir: str | Path) -> Path:
        """The recipe folder a run was started from (``recipe.json`` in its run directory)."""
        recipe_file = Path(run_dir) / "recipe.json"
        if not recipe_file.exists():
            raise FileNotFoundError(f"{run_dir} has no recipe.json: pass --recipe with the run's recipe")
        return Path(json.loads(recipe_file.read_text())["recipe_dir"])

    # -- policies and models ----------------------------------------------------------------
    def baseline(self) -> nn.Module:
        actor = self.domain.make_actor(tuple(self.cfg.env.actor_hidden))
        path = self.recipe_dir / self.cfg.env.baseline
        if not path.exists():
            raise FileNotFoundError(
                f"the recipe's baseline checkpoint {path} does not exist: train it with "
                f"python {self.recipe_dir / 'train_baseline.py'} (or point env.baseline at one)"
            )
        state = torch.load(path, weights_only=True)
        heads = bool(state.get("config", {}).get("task_heads", False))
        if heads != bool(self.cfg.env.get("task_heads", False)):
            raise ValueError(f"the baseline {path} has {'one network per task' if heads else 'one shared network'} "
                             f"but env.task_heads={bool(self.cfg.env.get('task_heads', False))}: "
                             f"set env.task_heads={str(heads).lower()} (or point env.baseline at another checkpoint)")
        actor.load_state_dict(state["actor"])
        return actor

    def policy(self, name: str) -> nn.Module:
        if name == "baseline":
            return self.baseline()
        actor = self.domain.make_actor(tuple(self.cfg.env.actor_hidden))
        actor.load_state_dict(torch.load(self.run.checkpoint(f"policy_{name}.pt"), weights_only=True))
        return actor

    def criticality(self, name: str) -> nn.Module:
        return load_criticality(self.run.checkpoint(f"criticality_{name}.pt"))[0]

    # -- rollouts ---------------------------------------------------------------------------
    def episodes(self, policy: nn.Module, criticality: nn.Module, *, mode: str, n: int, seed: int,
                 desc: str, keep_steps: bool = False, explore: bool = False,
                 proposal: ProposalConfig | None = None) -> EpisodeRecords:
        """``n`` complete episodes; evaluation acts deterministically, collection (``explore``) samples.
        ``proposal``: the guided mode's (default: the collection proposal of the ``perturbation`` group).
        """
        domain, proposal = self.domain, proposal if proposal is not None else self.proposal
        # score in uniform mode only for a policy that reads the scores (a routed one)
        reads_scores = any(key in getattr(policy, "in_keys", ()) for key in (keys.MAX_CRITICALITY, keys.CRITICALITY))

        def make_env(worker: int) -> Any:
            return domain.make_env(criticality, mode=mode, proposal=proposal, seed=seed + WORKER_SEED_STRIDE * worker,
                                   num_envs=self.cfg.collector.num_envs, score_uniform=reads_scores)

        exploration = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        if explore:  # collection: the actor's own sampling, plus the collector group's action noise
            policy = make_exploration_policy(self.cfg.collector, policy, domain)
        torch.manual_seed(seed)
        return collect_episodes(
            lambda total: make_collector(self.cfg.collector, make_env, policy, total_frames=total,
                                         exploration_type=exploration),
            n, self.domain.failed, keep_steps=keep_steps, progress=self.progress, desc=desc)

    def _seed(self, name: str, rnd: int = 0) -> int:
        return unit_seed(self.cfg.seed, name, rnd)

    # -- units ------------------------------------------------------------------------------
    def _placeholder(self) -> nn.Module:
        """A fresh criticality model for uniform rollouts (the transform needs one; it draws from P)."""
        return self.domain.make_criticality_model(hidden_widths(self.cfg.criticality)).eval()

    def _baseline_mc(self) -> dict[str, Any]:
        placeholder = self._placeholder()  # built before the baseline: the order of torch's RNG draws
        rec = self.episodes(self.baseline(), placeholder, mode="uniform", n=self.cfg.eval.mc_episodes,
                            seed=self._seed("baseline_mc"), desc="baseline MC")
        self.run.save_tensors("baseline_mc", {"failed": rec.failed})
        return {"mc": failure_rate(rec.failed).as_dict()}

    def _round0_collect(self, name: str = "round0", episodes: int | None = None, seed: int | None = None,
                        desc: str = "round 0") -> dict[str, Any]:
        """Uniform, exploring rollouts of the baseline saved as ``name`` (round 0 or one of its top-ups)."""
        placeholder = self._placeholder()
        rec = self.episodes(self.baseline(), placeholder, mode="uniform",
                            n=self.cfg.loop.round0_episodes if episodes is None else episodes,
                            seed=self._seed("round0_collect") if seed is None else seed, desc=desc, keep_steps=True,
                            explore=True)
        self.run.save_rollouts(name, rec.steps)
        return {"episodes": len(rec), "failures": int(rec.failed.sum())}

    def _round0_topups(self) -> list[str]:
        """Round 0's rollouts: the first collection plus top-ups up to ``loop.round0_episodes``.

        A run whose round 0 held one class resumes with a larger ``loop.round0_episodes``
        (``crit-evolve --resume --run-dir D loop.round0_episodes=N``): what was collected is kept
        and only the missing episodes are collected, each top-up with its own seed.
        """
        names = ["round0"]
        collected = int(self.run.metric("round0_collect")["episodes"])
        k = 0
        while self.run.is_done(f"round0_topup{k}") or collected < int(self.cfg.loop.round0_episodes):
            name = f"round0_topup{k}"
            missing = max(int(self.cfg.loop.round0_episodes) - collected, 0)
            metrics = self._unit(name, functools.partial(self._round0_collect, name, missing,
                                                         self._seed("round0_topup", k), f"round 0 top-up {k}"))
            collected += int(metrics["episodes"])
            names.append(name)
            k += 1
        return names

    def _fit_criticality(self, rollouts: list[str], rnd: int) -> dict[str, Any]:
        """Fit the round-``rnd`` criticality model on the saved rollouts ``rollouts`` (merged)."""
        parts = [self.run.load_rollouts(name).to_tensordict() for name in rollouts]
        offsets = torch.tensor([0, *(int(p["episode"].max()) + 1 for p in parts[:-1])]).cumsum(0)
        for part, offset in zip(parts, offsets.tolist(), strict=True):  # distinct, ordered episode ids
            part["episode"] = part["episode"] + offset
        steps = torch.cat([p.select(*parts[0].keys(True, True)) for p in parts]) if len(parts) > 1 else parts[0]
        failed = _episode_failed(steps)
        if int(failed.sum()) in (0, failed.numel()):
            raise OneClassRollouts(self._one_class_message(rollouts, failed, rnd))
        labels = self.domain.labeling(steps["episode"], steps["step"], failed.long())
        inputs = self.domain.criticality_inputs(steps)[labels.step_index]
        seed = self._seed("criticality_fit", rnd)
        torch.manual_seed(seed)
        model = self.domain.make_criticality_model(hidden_widths(self.cfg.criticality))
        result = fit_criticality(model, inputs, labels.label, config=make_fit_config(self.cfg.criticality, seed))
        save_criticality(result.model, self.run.checkpoint(f"criticality_r{rnd}.pt"),
                         metadata={k: float(v) for k, v in result.val_metrics.items()})
        self.run.save_tensors(f"criticality_r{rnd}_val", {"labels": torch.as_tensor(result.val_labels),
                                                          "probs": torch.as_tensor(result.val_probs)})
        return {"val": result.val_metrics, "best_epoch": result.best_epoch, "samples": int(labels.label.numel()),
                "positives": int(labels.label.sum())}

    def _refit_criticality(self, rollouts: list[str], rnd: int) -> dict[str, Any]:
        """The guided arm's refit; rollouts of one class keep the previous round's model (it still guides)."""
        try:
            return self._fit_criticality(rollouts, rnd)
        except OneClassRollouts as err:
            shutil.copyfile(self.run.checkpoint(f"criticality_r{rnd - 1}.pt"), self.run.checkpoint(f"criticality_r{rnd}.pt"))
            return {"kept_previous": True, "reason": str(err)}

    def _one_class_message(self, rollouts: list[str], failed: torch.Tensor, rnd: int) -> str:
        kind = "failure" if int(failed.sum()) == 0 else "success"
        where = f"round {rnd}'s rollouts {rollouts}: {failed.numel()} episodes, {int(failed.sum())} failures"
        if rnd == 0:
            n = int(self.cfg.loop.round0_episodes)
            way = (f"raise loop.round0_episodes (now {n}; at a failure rate mu about 5 / mu episodes give 5 "
                   f"failures) and keep what was collected: crit-evolve --resume --run-dir {self.run.path} "
                   f"loop.round0_episodes={4 * n} (only the missing episodes are collected); or stress the env "
                   "(a larger perturbation scale) in a new run")
        else:
            way = "raise eval.is_episodes / eval.paired_episodes (the refit's rollouts), or stop at an earlier round"
        return (f"no {kind} in {where}: a criticality model needs both classes. Way on: {way}. "
                f"Every unit completed so far is kept in {self.run.path}")

    def _evaluate(self, unit: str, policy: nn.Module, criticality: nn.Module, seed: int) -> dict[str, Any]:
        """IS estimate plus uniform episodes on the shared evaluation seeds (saved per episode)."""
        ev = self.cfg.eval
        guided = self.episodes(policy, criticality, mode="guided", n=ev.is_episodes, seed=seed, desc=f"{unit} IS",
                               keep_steps=True, proposal=self.is_proposal)
        paired = self.episodes(policy, criticality, mode="uniform", n=ev.paired_episodes,
                               seed=self._seed("eval_paired"), desc=f"{unit} MC", keep_steps=True)
        self.run.save_tensors(unit, {"is_failed": guided.failed, "is_log_weight": guided.log_weight,
                                     "mc_failed": paired.failed})
        self.run.save_rollouts(f"{unit}_uniform", paired.steps)
        self.run.save_rollouts(f"{unit}_guided", guided.steps)  # the new policy's failures, for the refit
        task_ids = None
        if self.domain.num_tasks > 1 and paired.steps is not None:
            first = paired.steps[paired.steps["step"] == 0]  # one row per episode, in episode order
            task_ids = self.domain.task_ids(first["observation"])
        baseline_failed = None
        if unit == "baseline_eval":
            baseline_failed = paired.failed
        elif self.run.is_done("baseline_eval"):
            baseline_failed = self.run.load_tensors("baseline_eval")["mc_failed"]
        metrics = evaluation_metrics(guided, paired, seed=seed, task_ids=task_ids, task_names=self.domain.task_names,
                                     baseline_failed=baseline_failed)
        if int(ev.get("exact_episodes", 0)) > 0:
            metrics.update(self._exact(unit, policy, criticality))
        return metrics

    def _exact_outcomes(self, policy: nn.Module, criticality: nn.Module, seed: int, routed_episodes: int) -> torch.Tensor:
        """The domain's exact Monte Carlo of ``policy`` (a routed policy: fewer episodes, it scores every candidate)."""
        if isinstance(policy, RoutedPolicy):
            return self.domain.exact_outcomes(policy, routed_episodes, seed=seed, criticality=criticality,
                                              progress=self.progress)
        return self.domain.exact_outcomes(policy, int(self.cfg.eval.exact_episodes), seed=seed, progress=self.progress)

    def _exact(self, unit: str, policy: nn.Module, criticality: nn.Module) -> dict[str, Any]:
        """``exact``: the domain's exact MC on the shared seed, paired with the baseline's (McNemar)."""
        ev = self.cfg.eval
        failed = self._exact_outcomes(policy, criticality, self._seed("eval_exact"),
                                      int(ev.get("exact_routed_episodes", ev.exact_episodes)))
        self.run.save_tensors(f"{unit}_exact", {"failed": failed})
        out: dict[str, Any] = {"exact": failure_rate(failed).as_dict()}
        if unit != "baseline_eval" and self.run.is_done("baseline_eval"):
            base = self.run.load_tensors("baseline_eval_exact")["failed"]
            n = min(base.numel(), failed.numel())  # episode i is the same episode in both (common random numbers)
            out["exact_paired_vs_baseline"] = paired_outcomes(base[:n], failed[:n]).as_dict()
        return out

    def _evaluation_env(self, seed: int) -> Any:
        """The evaluator's batched env (``evaluation.batch`` sub-envs, each seeded apart)."""
        return self.domain.make_batched_env(seed, int(self.cfg.evaluation.batch))

    def _fit_value(self, name: str, policy: nn.Module, seed: int) -> dict[str, Any]:
        """``value_<name>``: the failure value ``V(s, a)`` of ``policy`` (``crit-eval``'s fit; its episodes are counted)."""
        from torchrl.envs.utils import set_exploration_type

        hidden = self.cfg.evaluation.get("hidden")  # the value model's widths (None: the domain's preset)
        torch.manual_seed(seed)
        model = self.domain.make_criticality_model(tuple(hidden) if hidden else None)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            fitted = fit_value_criticality(self._evaluation_env, policy, model, self.value_fit_config,
                                           in_keys=self.domain.crit_state_keys, space=self.domain.space, seed=seed,
                                           progress=self.progress)
        save_criticality(fitted.model, self.run.checkpoint(f"value_{name}.pt"))
        return {"episodes": int(fitted.episodes), "policy": name}

    def _value_for(self, name: str, policy: nn.Module, rnd: int) -> tuple[nn.Module, dict[str, Any]]:
        """The evaluator's ``V`` for policy ``name``: the baseline's, or (``eval.evaluator_refit``) its own."""
        own = name == "baseline" or bool(self.cfg.eval.get("evaluator_refit", False))
        value_name = name if own else "baseline"
        record = self._unit(f"value_{value_name}", functools.partial(
            self._fit_value, value_name, policy if own else self.baseline(), self._seed("value_fit", rnd)))
        return load_criticality(self.run.checkpoint(f"value_{value_name}.pt"))[0], record

    def _value_estimate(self, policy: nn.Module, value: nn.Module, seed: int, max_episodes: int) -> dict[str, Any]:
        """``crit-eval``'s sequential IS estimate of ``policy`` with the value criticality ``value``."""
        from torchrl.envs.utils import set_exploration_type

        evaluation = self.cfg.evaluation
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            result = evaluate_failure_rate(
                self._evaluation_env, policy, value, self.evaluation_proposal,
                rel_half_width=float(evaluation.rel_half_width), confidence=float(evaluation.confidence),
                min_failures=int(evaluation.min_failures), max_episodes=int(max_episodes),
                min_episodes=min(int(evaluation.get("min_episodes", 0)), int(max_episodes)),  # a smaller cap wins
                in_keys=self.domain.crit_state_keys, space=self.domain.space, seed=seed, progress=self.progress)
        out = result.as_dict()
        out.pop("batches")
        return out

    def _evaluator(self, unit: str, name: str, policy: nn.Module, rnd: int) -> dict[str, Any]:
        """``<unit>_evaluator``: ``crit-eval``'s sequential IS estimate of ``policy`` beside the unit's MC / exact."""
        value, fit = self._value_for(name, policy, rnd)
        out = self._value_estimate(policy, value, self._seed("evaluator", rnd), self._evaluator_max_episodes())
        # the fit is charged to the policy it was fitted for (a shared baseline V: to the baseline only)
        out["fit_episodes"] = int(fit["episodes"]) if fit["policy"] == name else 0
        out["value"] = f"value_{fit['policy']}"
        exact = self.run.metric(unit).get("exact")
        if exact is not None:  # the truth it is held to, where the domain has one
            out["covers_exact"] = bool(out["estimate"]["low"] <= exact["rate"] <= out["estimate"]["high"])
        if name == "baseline" and self.cfg.eval.get("reference"):
            out["reference"] = self._reference(str(self.cfg.eval.reference))  # None: no JSON of the folder is this regime's
            out["reference_searched"] = str(self.cfg.eval.reference)
        return out

    def _evaluator_max_episodes(self) -> int:
        """The evaluator's episode cap per policy: ``eval.evaluator_max_episodes`` (the loop's budget) or crit-eval's."""
        cap = self.cfg.eval.get("evaluator_max_episodes")
        return int(cap if cap is not None else self.cfg.evaluation.max_episodes)

    def _reference(self, path: str) -> dict[str, Any] | None:
        """``eval.reference``: the stored Monte Carlo reference of this run's regime (:mod:`~torchrl_crit.evolve.reference`)."""
        return load_reference(path, self.cfg, self.recipe_dir)

    def _evaluate_round(self, tag: str, rnd: int) -> dict[str, Any]:
        """Evaluate the round-``rnd`` policy ``tag`` with the criticality model of round ``rnd - 1``."""
        return self._evaluate(f"{tag}_eval", self.policy(tag), self.criticality(f"r{rnd - 1}"),
                              self._seed("eval_is", rnd))

    def _collect(self, arm: str, rnd: int, policy_name: str, crit_name: str) -> dict[str, Any]:
        """Round ``rnd`` of ``arm``: guided episodes (the eps-mixture proposal) or uniform ones."""
        tag = f"{arm}_r{rnd}"
        mode = "guided" if arm == "guided" else "uniform"
        rec = self.episodes(self.policy(policy_name), self.criticality(crit_name), mode=mode,
                            n=self.cfg.loop.episodes_per_round, seed=self._seed(f"collect_{arm}", rnd), desc=tag,
                            keep_steps=True, explore=True)
        self.run.save_rollouts(tag, rec.steps)
        return {"episodes": len(rec), "failures": int(rec.failed.sum()),
                "log_weight_mean": float(rec.log_weight.mean())}

    def merged_rollouts(self, arm: str, rnd: int) -> tuple[TensorDictBase, torch.Tensor]:
        """Rounds 0..``rnd`` of ``arm``'s saved rollouts merged (what round ``rnd`` finetunes on).

        Returns:
            The transitions the finetuning reads and a distinct id per episode ``[N]``.
        """
        names = ["round0"] + [f"{arm}_r{i}" for i in range(1, rnd + 1)]
        state_keys = [k for k in self.domain.crit_state_keys if k != "observation"]
        parts = [self.run.load_rollouts(name).to_tensordict().select(
            "observation", "action", "episode", "step", keys.PERTURBATION, *state_keys, ("next", "observation"),
            *(("next", k) for k in state_keys), ("next", "terminated"), ("next", "done"),
            keys.EPISODE_FINAL_LOG_WEIGHT) for name in names]
        episode_id = torch.cat([p["episode"] + 1_000_000 * i for i, p in enumerate(parts)])
        return torch.cat(parts), episode_id

    def _finetune(self, arm: str, rnd: int, policy_name: str, candidate: int | None = None) -> dict[str, Any]:
        """Finetune from ``policy_name`` on rounds 0..rnd of ``arm`` merged, drawn by episode weight.

        ``candidate`` ``k`` (``loop.finetune_candidates > 1``) writes ``policy_<arm>_r<rnd>_c<k>.pt`` with
        its own finetune seed (candidate 0 has the loop's usual one) instead of the round's policy.
        """
        data, episode_id = self.merged_rollouts(arm, rnd)
        seed = self._seed("finetune", rnd) if not candidate else self._seed("finetune_candidate", rnd) + candidate
        actor, info = finetune(
            self.policy(policy_name), data, episode_id=episode_id, domain=self.domain,
            loss=self.cfg.loss, optim=self.cfg.optim, value_hidden=tuple(self.cfg.env.actor_hidden),
            seed=seed, scratch_dir=self.run.path / "rollouts" / f".buffer_{arm}_r{rnd}",
            logger=self.logger, tag=f"{arm}/r{rnd}" if candidate is None else f"{arm}/r{rnd}/c{candidate}",
            progress=self.progress)
        name = f"{arm}_r{rnd}" if candidate is None else f"{arm}_r{rnd}_c{candidate}"
        atomic_torch_save(actor.state_dict(), self.run.checkpoint(f"policy_{name}.pt"))
        return info if candidate is None else {**info, "seed": seed}

    def _candidate_estimate(self, name: str, policy: nn.Module, rnd: int) -> dict[str, Any]:
        """The value evaluator's estimate of a candidate on the round's selection episodes (shared by all
        candidates and both arms; apart from the ``evaluator`` episodes the kept policy is reported on).
        """
        value, _ = self._value_for("baseline", self.baseline(), 0)  # the baseline's V: one proposal for all
        cap = self.cfg.loop.get("candidate_episodes") or self._evaluator_max_episodes()
        return {"policy": name, **self._value_estimate(policy, value, self._seed("candidate_select", rnd), cap)}

    def _candidate(self, arm: str, rnd: int, policy_name: str, k: int) -> dict[str, Any]:
        """``<arm>_r<rnd>_candidate<k>``: candidate ``k``'s finetuning and its selection estimate."""
        info = self._finetune(arm, rnd, policy_name, candidate=k)
        name = f"{arm}_r{rnd}_c{k}"
        return {"finetune": info, **self._candidate_estimate(name, self.policy(name), rnd)}

    def _select(self, arm: str, rnd: int, policy_name: str) -> dict[str, Any]:
        """``<arm>_r<rnd>_finetune`` with candidates: keep the candidate of the lowest selection estimate,
        or the starting policy where none is lower than its own estimate on the same episodes.
        """
        records = [self.run.metric(f"{arm}_r{rnd}_candidate{k}") for k in range(int(self.cfg.loop.finetune_candidates))]
        start = self._unit(f"{arm}_r{rnd}_start", functools.partial(
            self._candidate_estimate, policy_name, self.policy(policy_name), rnd))
        rates = [r["estimate"]["rate"] for r in records]
        best = min(range(len(rates)), key=rates.__getitem__)
        kept = best if rates[best] < start["estimate"]["rate"] else None
        source = self.run.checkpoint(f"policy_{arm}_r{rnd}_c{best}.pt") if kept is not None else None
        state = torch.load(source, weights_only=True) if source else self.policy(policy_name).state_dict()
        atomic_torch_save(state, self.run.checkpoint(f"policy_{arm}_r{rnd}.pt"))
        return {"candidates": [{"seed": r["finetune"]["seed"], "estimate": r["estimate"], "episodes": r["episodes"]}
                               for r in records],
                "start": {"policy": policy_name, "estimate": start["estimate"], "episodes": start["episodes"]},
                "kept": kept, **(records[kept]["finetune"] if kept is not None else {})}

    def _routing(self, final: str, crit_name: str) -> dict[str, Any]:
        """Routed failure rate per tau on validation seeds (uniform episodes); pick the best."""
        crit = self.criticality(crit_name)
        ev = self.cfg.eval
        taus = [float(t) for t in ev.routing_taus]
        rates = []
        for tau in taus:
            routed = RoutedPolicy(self.baseline(), self.policy(final), tau=tau)
            if int(ev.get("exact_episodes", 0)) > 0:  # the truth on validation seeds, not a 1,000-episode sample
                failed = self._exact_outcomes(routed, crit, self._seed("routing"), int(ev.routing_episodes))
            else:
                failed = self.episodes(routed, crit, mode="uniform", n=ev.routing_episodes,
                                       seed=self._seed("routing"), desc=f"routing tau={tau}").failed
            rates.append(failure_rate(failed).as_dict())
        return {"taus": taus, "rates": rates, "tau": taus[best_threshold(taus, [r["rate"] for r in rates])],
                "policy": final}

    # -- the loop ---------------------------------------------------------------------------
    def _unit(self, name: str, fn) -> dict[str, Any]:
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

    def _stopping_estimate(self, tag: str, record: dict[str, Any]) -> dict[str, Any]:
        """The estimate the guided arm's stopping rule reads: the value evaluator's where it runs (the
        classifier IS of ``<tag>_eval`` is off by orders of magnitude at rare rates; benchmarks/README.md).
        """
        if self.evaluator:
            return self.run.metric(f"{tag}_evaluator")["estimate"]
        return record["is"]

    @staticmethod
    def _worse_beyond(threshold: float, previous: dict[str, Any], current: dict[str, Any]) -> bool:
        """Whether a round's reduction ``1 - current / previous`` is below ``threshold`` even at the upper end
        of its 95% CI (the two estimates' CIs combined: :func:`~torchrl_crit.core.estimate.rate_ratio_interval`),
        so that a noisy estimate of a few failures does not end the arm.
        """
        if previous["rate"] <= 0:  # nothing to reduce: a reduction of 0
            return 0.0 < threshold
        _, ratio_low, _ = rate_ratio_interval(current, previous)
        return 1.0 - ratio_low < threshold  # the reduction's upper end: 1 - (the ratio's lower end)

    def _run_arm(self, arm: str, max_rounds: int) -> int:
        """The rounds of ``arm`` (guided: until the failure rate stops falling); returns how many ran."""
        policy_name, crit_name = "baseline", "r0"
        previous = self._stopping_estimate("baseline", self.run.metric("baseline_eval"))
        for rnd in range(1, max_rounds + 1):
            tag = f"{arm}_r{rnd}"
            self._unit(f"{tag}_collect", functools.partial(self._collect, arm, rnd, policy_name, crit_name))
            candidates = int(self.cfg.loop.get("finetune_candidates", 1))
            if candidates > 1:  # K finetunes, the one the value evaluator rates lowest (if below where it started)
                for k in range(candidates):
                    self._unit(f"{tag}_candidate{k}", functools.partial(self._candidate, arm, rnd, policy_name, k))
                self._unit(f"{tag}_finetune", functools.partial(self._select, arm, rnd, policy_name))
            else:
                self._unit(f"{tag}_finetune", functools.partial(self._finetune, arm, rnd, policy_name))
            # both arms' round-r policies are evaluated with the model the guided arm used in round r
            record = self._unit(f"{tag}_eval", functools.partial(self._evaluate_round, tag, rnd))
            if self.evaluator:
                self._unit(f"{tag}_evaluator", functools.partial(self._evaluator, f"{tag}_eval", tag,
                                                                 self.policy(tag), rnd))
            if arm == "guided":  # re-fit on the new policy's evaluation rollouts: uniform ones and (where
                # failures are rare, the only ones that fail) the IS episodes, guided by the previous model
                self._unit(f"{tag}_criticality", functools.partial(
                    self._refit_criticality, [f"{tag}_eval_uniform", f"{tag}_eval_guided"], rnd))
                crit_name = f"r{rnd}"
            policy_name = tag
            current = self._stopping_estimate(tag, record)
            stop = self._worse_beyond(float(self.cfg.loop.stop_threshold), previous, current)
            previous = current
            if arm == "guided" and rnd < max_rounds and stop:
                return rnd
        return max_rounds

    def run_all(self) -> Path:
        """Run (or resume) every unit; returns the report path."""
        cfg = self.cfg
        self._unit("baseline_mc", self._baseline_mc)
        self._unit("round0_collect", self._round0_collect)
        round0 = self._round0_topups()
        self._unit("round0_criticality", functools.partial(self._fit_criticality, round0, 0))
        self._unit("baseline_eval", lambda: self._evaluate("baseline_eval", self.baseline(), self.criticality("r0"),
                                                           self._seed("eval_is", 0)))
        if self.evaluator:
            self._unit("baseline_evaluator", functools.partial(self._evaluator, "baseline_eval", "baseline",
                                                               self.baseline(), 0))
        guided_rounds = self._run_arm("guided", cfg.loop.rounds)
        if cfg.loop.control_arm:  # the same rounds, steps and settings, collected uniformly
            self._run_arm("control", guided_rounds)
        final = f"guided_r{guided_rounds}"
        self._unit("routing", functools.partial(self._routing, final, f"r{guided_rounds}"))
        tau = self.run.metric("routing")["tau"]
        self._unit("routed_eval", lambda: self._evaluate(
            "routed_eval", RoutedPolicy(self.baseline(), self.policy(final), tau=tau),
            self.criticality(f"r{guided_rounds}"), self._seed("routed_eval")))
        from torchrl_crit.evolve.report import write_report

        report = write_report(self.run)
        self.run.mark_done("report", {"path": str(report)})
        return report


class OneClassRollouts(ValueError):
    """Rollouts whose episodes all fail or all succeed: no criticality model can be fitted on them."""


def _episode_failed(steps) -> torch.Tensor:
    """Per-episode outcome of saved rollouts (``episode`` ids 0..E-1)."""
    return episode_failed(steps["episode"], steps["next", "terminated"])


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "/"))
        else:
            out[key] = v
    return out
