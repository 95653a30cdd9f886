# The naturalistic-tail regime of the Go2 recipe: the paper's bumps, but large ones are rare under P
# (crit-eval --recipe go2 perturbation=tail). Monte Carlo: 15 failures in 9,500 episodes, mu ~ 1.6e-3
# (benchmarks/results/go2_tail_mc.json; not a reference; with the anatomy run 36 in 17,500, 2.1e-3).
# IS does not beat Monte Carlo here either: 20 of 21 failures happen among the +-1 cm bumps that P
# mostly draws, a background the bump size does not explain (benchmarks/README.md, Go2)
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
