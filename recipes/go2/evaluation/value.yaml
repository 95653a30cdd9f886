# crit-eval on Go2: importance-sampled failure rate with a value criticality V(s, a)
# (torchrl_crit.evolve.evaluate.ValueFitConfig). First settings for the rare regime
# (perturbation=rare, MC reference benchmarks/reference/go2_rare.json); not yet measured over seeds.
rel_half_width: 0.2         # stop at a 20% relative CI half-width
confidence: 0.95
min_failures: 10
max_episodes: 20000
batch: 20                   # episodes per batch: a SerialEnv of 20 Go2 envs, scored in one call
proposal:                   # single-stage (the value kappa scores all 10^4 bumps: ~10 ms per step)
  epsilon: 0.05
  kappa: value
  gate_ratio: 2.0           # P where max_a V <= 2 E_P[V]: deviate only at decisive steps
fit:
  proxy_episodes: 300
  proxy_temperature: 1.0    # P is uniform over the grid: tempering leaves it as it is
  proxy_tilt: 5.0           # P' ~ e^{5 |a| / max |a|}: large, far-out bumps more often
  rounds: 2
  round_episodes: 300
  targets: bootstrap
  bootstrap_iterations: 40  # the horizon (40 policy steps)
  candidate_samples: 16     # E_P[V(s', .)] from 16 draws per step: the exact sum over 10^4 bumps would
                            # score 10^4 rows per step of every sweep (~8 TFLOP per sweep here)
