"""Recipes as typed configs, shared by ``crit-eval`` and ``crit-evolve`` (below both: it imports neither).

- :mod:`~torchrl_crit.config.registry`: the domain registry (``env.domain``) and :func:`make_domain`;
- :mod:`~torchrl_crit.config.domain_schema`: typed schemas of the domain groups (``env``, ``perturbation``, ``criticality``);
- :mod:`~torchrl_crit.config.actors`: a recipe's actors from checkpoints, read safely and checked against ``env``;
- :mod:`~torchrl_crit.config.groups`: config groups to the proposal and fit dataclasses;
- :mod:`~torchrl_crit.config.schema`: typed schemas of the shared groups, checked before any work;
- :mod:`~torchrl_crit.config.recipes`: the shipped recipes and finding one by name;
- :mod:`~torchrl_crit.config.reference`: stored Monte Carlo references and whether one is a run's regime.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.config.registry": ["DOMAINS", "DOMAIN_SCHEMAS", "domain_groups", "make_domain", "register_domain"],
    "torchrl_crit.config.domain_schema": ["CriticalitySchema", "EnvSchema", "PerturbationSchema", "domain_group"],
    "torchrl_crit.config.actors": ["load_actor", "read_checkpoint"],
    "torchrl_crit.config.groups": ["hidden_widths", "make_evaluation_proposal", "make_fit_config", "make_proposal",
                                   "make_value_fit_config"],
    "torchrl_crit.config.schema": ["RecipeConfigError", "validate_recipe_config"],
    "torchrl_crit.config.recipes": ["recipe_path", "shipped_recipes"],
    "torchrl_crit.config.reference": ["find_reference", "load_reference", "reference_mismatches"],
})
