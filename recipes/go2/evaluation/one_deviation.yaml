# crit-eval on Go2 with the one-deviation proposal (torchrl_crit.core.deviation): each episode draws its
# bump from q at one step, chosen uniformly among the horizon's 40 draws, and from P at the others; the
# weight is the mixture's, W = 1 / (1 + sum_t (q_t(i_t) / P(i_t) - 1) / 40), bounded by 1 / eps. For regimes
# where a failure follows one rare bump (the tail regime: 18 of 21 failures had a bump >= 0.056 m within
# 8 steps; studies/go2_reference/README.md), where the per-step product of value.yaml varies too much
# (ESS 1.4 in 2,900 episodes). Not in the paper. Checked unbiased through the transform with a learned V
# on the ground-truth pendulum (studies/one_deviation/README.md).
# crit-eval --recipe go2 perturbation=tail evaluation=one_deviation
# The recipe's default (config.yaml): in the quick regime (1.72% failures) the per-step product of value.yaml
# gave ESS 16 of 400 episodes and this one 186 of 200, with the same V (crit-eval, studies/go2_evaluator/README.md).
rel_half_width: 0.2         # stop at a 20% relative CI half-width
confidence: 0.95
min_failures: 10
max_episodes: 20000
min_episodes: 0             # episodes before the rule may stop (0: none; flat_obstacles: 1200, studies/go2_evaluator/README.md)
hidden: [64, 64]            # the value model (56 -> 64 -> 64 -> 2), as value.yaml
batch: 20                   # episodes per batch: a SerialEnv of 20 Go2 envs, scored in one call
proposal:                   # the evaluation's draws (every step is scored: r_t enters W at every step)
  epsilon: 0.05
  kappa: value_excess       # q ~ P (V - U)_+: bumps that raise the failure value above the state's mean
  gate_ratio: null          # the one deviation is spent wherever its slot falls
  deviation_steps: 40       # the horizon (env.max_steps)
  excess_ratio: 1.0         # P (V - rho U)_+ with rho = 1: the plain excess
  defensive_weight: 0.0     # delta: q's share drawn from P^tau / sum P^tau, for the rare perturbations V underrates
  defensive_temperature: 1.0  # tau (1: P itself); perturbation=flat_obstacles: 0.4 and 0.1 (its yaml; studies/go2_evaluator/README.md)
fit:                        # as value.yaml at the tail regime's settings (studies/go2_evaluator/README.md)
  proxy_episodes: 300
  proxy_temperature: 0.3    # P' ~ P^0.3: large bumps common (the tail regime's proxy)
  proxy_tilt: 0.0
  proxy_linear_tilt: null
  proxy_abs_tilt: null
  rounds: 2
  round_episodes: 300
  targets: bootstrap
  bootstrap_iterations: 40  # the horizon (40 policy steps)
  candidate_samples: 16     # E_P[V(s', .)] from 16 draws per step (value.yaml)
  proposal:                 # the guided fitting rounds draw at every step (value.yaml's proposal): they are
    epsilon: 0.05           # there to find failures for V; their weights only enter the diagnostics
    kappa: value
    gate_ratio: 2.0
