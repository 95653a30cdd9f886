"""Config groups to the dataclasses they configure: proposals, the criticality fit, the value fit.

Each ``make_*`` gets only its config group; unknown keys and invalid values are named after the group.
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, OmegaConf

from torchrl_crit.config.schema import EvaluationSchema, group_config
from torchrl_crit.core.criticality.value import ValueFitConfig
from torchrl_crit.core.fit import FitConfig
from torchrl_crit.core.proposal import ProposalConfig

__all__ = ["hidden_widths", "make_evaluation_proposal", "make_fit_config", "make_proposal",
           "make_value_fit_config"]


def make_proposal(perturbation: DictConfig, overrides: Any = None) -> ProposalConfig:
    """The guided proposal of the ``perturbation`` group, with ``overrides`` (``ProposalConfig`` fields, e.g.
    ``eval.is_proposal``) replacing its settings.
    """
    settings = OmegaConf.to_container(perturbation.proposal)
    if overrides:
        extra = OmegaConf.to_container(overrides) if isinstance(overrides, DictConfig) else dict(overrides)
        settings.update(extra)
    return _dataclass_from(ProposalConfig, settings, "perturbation.proposal with eval.is_proposal" if overrides
                           else "perturbation.proposal")


def _dataclass_from(cls: type, settings: Any, where: str) -> Any:
    """``cls(**settings)`` with unknown keys and invalid values named after the group ``where``."""
    from dataclasses import fields

    given = dict(settings or {})
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(given) - known)
    if unknown:
        raise ValueError(f"{where} has unknown keys {unknown}; known: {sorted(known)}")
    try:
        return cls(**given)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {err}") from err


def make_evaluation_proposal(evaluation: EvaluationSchema | Any) -> ProposalConfig:
    """The value evaluator's proposal (``evaluation.proposal``; ``crit-eval`` and the loop's ``evaluator`` units)."""
    return _dataclass_from(ProposalConfig, group_config("evaluation", evaluation).proposal, "evaluation.proposal")


def make_value_fit_config(evaluation: EvaluationSchema | Any) -> ValueFitConfig:
    """The value criticality's fit settings (``evaluation.fit``; its ``proposal`` defaults to the evaluation's)."""
    evaluation = group_config("evaluation", evaluation)
    given = dict(evaluation.fit)
    proposal = (_dataclass_from(ProposalConfig, given.pop("proposal"), "evaluation.fit.proposal")
                if "proposal" in given else make_evaluation_proposal(evaluation))
    return _dataclass_from(ValueFitConfig, {**given, "proposal": proposal}, "evaluation.fit")


def make_fit_config(criticality: Any, seed: int) -> FitConfig:
    """Criticality training settings of the ``criticality`` group (``fit`` typed by ``FitConfig``, which checks the
    ranges; ``seed`` from the seed table, no progress bar).
    """
    from torchrl_crit.config.domain_schema import CriticalitySchema, domain_group

    fit = dict(domain_group("criticality", CriticalitySchema, criticality).fit)
    return domain_group("criticality.fit", FitConfig, {**fit, "seed": seed, "progress": False})


def hidden_widths(criticality: Any) -> tuple[int, ...] | None:
    """Hidden widths of the ``criticality`` group (``null``: the domain's preset)."""
    from torchrl_crit.config.domain_schema import CriticalitySchema, domain_group

    hidden = domain_group("criticality", CriticalitySchema, criticality).hidden
    return tuple(hidden) if hidden is not None else None
