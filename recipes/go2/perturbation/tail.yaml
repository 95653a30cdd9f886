# The naturalistic-tail regime of the Go2 recipe: the paper's bumps, but large ones are rare under P
# (crit-eval --recipe go2 perturbation=tail). With the stuck speed over one trot cycle (stuck_window 4):
# Monte Carlo reference recipes/go2/reference/go2_tail.json (0.00241 [0.00197, 0.00291], 44,000 episodes); 18 of 21 failures follow a bump
# >= 0.056 m within 8 steps (9% under P; studies/go2_reference/README.md). IS (evaluation=value) at 900 + 2,900 episodes,
# seed 0: relative half-width 0.76, no better than Monte Carlo; one deviation per episode
# (evaluation=one_deviation) at 900 + 6,000: 0.35 / 0.46 over 2 seeds vs Monte Carlo's ~0.47 (studies/go2_evaluator/README.md)
points_per_dim: 10          # 10^4 = 10,000 bumps (cx, cy, radius, height) over [-1, 1]^4, as the paper
forward_range: [0.1, 0.8]   # metres ahead of the base (the paper's ranges)
lateral_range: [-0.30, 0.30]
radius_range: [0.1, 0.5]
height_range: [-0.10, 0.10] # the paper's range
height_tail: 10.0           # DEVIATION: P ~ exp(-10 |x_height|) on the height axis (uniform on the others)
cells_per_dim: [5, 5, 2, 2] # as the quick regime: two-stage draw over 100 cells of 100 bumps (exact weights)
proposal:                   # as the quick regime (softmax(3 C) mixed with eps 0.01)
  epsilon: 0.01
  kappa: exp
  beta: 3.0
  gate_threshold: null
  guard_threshold: 0.01
