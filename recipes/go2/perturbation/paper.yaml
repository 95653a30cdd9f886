points_per_dim: 10
forward_range: [0.1, 0.8]
lateral_range: [-0.30, 0.30]
radius_range: [0.1, 0.5]
height_range: [-0.10, 0.10]
cells_per_dim: null         # score all 10,000 candidates every step, as the paper does
proposal:
  epsilon: 0.01
  kappa: identity
  beta: 1.0
  gate_threshold: null
  guard_threshold: null     # the paper states the guard for ManiSkill only
