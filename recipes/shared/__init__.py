"""Config groups shared by the evolve recipes (``pkg://torchrl_crit.recipes.shared`` on Hydra's search path)."""
