# crit-evolve recipe: Unitree Go2 walking over terrain bumps in MuJoCo (the paper's headline domain).
# Groups by concern; each builder receives only its group.
# Scales: quick (default; CPU, baseline failures 1.72% [1.40, 2.08] over 6,000 MC episodes: recipes/go2/reference/go2_bump_grid.json)
# and paper:
#   crit-evolve --recipe recipes/go2 env=go2 perturbation=paper loop=paper eval=paper collector=ray
defaults:
  - env: go2_quick
  - perturbation: bump_grid
  - criticality: go2
  - collector: serial
  - loss: awr_bc
  - optim: adam
  - loop: quick
  - eval: quick
  - logger: csv
  - evaluation: one_deviation # crit-eval's and the main job's evaluator: the per-step value proposal
                            # (evaluation=value) gave ESS 16 of 400 episodes here (one episode 91% of the
                            # estimate: 12.9% vs the reference's 1.72%); one deviation per episode 186 of 200
  - _self_
seed: 0
hydra:
  searchpath:             # collector/ray, logger/csv, optim/adam live once, in recipes/shared
    - pkg://torchrl_crit.recipes.shared
