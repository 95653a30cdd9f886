"""``crit-eval``: a policy's failure rate by importance sampling, with a confidence interval.

- :mod:`~torchrl_crit.evaluate.evaluator`: :func:`evaluate_failure_rate`, the sequential IS evaluator
  (plain Monte Carlo on the same path without a criticality model);
- :mod:`~torchrl_crit.evaluate.value_fit`: :func:`fit_value_criticality`, the value model ``V(s, a)``
  its proposal is built from (settings: :class:`ValueFitConfig`);
- :mod:`~torchrl_crit.evaluate.cli`: the ``crit-eval`` command;
- the stored Monte Carlo references a result is held to (:mod:`torchrl_crit.config.reference`).

It builds on :mod:`torchrl_crit.config` and the core, never on the loop (``torchrl_crit.evolve``
imports it, not the reverse).
"""

from torchrl_crit.core.lazy import lazy_exports

lazy_exports(globals(), {
    "torchrl_crit.evaluate.evaluator": ["EpisodeBatch", "EvaluationResult", "evaluate_failure_rate",
                                        "evaluation_metrics", "run_episodes"],
    "torchrl_crit.evaluate.value_fit": ["ValueFitResult", "fit_value_criticality"],
    "torchrl_crit.core.criticality.value": ["ValueFitConfig"],
    "torchrl_crit.config.reference": ["find_reference", "load_reference", "reference_mismatches"],
})
