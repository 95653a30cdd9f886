"""The self-evolving loop (``crit-evolve``): rounds, control arm, routing, IS evaluation, report.

- :mod:`~torchrl_crit.evolve.builders`: the ``make_*`` builders and the domain registry;
- :mod:`~torchrl_crit.evolve.finetune`: offline finetuning on merged, weighted rollouts;
- :mod:`~torchrl_crit.evolve.evaluate`: the standalone IS evaluator and the loop's evaluation;
- :mod:`~torchrl_crit.evolve.loop`: the units and the seed table; :mod:`~torchrl_crit.evolve.rundir`,
  :mod:`~torchrl_crit.evolve.report`, :mod:`~torchrl_crit.evolve.cli`;
- :mod:`~torchrl_crit.evolve.schema`: typed schemas of the shared groups, checked before a run;
- :mod:`~torchrl_crit.evolve.reference`: stored Monte Carlo references and whether one is a run's regime.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.evolve.builders": ["DOMAINS", "register_domain", "make_collector", "make_domain",
                                     "make_exploration_policy", "make_loss"],
    "torchrl_crit.evolve.finetune": ["finetune"],
    "torchrl_crit.evolve.evaluate": ["evaluate_failure_rate", "fit_value_criticality", "ValueFitConfig"],
    "torchrl_crit.evolve.loop": ["Evolve", "SEEDS"],
    "torchrl_crit.evolve.reference": ["find_reference", "load_reference", "reference_mismatches"],
    "torchrl_crit.evolve.rundir": ["RunDir"],
    "torchrl_crit.evolve.schema": ["RecipeConfigError", "validate_recipe_config"],
})
