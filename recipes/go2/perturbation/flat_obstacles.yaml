# Flat ground with rare tall obstacles (crit-eval --recipe go2 perturbation=flat_obstacles): the obstacle
# regime (obstacles.yaml) with its +-0.022 m ground replaced by flat steps, so that nearly all of the
# failure rate follows a rare, decisive bump that a proposal can steer. In obstacles.yaml the ground's
# own ~8e-4 was a fifth of the rate and no proposal reached it; on flat ground the baseline fails 0 of
# 5,000 episodes (studies/go2_reference/results/go2_flat_mc.json). Not in the paper.
# Reference: studies/go2_reference/go2_stratified_reference.py (exact stratification by the number of obstacles):
# 4.31e-3 [4.03e-3, 4.84e-3] from 12,550 episodes (recipes/go2/reference/go2_flat_obstacles.json).
# Evaluate with the one-deviation proposal and its defensive share (~5% of the obstacle failures
# follow obstacles V scores no worse than flat ground; without it they weigh 1 / eps = 20):
#   crit-eval --recipe go2 perturbation=flat_obstacles evaluation=one_deviation \
#       evaluation.proposal.excess_ratio=2.0 evaluation.proposal.defensive_weight=0.4 \
#       evaluation.proposal.defensive_temperature=0.1 [evaluation.min_episodes=1200]
# It stops at 20% after 1,280-1,700 episodes with its 900-episode fit (13-17x fewer than Monte Carlo's
# ~22,200) and 4 of 5 CIs cover; with min_episodes=1200 (2,100 with the fit, 10.6x) 5 of 5 cover.
# Without the defensive share (excess_ratio=3) 3 of 5 covered (studies/go2_evaluator/README.md, "Flat ground
# with rare obstacles").
points_per_dim: 10          # forward, lateral, radius: 10 points each, as the paper
height_levels: 11           # DEVIATION: 11 height levels (the paper: 10), -0.2 .. 0.2 m by 0.04; level 5 is 0 m
forward_range: [0.1, 0.8]   # metres ahead of the base (the paper's ranges)
lateral_range: [-0.30, 0.30]
radius_range: [0.1, 0.5]
height_range: [-0.2, 0.2]   # DEVIATION: twice the paper's range (symmetric, so level 5 is flat)
height_tail: 0.0
# DEVIATION: P's height marginal, one relative weight per level (lowest first; uniform over the other
# three axes): flat on 99.88% of steps; each tall level (+-0.12, 0.16, 0.2 m) 0.02% (0.12% of steps,
# ~4.7% of episodes meet one); +-0.04 / 0.08 m 1e-9 each (P > 0 everywhere, practically absent)
height_weights: [2.0e-4, 2.0e-4, 2.0e-4, 1.0e-9, 1.0e-9, 0.998799996, 1.0e-9, 1.0e-9, 2.0e-4, 2.0e-4, 2.0e-4]
cells_per_dim: [5, 5, 2, 1] # two-stage cells for crit-evolve (11 height levels: one height cell)
proposal:                   # crit-evolve's guided collection, as the quick regime (softmax(3 C) mixed with eps 0.01;
  epsilon: 0.01             # crit-eval reads the evaluation group's instead). It read kappa value, which the
  kappa: exp                # two-stage draw of cells_per_dim refuses: crit-evolve stopped after round 0, now
  beta: 3.0                 # the schema says so before anything runs
  gate_threshold: null
  guard_threshold: 0.01
