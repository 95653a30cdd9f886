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
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torch import nn

from torchrl_crit.core.estimate import rate_ratio_interval
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.data.rollouts import EpisodeRecords
from torchrl_crit.evolve import candidates, evaluation, round0, rounds
from torchrl_crit.evolve.context import RunContext
from torchrl_crit.evolve.routing import routing
from torchrl_crit.modules import RoutedPolicy

__all__ = ["Evolve"]


class Evolve:
    """Run the loop of the module docstring from a composed config into a run directory.

    The units are the stages' functions of one :class:`~torchrl_crit.evolve.context.RunContext`
    (:attr:`context`); this class orders them: round 0, the guided arm's rounds until the failure
    rate stops falling, the control arm's as many rounds, routing, the report.

    Args:
        cfg: the composed recipe (see ``recipes/gym_force/config.yaml``).
        run_dir: the run directory.
        recipe_dir: folder the recipe's relative paths (the baseline) are resolved against.
        progress: show progress bars.
    """

    def __init__(self, cfg: DictConfig, run_dir: str | Path, *, recipe_dir: str | Path, progress: bool = True) -> None:
        self.context = RunContext(cfg, run_dir, recipe_dir=recipe_dir, progress=progress)
        self.cfg, self.run, self.domain = cfg, self.context.run, self.context.domain
        self.proposal, self.is_proposal = self.context.proposal, self.context.is_proposal

    @staticmethod
    def saved_recipe_dir(run_dir: str | Path) -> Path:
        """The recipe folder a run was started from (``recipe.json`` in its run directory)."""
        recipe_file = Path(run_dir) / "recipe.json"
        if not recipe_file.exists():
            raise FileNotFoundError(f"{run_dir} has no recipe.json: pass --recipe with the run's recipe")
        try:
            recipe_dir = json.loads(recipe_file.read_text())["recipe_dir"]
            if not isinstance(recipe_dir, str):
                raise TypeError("'recipe_dir' is not a path")
        except (ValueError, KeyError, TypeError) as err:
            from torchrl_crit.evolve.rundir import CorruptRunState

            raise CorruptRunState(f"{recipe_file} is damaged ({type(err).__name__}: {err}); crit-evolve writes it "
                                  'whole when a run starts. Ways on: write {"recipe_dir": "<the recipe folder>"} '
                                  "into it, or start a fresh --run-dir") from None
        return Path(recipe_dir)

    # -- what scripts read of a run ----------------------------------------------------------
    def baseline(self) -> nn.Module:
        """The recipe's baseline actor."""
        return self.context.artifacts.baseline()

    def policy(self, name: str) -> nn.Module:
        """The run's policy ``name`` (``baseline``, ``guided_r1``, ...)."""
        return self.context.artifacts.policy(name)

    def criticality(self, name: str) -> nn.Module:
        """The run's criticality model ``name`` (``r0``, ``r1``, ...)."""
        return self.context.artifacts.criticality(name)

    def episodes(self, policy: nn.Module, criticality: nn.Module, *, mode: str, n: int, seed: int, desc: str,
                 keep_steps: bool = False, explore: bool = False,
                 proposal: ProposalConfig | None = None) -> EpisodeRecords:
        """``n`` complete episodes of ``policy`` (:meth:`RunContext.episodes <torchrl_crit.evolve.context.RunContext.episodes>`)."""
        return self.context.episodes(policy, criticality, mode=mode, n=n, seed=seed, desc=desc, keep_steps=keep_steps,
                                     explore=explore, proposal=proposal)

    def merged_rollouts(self, arm: str, rnd: int) -> tuple[TensorDictBase, torch.Tensor]:
        """Rounds 0..``rnd`` of ``arm``'s saved rollouts merged (:func:`~torchrl_crit.evolve.rounds.merged_rollouts`)."""
        return rounds.merged_rollouts(self.context, arm, rnd)

    # -- the loop ---------------------------------------------------------------------------
    def _stopping_estimate(self, tag: str, record: dict[str, Any]) -> dict[str, Any]:
        """The estimate the guided arm's stopping rule reads: the value evaluator's where it runs (the
        classifier IS of ``<tag>_eval`` is off by orders of magnitude at rare rates; studies/evolve_effect/README.md).
        """
        if self.context.evaluator:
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
        ctx = self.context
        policy_name, crit_name = "baseline", "r0"
        previous = self._stopping_estimate("baseline", self.run.metric("baseline_eval"))
        for rnd in range(1, max_rounds + 1):
            tag = f"{arm}_r{rnd}"
            ctx.unit(f"{tag}_collect", functools.partial(rounds.collect, ctx, arm, rnd, policy_name, crit_name))
            num_candidates = self.context.loop.finetune_candidates
            if num_candidates > 1:  # K finetunes, the one the value evaluator rates lowest (if below where it started)
                for k in range(num_candidates):
                    ctx.unit(f"{tag}_candidate{k}", functools.partial(candidates.candidate, ctx, arm, rnd, policy_name, k))
                ctx.unit(f"{tag}_finetune", functools.partial(candidates.select, ctx, arm, rnd, policy_name))
            else:
                ctx.unit(f"{tag}_finetune", functools.partial(rounds.finetune_round, ctx, arm, rnd, policy_name))
            # both arms' round-r policies are evaluated with the model the guided arm used in round r
            record = ctx.unit(f"{tag}_eval", functools.partial(evaluation.evaluate_round, ctx, tag, rnd))
            if ctx.evaluator:
                ctx.unit(f"{tag}_evaluator", functools.partial(evaluation.evaluator, ctx, f"{tag}_eval", tag,
                                                               self.policy(tag), rnd))
            if arm == "guided":  # re-fit on the new policy's evaluation rollouts: uniform ones and (where
                # failures are rare, the only ones that fail) the IS episodes, guided by the previous model
                ctx.unit(f"{tag}_criticality", functools.partial(
                    round0.refit_criticality, ctx, [f"{tag}_eval_uniform", f"{tag}_eval_guided"], rnd))
                crit_name = f"r{rnd}"
            policy_name = tag
            current = self._stopping_estimate(tag, record)
            stop = self._worse_beyond(self.context.loop.stop_threshold, previous, current)
            previous = current
            if arm == "guided" and rnd < max_rounds and stop:
                return rnd
        return max_rounds

    def run_all(self) -> Path:
        """Run (or resume) every unit; returns the report path."""
        ctx = self.context
        ctx.unit("baseline_mc", functools.partial(round0.baseline_mc, ctx))
        ctx.unit("round0_collect", functools.partial(round0.round0_collect, ctx))
        round0_names = round0.round0_topups(ctx)
        ctx.unit("round0_criticality", functools.partial(round0.fit_criticality_round, ctx, round0_names, 0))
        ctx.unit("baseline_eval", lambda: evaluation.evaluate(ctx, "baseline_eval", self.baseline(),
                                                              self.criticality("r0"), ctx.seed("eval_is", 0)))
        if ctx.evaluator:
            ctx.unit("baseline_evaluator", functools.partial(evaluation.evaluator, ctx, "baseline_eval", "baseline",
                                                             self.baseline(), 0))
        guided_rounds = self._run_arm("guided", ctx.loop.rounds)
        if ctx.loop.control_arm:  # the same rounds, steps and settings, collected uniformly
            self._run_arm("control", guided_rounds)
        final = f"guided_r{guided_rounds}"
        ctx.unit("routing", functools.partial(routing, ctx, final, f"r{guided_rounds}"))
        tau = self.run.metric("routing")["tau"]
        ctx.unit("routed_eval", lambda: evaluation.evaluate(
            ctx, "routed_eval", RoutedPolicy(self.baseline(), self.policy(final), tau=tau),
            self.criticality(f"r{guided_rounds}"), ctx.seed("routed_eval")))
        from torchrl_crit.evolve.report import write_report

        report = write_report(self.run)
        self.run.mark_done("report", {"path": str(report)})
        return report
