points_per_dim: 10          # 10^4 = 10,000 bumps (cx, cy, radius, height) over [-1, 1]^4
forward_range: [0.1, 0.8]   # metres ahead of the base (the paper's ranges)
lateral_range: [-0.30, 0.30]
radius_range: [0.1, 0.5]
height_range: [-0.05, 0.05] # DEVIATION (quick scale): the paper's +-0.10 m makes the plain trot fail
                            # ~50% of episodes; +-0.05 m gives ~2.5% (measured, 200 episodes)
cells_per_dim: [5, 5, 2, 2] # DEVIATION (quick scale): two-stage draw over 100 cells of 100 bumps
                            # (exact weights; 1.1 ms vs 13.8 ms per decision, benchmarks/two_stage.py)
proposal:                   # DEVIATION (quick scale): softmax(3 C) mixed with eps 0.01 (the ManiSkill kappa)
  epsilon: 0.01             # instead of the paper's Go2 kappa = C. With a model fitted on ~30 failures, kappa = C
  kappa: exp                # gave an effective sample size of 1.9 per 100 IS episodes (one episode dominates);
  beta: 3.0                 # softmax(3 C) bounds each step's weight ratio by e^3 and gave 31/100 (same model,
  gate_threshold: null      # same seeds; the ManiSkill gate at 0.5 gave 22/100)
  guard_threshold: 0.01     # cumulative-weight guard (keeps log W bounded below)
