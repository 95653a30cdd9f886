points_per_dim: 11          # 11 pushes x 11 motor weaknesses = 121 candidates
proposal:                   # the loop's guided collection (finetuning criticality, kappa = C)
  epsilon: 0.05
  kappa: identity
