# Information-density experiment exactly as the paper's supplementary specifies it
# (METHOD.md, last section). Run: crit-toy-density --config recipes/toy_density/paper.yaml
seeds: 10
epochs: 500
lr: 3.0e-3
weight_decay: 1.0e-5
hidden: [128, 128]
# Pool A: 1 critical x 10 draws + 10 nominal x 10 draws; Pool B: 10 critical x 1 + 1 nominal x 100
num_critical: 10
critical_draws_a: 10
nominal_scenarios_a: 10
nominal_draws_a: 10
critical_draws_b: 1
nominal_draws_b: 100
pool_a_critical: 4          # the critical scenario Pool A shares with Pool B
# Geometry (not given by the paper; chosen so every point has one label):
critical_offset: 0.35       # exception discs centred at (+-0.35, y_j), label opposite to sign(x)
critical_std: 0.12          # Gaussian draws truncated to the disc
critical_radius: 0.3        # < offset: each disc lies on one side of x = 0
critical_y_extent: 4.5      # y_j evenly spaced on [-4.5, 4.5]
nominal_x: [-3.0, -1.5, 0.0, 1.5, 3.0]
nominal_y: [-2.5, 2.5]      # Pool A's 10 nominal blobs on a 5 x 2 grid
nominal_std: 1.0
pool_b_nominal_std: 2.0     # Pool B's one nominal blob, at the origin, broad enough for both classes
test_draws: 200             # fresh test draws per region
eval_every: 5
