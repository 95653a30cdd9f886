# crit-evolve recipe: ManiSkill3 tabletop tasks under a 3-D external force every step (CPU backend).
# Needs the maniskill extra and a Vulkan device: scripts/install_vulkan.sh (Mesa 25 lavapipe on Debian 12).
# Baseline: baseline.pt from train_baseline.py (scripted StackCube and PegInsertionSide experts, one
# multi-task policy, BC + 3 DAgger rounds). Finetuning: offline PPO + BC anchor + value loss with per-task
# weights (loss=offline_ppo; loss=awr_bc for the Go2 objective).
# env=both (default) rolls out both tasks (sub-env i runs tasks[i % 2]); env=stackcube only StackCube.
defaults:
  - env: both
  - perturbation: force_grid
  - criticality: resmlp
  - collector: serial
  - loss: offline_ppo
  - optim: adam
  - loop: quick
  - eval: quick
  - logger: csv
  - _self_
seed: 0
hydra:
  searchpath:             # collector/ray, logger/csv, optim/adam live once, in recipes/shared
    - pkg://torchrl_crit.recipes.shared
