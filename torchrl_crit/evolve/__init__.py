"""The self-evolving loop (``crit-evolve``): rounds, control arm, routing, IS evaluation, report.

- :mod:`~torchrl_crit.evolve.builders`: the ``make_*`` builders and the domain registry;
- :mod:`~torchrl_crit.evolve.finetune`: offline finetuning on merged, weighted rollouts;
- :mod:`~torchrl_crit.evolve.evaluate`: the standalone IS evaluator and the loop's evaluation;
- :mod:`~torchrl_crit.evolve.loop`: the units and the seed table; :mod:`~torchrl_crit.evolve.rundir`,
  :mod:`~torchrl_crit.evolve.report`, :mod:`~torchrl_crit.evolve.cli`.
"""

from torchrl_crit.core.lazy import lazy_dir, lazy_getattr

_LAZY = {
    "DOMAINS": "torchrl_crit.evolve.builders",
    "register_domain": "torchrl_crit.evolve.builders",
    "make_collector": "torchrl_crit.evolve.builders",
    "make_domain": "torchrl_crit.evolve.builders",
    "make_loss": "torchrl_crit.evolve.builders",
    "finetune": "torchrl_crit.evolve.finetune",
    "evaluate_failure_rate": "torchrl_crit.evolve.evaluate",
    "fit_value_criticality": "torchrl_crit.evolve.evaluate",
    "ValueFitConfig": "torchrl_crit.evolve.evaluate",
    "Evolve": "torchrl_crit.evolve.loop",
    "SEEDS": "torchrl_crit.evolve.loop",
    "RunDir": "torchrl_crit.evolve.rundir",
}

__getattr__ = lazy_getattr("torchrl_crit.evolve", _LAZY)
__dir__ = lazy_dir(globals(), _LAZY)
__all__ = list(_LAZY)
