"""Typed schemas of the ``crit-evolve`` groups that every recipe shares, checked before any work.

Each group is a dataclass merged under OmegaConf's structured-config rules (wrong types and
unknown keys are refused by OmegaConf) and then built, so that ``__post_init__`` checks ranges:
``loop``, ``eval``, ``evaluation``, ``collector``, ``optim``, ``logger`` and ``loss`` (one schema per
``loss.type``). :func:`validate_recipe_config` also refuses top-level keys that are no group of
the recipe (``+no_such_group=x``), and builds the domain from the domain groups (``env``,
``perturbation``, ``criticality``), whose config dataclasses check them; no env is made.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["AWRBCLossSchema", "CollectorSchema", "EvalSchema", "EvaluationSchema", "FailureCriticBCLossSchema",
           "LoggerSchema",
           "LoopSchema", "OfflinePPOLossSchema", "OptimSchema", "RecipeConfigError", "group_config",
           "validate_recipe_config"]


class RecipeConfigError(ValueError):
    """A recipe setting that is wrong: the key, the value and what is allowed."""


def _whole(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise RecipeConfigError(f"{name}={value!r}: must be a whole number >= {low}")


@dataclass
class LoopSchema:
    """``loop``: rounds of the guided and control arms."""

    rounds: int = 2
    round0_episodes: int = 600
    episodes_per_round: int = 300
    stop_threshold: float = -1.0    # DEVIATION: the guided arm stops when a round's reduction is below this at the
                                    # upper end of its 95% CI (the paper reads the point estimate)
    control_arm: bool = True
    finetune_candidates: int = 1    # NOT IN THE PAPER where > 1: finetunes per round and arm, the one the value
                                    # evaluator rates lowest kept (the starting policy where none is lower)
    candidate_episodes: int | None = None  # selection episodes per candidate (None: the evaluator's cap)

    def __post_init__(self) -> None:
        _whole("loop.rounds", self.rounds, 0)
        _whole("loop.round0_episodes", self.round0_episodes, 1)
        _whole("loop.episodes_per_round", self.episodes_per_round, 1)
        _whole("loop.finetune_candidates", self.finetune_candidates, 1)
        if self.finetune_candidates > 100:  # the seed table gives each round 100 candidate seeds
            raise RecipeConfigError(f"loop.finetune_candidates={self.finetune_candidates}: at most 100 per round")
        if self.candidate_episodes is not None:
            _whole("loop.candidate_episodes", self.candidate_episodes, 1)


@dataclass
class EvalSchema:
    """``eval``: evaluation sizes of every policy (``exact_*``: domains with exact outcomes)."""

    is_episodes: int = 200
    paired_episodes: int = 200
    mc_episodes: int = 600
    routing_taus: list[float] = field(default_factory=lambda: [0.0, 0.5, 0.8])
    routing_episodes: int = 100
    exact_episodes: int = 0
    exact_routed_episodes: int | None = None  # a routed policy's exact episodes (None: exact_episodes)
    evaluator: bool = False         # crit-eval's value-criticality estimate of every policy (the evaluation group)
    evaluator_refit: bool = False   # fit V per policy (False: the baseline's V proposes for every policy)
    evaluator_max_episodes: int | None = None  # the evaluator's episode cap per policy (None: evaluation.max_episodes)
    reference: str | None = None    # a stored MC reference JSON of the baseline, or a folder of them (the one of the
                                    # run's regime, if any), relative to the recipe folder
    is_proposal: dict[str, Any] | None = None  # ProposalConfig fields replacing perturbation.proposal's for the IS
                                    # evaluation episodes only (e.g. {deviation_steps: 150, guard_threshold: null}: one
                                    # deviation per episode, bounded weights); None: the collection proposal (the paper)

    def __post_init__(self) -> None:
        if self.evaluator_refit and not self.evaluator:
            raise RecipeConfigError("eval.evaluator_refit=true needs eval.evaluator=true")
        if self.reference and not self.evaluator:
            raise RecipeConfigError("eval.reference is shown beside the evaluator's estimate: set eval.evaluator=true "
                                    "or eval.reference=null")
        if self.evaluator_max_episodes is not None and not self.evaluator:
            raise RecipeConfigError("eval.evaluator_max_episodes caps the evaluator's episodes: set eval.evaluator=true "
                                    "or eval.evaluator_max_episodes=null")
        for name in ("is_episodes", "paired_episodes", "routing_episodes"):
            _whole(f"eval.{name}", getattr(self, name), 1)
        if self.evaluator_max_episodes is not None:
            _whole("eval.evaluator_max_episodes", self.evaluator_max_episodes, 1)
        if self.exact_routed_episodes is None:
            self.exact_routed_episodes = self.exact_episodes
        for name in ("mc_episodes", "exact_episodes", "exact_routed_episodes"):
            _whole(f"eval.{name}", getattr(self, name), 0)
        taus = list(self.routing_taus)
        if not taus or any(not 0.0 <= float(t) <= 1.0 for t in taus):
            raise RecipeConfigError(f"eval.routing_taus={taus}: must be a non-empty list of thresholds in [0, 1]")


@dataclass
class EvaluationSchema:
    """``evaluation``: ``crit-eval``'s settings (and the loop's ``evaluator`` units'); ``proposal`` and ``fit``
    are checked by :class:`~torchrl_crit.core.proposal.ProposalConfig` / ``ValueFitConfig`` when built.
    """

    rel_half_width: float = 0.2
    confidence: float = 0.95
    min_failures: int = 10
    max_episodes: int = 100_000
    min_episodes: int = 0  # episodes before the rule may stop (a pilot budget set beforehand; 0: none)
    batch: int = 100
    hidden: list[int] | None = None
    proposal: dict[str, Any] = field(default_factory=dict)
    fit: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.rel_half_width > 0:
            raise RecipeConfigError(f"evaluation.rel_half_width={self.rel_half_width}: must be > 0")
        if not 0.0 < self.confidence < 1.0:
            raise RecipeConfigError(f"evaluation.confidence={self.confidence}: must lie in (0, 1)")
        _whole("evaluation.min_failures", self.min_failures, 0)
        _whole("evaluation.max_episodes", self.max_episodes, 1)
        _whole("evaluation.min_episodes", self.min_episodes, 0)
        if self.min_episodes > self.max_episodes:
            raise RecipeConfigError(f"evaluation.min_episodes={self.min_episodes} exceeds evaluation.max_episodes="
                                    f"{self.max_episodes}: the cap would stop every run first")
        _whole("evaluation.batch", self.batch, 1)


@dataclass
class CollectorSchema:
    """``collector``: local (one batched env) or Ray (remote collectors)."""

    backend: str = "local"
    num_envs: int = 1
    frames_per_batch: int = 200
    action_noise: float = 0.0
    ray: Any = None

    def __post_init__(self) -> None:
        if self.backend not in ("local", "ray"):
            raise RecipeConfigError(f"collector.backend={self.backend!r}: must be 'local' or 'ray'")
        _whole("collector.num_envs", self.num_envs, 1)
        _whole("collector.frames_per_batch", self.frames_per_batch, 1)
        if not self.action_noise >= 0:
            raise RecipeConfigError(f"collector.action_noise={self.action_noise!r}: the std of the additive action "
                                    "noise (in units of the action range's half-width) must be >= 0; 0 turns it off")


@dataclass
class OptimSchema:
    """``optim``: the finetuning optimiser."""

    lr: float = 3e-4
    steps: int = 1000
    batch_size: int = 256
    critic_warmup: int = 0

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise RecipeConfigError(f"optim.lr={self.lr!r}: must be > 0")
        _whole("optim.steps", self.steps, 0)
        _whole("optim.batch_size", self.batch_size, 1)
        _whole("optim.critic_warmup", self.critic_warmup, 0)
        if self.critic_warmup > self.steps:
            raise RecipeConfigError(f"optim.critic_warmup={self.critic_warmup} exceeds optim.steps={self.steps}")


def _gamma(value: float) -> None:
    if not 0.0 < value <= 1.0:
        raise RecipeConfigError(f"loss.gamma={value!r}: must lie in (0, 1]")


def _non_negative(schema: Any, *names: str) -> None:
    """``loss.<name> >= 0`` for each name: the weights of a loss's terms (the objectives' own bound)."""
    for name in names:
        if getattr(schema, name) < 0:
            raise RecipeConfigError(f"loss.{name}={getattr(schema, name)!r}: must be >= 0")


@dataclass
class AWRBCLossSchema:
    """``loss`` with ``type: awr_bc`` (:class:`~torchrl_crit.AWRBCLoss`)."""

    type: str = "awr_bc"
    lambda_aw: float = 1.0
    lambda_bc: float = 1.0
    lambda_v: float = 1.0
    beta: float = 1.0
    gamma: float = 0.99
    failure_reward: float = -1.0
    filter_crashes: bool = False
    crash_steps: int = 4
    lambda_aux: float = 0.0
    hinge_margin: float = 0.5

    def __post_init__(self) -> None:
        _gamma(self.gamma)
        if not self.beta > 0:
            raise RecipeConfigError(f"loss.beta={self.beta!r}: the advantage temperature must be > 0")
        _non_negative(self, "lambda_aw", "lambda_bc", "lambda_v", "lambda_aux")
        if not self.hinge_margin > 0:  # CrashHingeRepulsion's own bound (a zero margin repels nothing)
            raise RecipeConfigError(f"loss.hinge_margin={self.hinge_margin!r}: must be > 0")
        _whole("loss.crash_steps", self.crash_steps, 0)


@dataclass
class FailureCriticBCLossSchema:
    """``loss`` with ``type: failure_critic_bc`` (:class:`~torchrl_crit.objectives.FailureCriticBCLoss`)."""

    type: str = "failure_critic_bc"
    lambda_q: float = 1.0
    lambda_bc: float = 0.001
    log_failure: bool = False
    normalize: bool = True
    inverting_gradients: bool = False
    candidate_samples: int | None = None
    candidate_uniform_share: float = 0.5
    qvalue_hidden: list[int] = field(default_factory=lambda: [64, 64])
    target_update_interval: int = 50
    sampling: str = "uniform"
    failure_reward: float = -1.0
    gamma: float = 0.99

    def __post_init__(self) -> None:
        _gamma(self.gamma)
        if self.lambda_q < 0 or self.lambda_bc < 0:
            raise RecipeConfigError(f"loss.lambda_q={self.lambda_q!r}, loss.lambda_bc={self.lambda_bc!r}: must be >= 0")
        _whole("loss.target_update_interval", self.target_update_interval, 1)
        if self.candidate_samples is not None:
            _whole("loss.candidate_samples", self.candidate_samples, 1)
        if not 0.0 <= self.candidate_uniform_share < 1.0:
            raise RecipeConfigError(f"loss.candidate_uniform_share={self.candidate_uniform_share!r}: must be in [0, 1) "
                                    "(0: draw from P itself)")
        if self.sampling not in ("uniform", "episode_weight"):
            raise RecipeConfigError(f"loss.sampling={self.sampling!r}: must be 'uniform' or 'episode_weight'")
        if not self.qvalue_hidden or any(isinstance(w, bool) or int(w) < 1 for w in self.qvalue_hidden):
            raise RecipeConfigError(f"loss.qvalue_hidden={list(self.qvalue_hidden)}: a non-empty list of widths >= 1")


@dataclass
class OfflinePPOLossSchema:
    """``loss`` with ``type: offline_ppo`` (:class:`~torchrl_crit.OfflinePPOLoss`)."""

    type: str = "offline_ppo"
    clip_epsilon: float = 0.2
    lambda_bc: float = 1.0
    lambda_v: float = 1.0
    task_weights: bool = True
    task_weight_floor: float = 0.1
    gamma: float = 0.95
    failure_reward: float = -1.0

    def __post_init__(self) -> None:
        _gamma(self.gamma)
        if not 0.0 < self.clip_epsilon < 1.0:  # OfflinePPOLoss's own bound: a ratio clip of 1 +- eps, eps < 1
            raise RecipeConfigError(f"loss.clip_epsilon={self.clip_epsilon!r}: must lie in (0, 1)")
        if not 0.0 <= self.task_weight_floor <= 1.0:
            raise RecipeConfigError(f"loss.task_weight_floor={self.task_weight_floor!r}: must lie in [0, 1]")
        _non_negative(self, "lambda_bc", "lambda_v")


LOSS_SCHEMAS: dict[str, type] = {"awr_bc": AWRBCLossSchema, "failure_critic_bc": FailureCriticBCLossSchema,
                                 "offline_ppo": OfflinePPOLossSchema}


@dataclass
class LoggerSchema:
    """``logger``: a TorchRL logger backend (``torchrl.record.loggers.get_logger``)."""

    backend: str = "csv"

    def __post_init__(self) -> None:
        if self.backend not in ("csv", "tensorboard", "wandb", "mlflow"):
            raise RecipeConfigError(f"logger.backend={self.backend!r}: one of csv, tensorboard, wandb, mlflow")


SCHEMAS: dict[str, type] = {"loop": LoopSchema, "eval": EvalSchema, "collector": CollectorSchema,
                            "optim": OptimSchema, "logger": LoggerSchema, "evaluation": EvaluationSchema}


def _schema(group: str, node: Any) -> type:
    """The schema of ``group`` (``loss``: the one of its ``type``; ``awac_bc``, older run configs' name, is ``awr_bc``)."""
    if group != "loss":
        return SCHEMAS[group]
    kind = node.get("type", "awr_bc") if hasattr(node, "get") else getattr(node, "type", "awr_bc")
    kind = "awr_bc" if kind == "awac_bc" else kind
    if kind not in LOSS_SCHEMAS:
        raise RecipeConfigError(f"loss.type={kind!r}: one of {sorted(LOSS_SCHEMAS)}")
    return LOSS_SCHEMAS[kind]


def group_config(group: str, node: Any) -> Any:
    """The typed config of a shared group: its schema's dataclass, defaults filled in and ranges checked.

    What the builders of :mod:`torchrl_crit.evolve` receive, so that every default lives once, in the
    dataclass. A dataclass of the group's schema is returned as it is.

    Args:
        group: a key of :data:`SCHEMAS` or ``"loss"``.
        node: the group's config (a ``DictConfig``, a dict) or its dataclass.

    Raises:
        RecipeConfigError: naming the key, the value and what is allowed.

    Examples:
        >>> group_config("optim", {"steps": 10}).lr
        0.0003
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from torchrl_crit.config.domain_schema import merge_error_message

    schema = _schema(group, node)
    if isinstance(node, schema):
        return node
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), node))  # __post_init__: the ranges
    except RecipeConfigError:
        raise
    except OmegaConfBaseException as err:
        raise RecipeConfigError(merge_error_message(group, schema, err)) from None


def _recipe_keys(recipe_dir: Path) -> set[str]:
    """Top-level keys a recipe may hold: its groups (folders and defaults) and its own keys."""
    from omegaconf import OmegaConf

    raw = OmegaConf.load(recipe_dir / "config.yaml")
    keys = {k for k in raw if k not in ("defaults", "hydra")}
    for entry in raw.get("defaults", []):
        if isinstance(entry, str):
            keys.add(entry)
        else:
            keys.update(str(k).removeprefix("override ") for k in entry)
    keys.update(p.name for p in recipe_dir.iterdir() if p.is_dir())
    keys.discard("_self_")
    return keys | {"seed"}


def validate_recipe_config(cfg: Any, recipe_dir: str | Path, *, build_domain: bool = True) -> None:
    """Check the composed config of ``recipe_dir`` before anything runs or is written.

    Args:
        cfg: the composed config.
        recipe_dir: the recipe folder (its groups are the allowed top-level keys).
        build_domain: also build the domain, the proposal and the criticality fit settings from
            the ``env`` / ``perturbation`` / ``criticality`` groups (their dataclasses check them;
            no env is made).

    Raises:
        RecipeConfigError: naming the key, the value and what is allowed.
    """
    from omegaconf.errors import OmegaConfBaseException

    allowed = _recipe_keys(Path(recipe_dir))
    unknown = sorted(set(cfg) - allowed)
    if unknown:
        raise RecipeConfigError(f"{unknown}: no such group or setting in recipe {Path(recipe_dir).name} "
                                f"(it has {sorted(allowed)}); a group is chosen with group=option")
    seed = cfg.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:  # the seed table adds offsets to it
        raise RecipeConfigError(f"seed={seed!r}: must be a whole number >= 0 (e.g. seed=1)")
    for group in (*SCHEMAS, "loss"):
        if group in cfg:
            group_config(group, cfg[group])
    from torchrl_crit.config.groups import (
        hidden_widths,
        make_evaluation_proposal,
        make_fit_config,
        make_proposal,
        make_value_fit_config,
    )
    from torchrl_crit.config.registry import domain_groups, make_domain

    if build_domain and all(group in cfg for group in ("env", "perturbation", "criticality")):
        try:
            env, perturbation, criticality = domain_groups(cfg.env, cfg.perturbation, cfg.criticality)  # typed once
            domain = make_domain(env, perturbation, criticality)
            if "proposal" in cfg.perturbation:
                proposals = [make_proposal(cfg.perturbation)]
                if "eval" in cfg and cfg.eval.get("is_proposal"):
                    proposals.append(make_proposal(cfg.perturbation, cfg.eval.is_proposal))
                if getattr(domain, "partition", None) is not None:  # drawn two-stage by the loop's collectors
                    from torchrl_crit.core.two_stage import check_two_stage_config

                    for proposal in proposals:
                        check_two_stage_config(proposal)
            make_fit_config(criticality, 0)
            domain.make_criticality_model(hidden_widths(criticality))  # the network's own width rule
        except (ValueError, TypeError, KeyError, AttributeError, OmegaConfBaseException) as err:
            raise RecipeConfigError(f"the env / perturbation / criticality groups do not make a "
                                    f"{cfg.env.get('domain', 'gym_force')} domain: {str(err).splitlines()[0]}") from None
        if "baseline" in cfg.env:  # the actor every unit starts from: read now, not after the baseline's MC
            from torchrl_crit.config.actors import load_actor

            try:
                load_actor(domain, env, Path(recipe_dir) / str(cfg.env.baseline))
            except ValueError as err:
                raise RecipeConfigError(f"env.baseline={cfg.env.baseline}: {err} (the path is relative to "
                                        f"{recipe_dir}; train one with its train_baseline.py)") from None
    if "eval" in cfg and cfg.eval.get("evaluator", False) and "evaluation" not in cfg:
        raise RecipeConfigError("eval.evaluator=true needs the recipe's evaluation group (crit-eval's settings; see "
                                "recipes/pendulum/evaluation/value.yaml), or eval.evaluator=false")
    if "loop" in cfg and int(cfg.loop.get("finetune_candidates", 1)) > 1 and not (
            "eval" in cfg and cfg.eval.get("evaluator", False)):
        raise RecipeConfigError(f"loop.finetune_candidates={cfg.loop.finetune_candidates}: the candidates are chosen "
                                "by the value evaluator; set eval.evaluator=true or loop.finetune_candidates=1")
    reference = cfg.eval.get("reference") if "eval" in cfg else None
    if reference:
        from torchrl_crit.config.reference import load_reference

        try:
            load_reference(str(reference), cfg, recipe_dir)
        except (FileNotFoundError, ValueError) as err:
            raise RecipeConfigError(str(err)) from None
    if build_domain and "evaluation" in cfg:
        try:
            make_evaluation_proposal(cfg.evaluation)
            make_value_fit_config(cfg.evaluation)
        except (ValueError, TypeError) as err:
            raise RecipeConfigError(str(err).splitlines()[0]) from None
