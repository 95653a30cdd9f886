# The rare-failure regime of the Go2 recipe: the baseline failed ~0.25% of episodes under P with the
# one-step stuck rule (crit-evolve --recipe go2 perturbation=rare; 42,000 MC episodes under that rule:
# studies/go2_reference/results/go2_rare_mc_window1.json; not re-measured with stuck_window 4). The Go2 reference
# regime is now perturbation=tail (recipes/go2/reference/go2_tail.json)
points_per_dim: 10          # 10^4 = 10,000 bumps (cx, cy, radius, height) over [-1, 1]^4, as the paper
forward_range: [0.1, 0.8]   # metres ahead of the base (the paper's ranges)
lateral_range: [-0.30, 0.30]
radius_range: [0.1, 0.5]
height_range: [-0.035, 0.035] # DEVIATION (rare regime): chosen by measurement for a 0.2-0.5% baseline
                            # failure rate (2,000 MC episodes each, studies/go2_reference/go2_reference.py --set):
                            # +-0.04 m 9 failures (0.45%), +-0.035 m 8 (0.40%), flat 0; the quick
                            # regime's +-0.05 m ~2%, the paper's +-0.10 m ~50%
cells_per_dim: [5, 5, 2, 2] # as the quick regime: two-stage draw over 100 cells of 100 bumps (exact weights)
proposal:                   # as the quick regime (softmax(3 C) mixed with eps 0.01)
  epsilon: 0.01
  kappa: exp
  beta: 3.0
  gate_threshold: null
  guard_threshold: 0.01
