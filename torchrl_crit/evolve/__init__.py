"""The self-evolving loop (``crit-evolve``): rounds, control arm, routing, evaluation, report.

- :mod:`~torchrl_crit.evolve.builders`: the loop's ``make_*`` builders (collector, exploration, loss, logger);
- :mod:`~torchrl_crit.evolve.finetune`: offline finetuning on merged, weighted rollouts;
- :mod:`~torchrl_crit.evolve.loop`: :class:`Evolve`, the order of the units;
- :mod:`~torchrl_crit.evolve.context`: the run's shared context the stages read (config, run dir,
  domain, proposals, units, rollouts); :mod:`~torchrl_crit.evolve.seeds`: the seed table;
  :mod:`~torchrl_crit.evolve.artifacts`: the run's policies and criticality models;
- the stages: :mod:`~torchrl_crit.evolve.round0`, :mod:`~torchrl_crit.evolve.rounds` (collect,
  finetune), :mod:`~torchrl_crit.evolve.evaluation`, :mod:`~torchrl_crit.evolve.candidates`,
  :mod:`~torchrl_crit.evolve.routing`;
- :mod:`~torchrl_crit.evolve.rundir`, :mod:`~torchrl_crit.evolve.report`, :mod:`~torchrl_crit.evolve.cli`.

The evaluator it calls is :mod:`torchrl_crit.evaluate`; recipes, the domain registry and the
schema are :mod:`torchrl_crit.config`.
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.evolve.builders": ["make_collector", "make_exploration_policy", "make_loss"],
    "torchrl_crit.evolve.finetune": ["finetune"],
    "torchrl_crit.evolve.loop": ["Evolve"],
    "torchrl_crit.evolve.context": ["RunContext"],
    "torchrl_crit.evolve.seeds": ["SEEDS", "unit_seed"],
    "torchrl_crit.evolve.rundir": ["RunDir"],
})
