# The rare-obstacle regime of the Go2 recipe: flat-ish ground (+-0.022 m bumps) with rare tall bumps
# (crit-eval --recipe go2 perturbation=obstacles). Chosen so that the failure rate is carried by one
# rare, decisive bump (studies/go2_reference/README.md, single-bump hazard: one +0.11 / +0.16 / +0.2 m bump fails
# ~15-30% of episodes, a +-0.067 m one ~1-2%, +-0.022 m ~0), the case the one-deviation proposal is for;
# in the tail regime the rate was carried by common mid-height bumps (studies/go2_evaluator/README.md).
# Measured: Monte Carlo 3.63e-3 [2.98e-3, 4.38e-3] over 30,000 episodes (recipes/go2/reference/go2_obstacles.json); the ground alone
# (+-0.022 m only) 2 of 2,400. The one-deviation IS (evaluation.proposal.excess_ratio=3) stops at 20% in
# 380-560 episodes but none of its 3 CIs covers the reference (studies/go2_evaluator/README.md).
points_per_dim: 10          # 10^4 = 10,000 bumps (cx, cy, radius, height) over [-1, 1]^4, as the paper
forward_range: [0.1, 0.8]   # metres ahead of the base (the paper's ranges)
lateral_range: [-0.30, 0.30]
radius_range: [0.1, 0.5]
height_range: [-0.2, 0.2]   # DEVIATION: twice the paper's range (levels +-0.022, 0.067, 0.111, 0.156, 0.2 m)
height_tail: 0.0
# DEVIATION: P's height marginal, one relative weight per level (lowest first; uniform over the other
# three axes): +-0.022 m on 99.9% of steps, +-0.067 m 0.06%, each tall level 0.015% (0.09% of steps)
height_weights: [1.5e-4, 1.5e-4, 1.5e-4, 3.0e-4, 0.5, 0.5, 3.0e-4, 1.5e-4, 1.5e-4, 1.5e-4]
cells_per_dim: [5, 5, 2, 2] # as the tail regime, for crit-evolve (crit-eval scores every candidate)
proposal:                   # crit-evolve's guided collection, as the quick regime (softmax(3 C) mixed with eps 0.01;
  epsilon: 0.01             # crit-eval reads the evaluation group's instead). It read kappa value, which the
  kappa: exp                # two-stage draw of cells_per_dim refuses: crit-evolve stopped after round 0, now
  beta: 3.0                 # the schema says so before anything runs
  gate_threshold: null
  guard_threshold: 0.01
