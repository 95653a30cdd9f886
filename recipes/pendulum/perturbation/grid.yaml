points_per_dim: 11          # 11 pushes x 11 motor weaknesses = 121 candidates
proposal:                   # the loop's guided collection (finetuning criticality, kappa = C)
  epsilon: 0.5               # half the draws from P (measured at mu 1e-3, 1 round: 50% fewer failures vs 25% at 0.05)
  kappa: identity
