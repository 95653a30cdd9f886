points_per_dim: 11          # 11^3 = 1,331 forces over [-1, 1]^3 (the paper's ManiSkill grid)
force_scale: 20.0           # N per unit: the baseline fails ~1.5% of episodes under uniform pushes
cells_per_dim: null         # set (e.g. on a 10^3 grid: 5) for the two-stage proposal
proposal:                   # the paper's per-step ManiSkill wrapper, without its gate:
  epsilon: 0.01
  kappa: exp
  beta: 3.0
  gate_threshold: null      # ManiSkill uses 0.5; at a 1.5% failure rate max C rarely exceeds 0.5 here,
                            # so the gate would keep collection uniform (Go2 has no gate either)
  guard_threshold: 0.01
