# crit-evolve / crit-eval recipe: the ground-truth pendulum (torchrl_crit.domains.pendulum), a batched
# pure-torch inverted pendulum whose failure rate Monte Carlo knows exactly in seconds.
# Groups by concern; each builder receives only its group. crit-eval reads the evaluation group.
defaults:
  - env: decisive
  - perturbation: grid
  - criticality: value
  - collector: batched
  - loss: failure_critic_bc   # measured: AWR + BC leaves the pendulum as it is (studies/evolve_effect/README.md)
  - optim: critic
  - loop: quick
  - eval: quick
  - logger: csv
  - evaluation: value
  - _self_
seed: 0
hydra:
  searchpath:             # collector/ray, logger/csv, optim/adam live once, in recipes/shared
    - pkg://torchrl_crit.recipes.shared
