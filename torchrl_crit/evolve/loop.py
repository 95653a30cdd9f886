"""The self-evolving loop: baseline, criticality, guided rounds vs a uniform control, routing.

Units (each resumable, see :class:`~torchrl_crit.evolve.rundir.RunDir`):

1. ``baseline_mc``: a large plain Monte Carlo run of the baseline (cross-check of IS);
2. ``round0_collect`` / ``round0_criticality``: uniform rollouts of the baseline, labels, the
   first criticality model (best validation AP);
3. ``baseline_eval``: IS evaluation with that model plus uniform episodes on shared seeds;
4. per arm (``guided``, ``control``) and round ``r``: ``collect`` (guided: the eps-mixture
   proposal; control: uniform), ``finetune`` (AWAC + BC from the previous round's policy on all
   rounds merged, transitions drawn by episode weight), ``eval`` (IS + shared-seed episodes);
   the guided arm re-fits the criticality model on the fresh uniform evaluation rollouts of its
   new policy (``criticality``); the control arm runs the same rounds, steps and settings;
5. ``routing``: the routed policy's failure rate for each tau on validation seeds, the best tau,
   then ``routed_eval``;
6. ``report``.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType
from torchrl.objectives.value.functional import reward2go
from tqdm.auto import tqdm

from torchrl_crit.core import keys
from torchrl_crit.core.estimate import failure_rate, paired_outcomes
from torchrl_crit.core.fit import FitConfig, fit_criticality, load_criticality, save_criticality
from torchrl_crit.core.io import atomic_torch_save, atomic_write_json
from torchrl_crit.core.proposal import ProposalConfig
from torchrl_crit.domains.base import PerturbationDomain
from torchrl_crit.evolve.rundir import RunDir
from torchrl_crit.modules import RoutedPolicy
from torchrl_crit.objectives import (
    AWACBCLoss,
    CrashHingeRepulsion,
    OfflinePPOLoss,
    task_weights_from_failures,
)
from torchrl_crit.rollouts import EpisodeRecords, collect_episodes
from torchrl_crit.samplers import EpisodeWeightSampler

__all__ = [
    "Evolve",
    "make_collector",
    "make_domain",
    "make_fit_config",
    "make_logger",
    "make_proposal",
]


# -- builders: each gets only its config group ----------------------------------------------
def _plain(value: Any) -> Any:
    """A config node as plain dicts / lists (a scalar as it is), for the dataclass configs."""
    return OmegaConf.to_container(value, resolve=True) if isinstance(value, DictConfig | ListConfig) else value


def make_domain(env: DictConfig, perturbation: DictConfig, criticality: DictConfig) -> PerturbationDomain:
    """The domain from the ``env``, ``perturbation`` and (labeling part of) ``criticality`` groups.

    ``env.domain`` picks it: ``"gym_force"`` (default; push forces on a gymnasium MuJoCo env) or
    ``"go2"`` (Go2 on terrain bumps; ``env.terrain`` overrides its env settings) or ``"maniskill"``
    (StackCube / PegInsertionSide under 3-D forces).
    """
    name = env.get("domain", "gym_force")
    if name == "gym_force":
        from torchrl_crit.domains.gym_force import GymForceConfig, GymForceDomain

        return GymForceDomain(GymForceConfig(
            env_id=env.env_id, body=env.body, force_scale=perturbation.force_scale,
            points_per_dim=perturbation.points_per_dim, horizon=env.horizon, last_k=criticality.last_k,
            negative_keep=criticality.negative_keep, cells_per_dim=perturbation.cells_per_dim,
        ))
    if name == "go2":
        from torchrl_crit.domains.go2 import Go2Config, Go2Domain

        terrain = OmegaConf.to_container(env.get("terrain", {}), resolve=True)
        for key in ("forward_range", "lateral_range", "radius_range", "height_range"):
            if key in perturbation:
                terrain[key] = list(perturbation[key])
        return Go2Domain(Go2Config(
            env=terrain, points_per_dim=perturbation.points_per_dim, last_k=criticality.last_k,
            negative_keep=criticality.negative_keep, parallel=bool(env.get("parallel", False)),
            cells_per_dim=_plain(perturbation.cells_per_dim),
        ))
    if name == "maniskill":
        from torchrl_crit.domains.maniskill import ManiSkillConfig, ManiSkillDomain

        scale = perturbation.force_scale
        return ManiSkillDomain(ManiSkillConfig(
            tasks=tuple(env.get("one_hot_tasks", env.tasks)), rollout_tasks=tuple(env.tasks), task=env.tasks[0],
            horizon=_plain(env.get("horizon", None)),
            force_scale=_plain(scale) if isinstance(scale, DictConfig) else float(scale),
            target=perturbation.get("target", "object"), points_per_dim=perturbation.points_per_dim,
            sim_backend=env.get("sim_backend", "cpu"), last_k=criticality.last_k,
            negative_keep=criticality.negative_keep,
        ))
    raise ValueError(f"env.domain={name!r} is not a known domain; use 'gym_force', 'go2' or 'maniskill'")


def make_collector(collector: DictConfig, make_env: Callable[[int], Any], policy: nn.Module, *,
                   total_frames: int, exploration_type: ExplorationType) -> Any:
    """A TorchRL collector for the ``collector`` group.

    ``backend: local`` -> ``torchrl.collectors.Collector`` over ``make_env(0)`` (a batched env of
    ``num_envs`` sub-envs); ``backend: ray`` -> ``torchrl.collectors.distributed.RayCollector``
    with ``ray.num_collectors`` remote collectors, collector ``i`` on ``make_env(i)`` (its own
    seed), batches stacked in a fixed collector order (``sync=True``) so that episodes can be
    stitched per env. Ray is started with ``ray.init_config`` unless it already runs (or
    connects to a cluster through ``ray.init_config.address``).
    """
    if collector.backend == "local":
        return Collector(make_env(0), policy, frames_per_batch=collector.frames_per_batch, total_frames=total_frames,
                         exploration_type=exploration_type)
    if collector.backend == "ray":
        import ray
        from torchrl.collectors.distributed import RayCollector

        ray_cfg = collector.ray
        init_config = OmegaConf.to_container(ray_cfg.init_config, resolve=True)
        if not ray.is_initialized():
            ray.init(**init_config)
        num = int(ray_cfg.num_collectors)
        return RayCollector(
            [functools.partial(make_env, i) for i in range(num)], policy,
            # RayCollector reads total_frames=-1 as "nothing to collect": use an unbounded count
            frames_per_batch=collector.frames_per_batch * num, total_frames=total_frames if total_frames > 0 else 2**62,
            num_collectors=num,
            sync=True, ray_init_config=init_config,
            remote_configs=OmegaConf.to_container(ray_cfg.remote_config, resolve=True),
            exploration_type=exploration_type, collector_kwargs={"device": "cpu", "storing_device": "cpu"},
        )
    raise ValueError(f"collector.backend={collector.backend!r}: use 'local' or 'ray'")


def make_loss(loss: DictConfig, actor: nn.Module, value: nn.Module, domain: PerturbationDomain,
              data: TensorDictBase, start: nn.Module, *,
              episode_id: torch.Tensor) -> tuple[nn.Module, dict[str, Any]]:
    """The finetuning objective of the ``loss`` group: ``type`` awac_bc (default) or offline_ppo.

    ``episode_id`` numbers the (time-ordered) episodes of ``data``. ``offline_ppo`` writes into
    ``data`` what it reads: ``action_log_prob`` (``log pi_old`` of the starting policy) and
    ``task_id``, and sets per-task weights from the episodes' failure rates.
    Returns the loss and a metadata dict (non-empty when ``data`` was changed).
    """
    kind = loss.get("type", "awac_bc")
    if kind == "awac_bc":
        lambda_aux = float(loss.get("lambda_aux", 0.0))
        return AWACBCLoss(actor, value, lambda_aw=loss.lambda_aw, lambda_bc=loss.lambda_bc, lambda_v=loss.lambda_v,
                          beta=loss.beta, filter_crashes=bool(loss.get("filter_crashes", False)), lambda_aux=lambda_aux,
                          aux_loss=CrashHingeRepulsion(actor, margin=float(loss.get("hinge_margin", 0.5)))
                          if lambda_aux > 0 else None), {}
    if kind != "offline_ppo":
        raise ValueError(f"loss.type must be 'awac_bc' or 'offline_ppo', got {kind!r}")
    with torch.no_grad():
        log_prob = torch.cat([start.get_dist(chunk.copy()).log_prob(chunk["action"]).reshape(chunk.numel(), -1).sum(-1)
                              for chunk in data.split(65536)])
    data["action_log_prob"] = log_prob
    data["task_id"] = domain.task_ids(data["observation"])
    episode_start = torch.ones(data.numel(), dtype=torch.bool)
    episode_start[1:] = episode_id[1:] != episode_id[:-1]  # time-ordered episodes: a new id starts one
    episode_index = torch.cumsum(episode_start.long(), 0) - 1
    failed = torch.zeros(int(episode_index[-1]) + 1).index_reduce_(
        0, episode_index, data["next", "terminated"].reshape(-1).float(), "amax")
    weights = (task_weights_from_failures(failed, data["task_id"][episode_start], domain.num_tasks,
                                          floor=float(loss.get("task_weight_floor", 0.1)))
               if loss.get("task_weights", True) else torch.ones(domain.num_tasks))
    loss_fn = OfflinePPOLoss(actor, value, clip_epsilon=float(loss.get("clip_epsilon", 0.2)),
                             lambda_bc=float(loss.lambda_bc), lambda_v=float(loss.lambda_v), task_weights=weights)
    return loss_fn, {"task_weights": weights.tolist()}


def make_proposal(perturbation: DictConfig) -> ProposalConfig:
    """The guided proposal of the ``perturbation`` group."""
    return ProposalConfig(**OmegaConf.to_container(perturbation.proposal))


def make_fit_config(criticality: DictConfig, seed: int) -> FitConfig:
    """Criticality training settings of the ``criticality`` group."""
    return FitConfig(**OmegaConf.to_container(criticality.fit), seed=seed, progress=False)


def make_logger(logger: DictConfig, run_dir: Path) -> Any:
    """A TorchRL logger (``csv`` by default) writing under the run directory."""
    from torchrl.record.loggers import get_logger

    return get_logger(logger.backend, logger_name=str(run_dir / "logs"), experiment_name="evolve")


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
        self.run = RunDir(run_dir)
        self.recipe_dir = Path(recipe_dir)
        self.progress = progress
        self.domain = make_domain(cfg.env, cfg.perturbation, cfg.criticality)
        self.proposal = make_proposal(cfg.perturbation)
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
                 desc: str, keep_steps: bool = False, explore: bool = False) -> EpisodeRecords:
        """``n`` complete episodes; evaluation acts deterministically, collection (``explore``) samples."""
        domain, proposal = self.domain, self.proposal

        def make_env(worker: int) -> Any:
            return domain.make_env(criticality, mode=mode, proposal=proposal, seed=seed + 1009 * worker,
                                   num_envs=self.cfg.collector.num_envs)

        exploration = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        torch.manual_seed(seed)
        return collect_episodes(
            lambda total: make_collector(self.cfg.collector, make_env, policy, total_frames=total,
                                         exploration_type=exploration),
            n, self.domain.failed, keep_steps=keep_steps, progress=self.progress, desc=desc)

    def _evaluate(self, unit: str, policy: nn.Module, criticality: nn.Module, seed: int) -> dict[str, Any]:
        """IS estimate plus uniform episodes on the shared evaluation seeds (saved per episode)."""
        ev = self.cfg.eval
        guided = self.episodes(policy, criticality, mode="guided", n=ev.is_episodes, seed=seed, desc=f"{unit} IS")
        paired = self.episodes(policy, criticality, mode="uniform", n=ev.paired_episodes,
                               seed=self.cfg.seed + 7_000, desc=f"{unit} MC", keep_steps=True)
        self.run.save_tensors(unit, {"is_failed": guided.failed, "is_log_weight": guided.log_weight,
                                     "mc_failed": paired.failed})
        self.run.save_rollouts(f"{unit}_uniform", paired.steps)
        is_est = failure_rate(guided.failed, guided.log_weight, seed=seed)
        mc_est = failure_rate(paired.failed)
        out = {"is": is_est.as_dict(), "mc": mc_est.as_dict()}
        if self.domain.num_tasks > 1 and paired.steps is not None:
            first = paired.steps[paired.steps["step"] == 0]  # one row per episode, in episode order
            task = self.domain.task_ids(first["observation"])
            out["mc_per_task"] = {name: failure_rate(paired.failed[task == k]).as_dict()
                                  for k, name in enumerate(self.domain.task_names) if bool((task == k).any())}
        if self.run.is_done("baseline_eval") or unit == "baseline_eval":
            base = paired.failed if unit == "baseline_eval" else self.run.load_tensors("baseline_eval")["mc_failed"]
            n = min(len(base), len(paired.failed))
            out["paired_vs_baseline"] = paired_outcomes(base[:n], paired.failed[:n]).as_dict()
        return out

    def _fit_criticality(self, steps, failed: torch.Tensor, name: str, seed: int) -> dict[str, Any]:
        labels = self.domain.labeling(steps["episode"], steps["step"], failed.long())
        inputs = self.domain.criticality_inputs(steps)[labels.step_index]
        torch.manual_seed(seed)
        model = self.domain.make_criticality_model(_hidden(self.cfg.criticality))
        result = fit_criticality(model, inputs, labels.label, config=make_fit_config(self.cfg.criticality, seed))
        save_criticality(result.model, self.run.checkpoint(f"criticality_{name}.pt"),
                         metadata={k: float(v) for k, v in result.val_metrics.items()})
        self.run.save_tensors(f"criticality_{name}_val", {"labels": torch.as_tensor(result.val_labels),
                                                           "probs": torch.as_tensor(result.val_probs)})
        return {"val": result.val_metrics, "best_epoch": result.best_epoch, "samples": int(labels.label.numel()),
                "positives": int(labels.label.sum())}

    def _finetune(self, start: nn.Module, arm: str, rnd: int, seed: int) -> tuple[nn.Module, dict[str, Any]]:
        """AWAC + BC from ``start`` on rounds 0..rnd of ``arm`` merged, drawn by episode weight."""
        lc, oc = self.cfg.loss, self.cfg.optim
        names = ["round0"] + [f"{arm}_r{i}" for i in range(1, rnd + 1)]
        parts = []
        for name in names:
            steps = self.run.load_rollouts(name).to_tensordict()
            parts.append(steps.select("observation", "action", "episode", "step", ("next", "terminated"),
                                      ("next", "done"), keys.EPISODE_FINAL_LOG_WEIGHT))
        data = torch.cat(parts)
        # sparse reward: -1 at a failure; returns-to-go per episode with discount gamma
        terminated = data["next", "terminated"].reshape(-1).float()
        episode_id = torch.cat([p["episode"] + 1_000_000 * i for i, p in enumerate(parts)])
        data["value_target"] = self._returns(episode_id, terminated * lc.failure_reward, lc.gamma).unsqueeze(-1)
        data["crash"] = self._crash_steps(episode_id, terminated, int(lc.get("crash_steps", 0)))
        low, high = self.domain.action_low, self.domain.action_high  # TanhNormal log-prob is -inf at the bounds
        data["action"] = data["action"].clamp(low + 1e-3 * (high - low), high - 1e-3 * (high - low))
        torch.manual_seed(seed)
        actor = copy.deepcopy(start)
        value = self.domain.make_value(tuple(self.cfg.env.actor_hidden))
        loss_fn, extra = make_loss(lc, actor, value, self.domain, data, start, episode_id=episode_id)
        scratch = self.run.path / "rollouts" / f".buffer_{arm}_r{rnd}"
        shutil.rmtree(scratch, ignore_errors=True)  # left over by a run killed mid-training
        storage = LazyMemmapStorage(data.numel(), scratch_dir=scratch)
        rb = TensorDictReplayBuffer(storage=storage, sampler=EpisodeWeightSampler(), batch_size=oc.batch_size,
                                    generator=torch.Generator().manual_seed(seed))
        rb.extend(data)
        optim = torch.optim.Adam(loss_fn.parameters(), lr=oc.lr)
        history = []
        for step in tqdm(range(oc.steps), desc=f"finetune {arm} r{rnd}", disable=not self.progress, leave=False):
            out = loss_fn(rb.sample())
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            optim.zero_grad()
            total.backward()
            optim.step()
            if step % 50 == 0 or step == oc.steps - 1:
                history.append({"step": step, "loss_policy": out["loss_policy"].item(),
                                "loss_value": out["loss_value"].item()})
                self.logger.log_scalar(f"{arm}/r{rnd}/loss_policy", out["loss_policy"].item(), step=step)
        shutil.rmtree(scratch, ignore_errors=True)
        return actor, {"transitions": int(data.numel()), "history": history, **extra}

    @staticmethod
    def _crash_steps(episode_id: torch.Tensor, terminated: torch.Tensor, k: int) -> torch.Tensor:
        """Flag the last ``k`` transitions of every failed episode (those that led to the crash)."""
        crash = torch.zeros(episode_id.numel(), dtype=torch.bool)
        if k <= 0:
            return crash
        for end in torch.nonzero(terminated > 0).reshape(-1).tolist():
            start = end
            while start > 0 and end - start + 1 < k and episode_id[start - 1] == episode_id[end]:
                start -= 1
            crash[start:end + 1] = True
        return crash

    @staticmethod
    def _returns(episode_id: torch.Tensor, reward: torch.Tensor, gamma: float) -> torch.Tensor:
        """Discounted return-to-go per step of time-ordered episodes (TorchRL's ``reward2go``)."""
        last = torch.ones_like(episode_id, dtype=torch.bool)
        last[:-1] = episode_id[1:] != episode_id[:-1]  # an episode ends where the id changes
        return reward2go(reward.unsqueeze(-1), last.unsqueeze(-1), gamma, time_dim=-2).reshape(-1)

    # -- the loop ---------------------------------------------------------------------------
    def _unit(self, name: str, fn) -> dict[str, Any]:
        if self.run.is_done(name):
            return self.run.metric(name)
        metrics = fn()
        self.run.mark_done(name, metrics)
        for key, value in _flatten(metrics).items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self.logger.log_scalar(f"{name}/{key}", value)
        return self.run.metric(name)

    def run_all(self) -> Path:
        """Run (or resume) every unit; returns the report path."""
        cfg, seed = self.cfg, int(self.cfg.seed)
        baseline = self.baseline()
        placeholder = self.domain.make_criticality_model(_hidden(cfg.criticality)).eval()

        def baseline_mc():
            rec = self.episodes(baseline, placeholder, mode="uniform", n=cfg.eval.mc_episodes, seed=seed + 1,
                                desc="baseline MC")
            self.run.save_tensors("baseline_mc", {"failed": rec.failed})
            return {"mc": failure_rate(rec.failed).as_dict()}

        def round0_collect():
            rec = self.episodes(baseline, placeholder, mode="uniform", n=cfg.loop.round0_episodes, seed=seed + 2,
                                desc="round 0", keep_steps=True, explore=True)
            self.run.save_rollouts("round0", rec.steps)
            return {"episodes": len(rec), "failures": int(rec.failed.sum())}

        def round0_criticality():
            steps = self.run.load_rollouts("round0").to_tensordict()
            failed = self._episode_failed(steps)
            return self._fit_criticality(steps, failed, "r0", seed)

        self._unit("baseline_mc", baseline_mc)
        self._unit("round0_collect", round0_collect)
        self._unit("round0_criticality", round0_criticality)
        self._unit("baseline_eval", lambda: self._evaluate("baseline_eval", baseline, self.criticality("r0"), seed + 3))

        arms = ["guided", "control"] if cfg.loop.control_arm else ["guided"]
        rounds_run = {}
        for arm in arms:
            policy_name, crit_name = "baseline", "r0"
            previous_rate = self.run.metric("baseline_eval")["is"]["rate"]
            max_rounds = cfg.loop.rounds if arm == "guided" else rounds_run.get("guided", cfg.loop.rounds)
            for rnd in range(1, max_rounds + 1):
                tag = f"{arm}_r{rnd}"
                policy = self.policy(policy_name)
                crit = self.criticality(crit_name)
                mode = "guided" if arm == "guided" else "uniform"

                def collect(policy=policy, crit=crit, mode=mode, tag=tag, rnd=rnd):
                    rec = self.episodes(policy, crit, mode=mode, n=cfg.loop.episodes_per_round,
                                        seed=seed + 100 * rnd + (0 if mode == "guided" else 50), desc=tag,
                                        keep_steps=True, explore=True)
                    self.run.save_rollouts(tag, rec.steps)
                    return {"episodes": len(rec), "failures": int(rec.failed.sum()),
                            "log_weight_mean": float(rec.log_weight.mean())}

                def finetune(policy=policy, arm=arm, rnd=rnd, tag=tag):
                    actor, info = self._finetune(policy, arm, rnd, seed + rnd)
                    atomic_torch_save(actor.state_dict(), self.run.checkpoint(f"policy_{tag}.pt"))
                    return info

                self._unit(f"{tag}_collect", collect)
                self._unit(f"{tag}_finetune", finetune)
                # both arms' round-r policies are evaluated with the model the guided arm used in round r
                eval_crit = self.criticality(f"r{rnd - 1}")
                record = self._unit(f"{tag}_eval", lambda tag=tag, c=eval_crit, rnd=rnd: self._evaluate(
                    f"{tag}_eval", self.policy(tag), c, seed + 10 * rnd + 3))
                if arm == "guided":
                    def refit(tag=tag, rnd=rnd):
                        steps = self.run.load_rollouts(f"{tag}_eval_uniform").to_tensordict()
                        return self._fit_criticality(steps, self._episode_failed(steps), f"r{rnd}", seed + rnd)

                    self._unit(f"{tag}_criticality", refit)
                    crit_name = f"r{rnd}"
                policy_name = tag
                rate = record["is"]["rate"]
                reduction = (previous_rate - rate) / previous_rate if previous_rate > 0 else 0.0
                previous_rate = rate
                if arm == "guided" and rnd < max_rounds and reduction < cfg.loop.stop_threshold:
                    rounds_run["guided"] = rnd
                    break
            rounds_run.setdefault(arm, max_rounds)

        final = f"guided_r{rounds_run['guided']}"
        self._unit("routing", lambda: self._routing(final, seed))
        tau = self.run.metric("routing")["tau"]
        self._unit("routed_eval", lambda: self._evaluate(
            "routed_eval", RoutedPolicy(self.baseline(), self.policy(final), tau=tau),
            self.criticality(f"r{rounds_run['guided']}"), seed + 999))
        from torchrl_crit.evolve.report import write_report

        report = write_report(self.run)
        self.run.mark_done("report", {"path": str(report)})
        return report

    @staticmethod
    def _episode_failed(steps) -> torch.Tensor:
        episodes = int(steps["episode"].max()) + 1
        term = steps["next", "terminated"].reshape(-1).float()
        return torch.zeros(episodes).index_add_(0, steps["episode"].long(), term) > 0

    def _routing(self, final: str, seed: int) -> dict[str, Any]:
        """Routed failure rate per tau on validation seeds (uniform episodes); pick the best."""
        crit = self.criticality(final.replace("guided_", ""))
        rates = []
        for tau in self.cfg.eval.routing_taus:
            routed = RoutedPolicy(self.baseline(), self.policy(final), tau=float(tau))
            rec = self.episodes(routed, crit, mode="uniform", n=self.cfg.eval.routing_episodes, seed=seed + 5_000,
                                desc=f"routing tau={tau}")
            rates.append(failure_rate(rec.failed).as_dict())
        best = min(range(len(rates)), key=lambda i: (rates[i]["rate"], i))
        return {"taus": [float(t) for t in self.cfg.eval.routing_taus], "rates": rates,
                "tau": float(self.cfg.eval.routing_taus[best]), "policy": final}


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "/"))
        else:
            out[key] = v
    return out


def _hidden(criticality: DictConfig) -> tuple[int, ...] | None:
    """Hidden widths of the criticality group (``null``: the domain's preset)."""
    hidden = criticality.get("hidden", None)
    return tuple(hidden) if hidden is not None else None
