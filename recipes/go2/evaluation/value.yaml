# crit-eval on Go2: importance-sampled failure rate with a value criticality V(s, a)
# (torchrl_crit.evaluate.ValueFitConfig). Second settings for the rare regime (perturbation=rare,
# one-step stuck rule, MC studies/go2_reference/results/go2_rare_mc_window1.json), measured on 5 seeds at 900 + 2,900
# episodes: relative half-widths 0.74-1.10 (MC at 3,800 episodes: 0.63), CI covering MC in 3 of 5
# (studies/go2_evaluator/README.md).
rel_half_width: 0.2         # stop at a 20% relative CI half-width
confidence: 0.95
min_failures: 10
max_episodes: 20000
min_episodes: 0             # episodes before the rule may stop (0: none)
hidden: [64, 64]            # the value model (56 -> 64 -> 64 -> 2)
batch: 20                   # episodes per batch: a SerialEnv of 20 Go2 envs, scored in one call
proposal:                   # single-stage (the value kappa scores all 10^4 bumps: ~10 ms per step)
  epsilon: 0.05
  kappa: value
  gate_ratio: 2.0           # P where max_a V <= 2 E_P[V]: deviate only at decisive steps
fit:
  proxy_episodes: 300
  proxy_temperature: 1.0    # P is uniform over the grid: tempering leaves it as it is
  proxy_tilt: 0.0           # not the 4-D norm (far-out bumps: 1-2 failures in 300 episodes) but
  proxy_linear_tilt: [-5.0, 0.0, 5.0, 0.0]  # P' ~ e^{-5 cx + 5 radius + 5 |height|}: wide bumps close
  proxy_abs_tilt: [0.0, 0.0, 0.0, 5.0]      # ahead, high or deep (12.5% of episodes fail; studies/go2_evaluator/README.md)
  rounds: 2
  round_episodes: 300
  targets: bootstrap
  bootstrap_iterations: 40  # the horizon (40 policy steps)
  candidate_samples: 16     # E_P[V(s', .)] from 16 draws per step: the exact sum over 10^4 bumps would
                            # score 10^4 rows per step of every sweep (~8 TFLOP per sweep here)
