# crit-evolve recipe: ManiSkill3 tabletop tasks under a 3-D external force every step (CPU backend).
# Needs the maniskill extra and a Vulkan device: scripts/install_vulkan.sh (Mesa 25 lavapipe on Debian 12).
# NOT RUNNABLE YET: no baseline.pt is shipped. train_baseline.py (scripted expert + BC + DAgger, StackCube)
# gives a policy that descends over cube A but stalls ~2-4 cm above it (0/30 successes); crit-evolve says so.
# quick: StackCube only; both tasks: env=both (needs a baseline trained on both).
defaults:
  - env: stackcube
  - perturbation: force_grid
  - criticality: resmlp
  - collector: serial
  - loss: awac_bc
  - optim: adam
  - loop: quick
  - eval: quick
  - logger: csv
  - _self_
seed: 0
