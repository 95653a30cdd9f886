# crit-evolve recipe: push-force domain on a gymnasium MuJoCo env (InvertedPendulum-v5).
# Groups by concern; each builder receives only its group. Scales: loop=quick/paper, eval=quick/paper.
defaults:
  - env: inverted_pendulum
  - perturbation: push_grid
  - criticality: mlp
  - collector: serial
  - loss: awr_bc
  - optim: adam
  - loop: quick
  - eval: quick
  - logger: csv
  - _self_
seed: 0
hydra:
  searchpath:             # collector/ray, logger/csv, optim/adam live once, in recipes/shared
    - pkg://torchrl_crit.recipes.shared
